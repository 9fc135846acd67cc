"""At the top of the rise, before the pads let go: try again for the cups no teat went into.

The search itself (where a missed cup aims next, and why along the line of sight) is pure and
lives in core/planning/reattach.py; this runs it on the devices, from inside the rise step so
the job stays in "applying" with every abort check of the plan loop still running (E-stop, the
cow-movement input, the tracked teats, device faults):

1. read each held cup's sensor (`cups.engaged()`; None on hardware without one: nothing to do);
2. all in, or no retries left: return (the plan releases the pads as planned);
3. else the robot lowers the cups straight back down the planned rise (to its start pose, the
   only place it goes: it was planned, validated and guarded), the arm follower re-aims the
   missed cups' arms, and the robot makes the rise again at the slow speed. Repeat.

Only with the arms following the tracked teats on a static stall (`run.follower`, no rotary
prediction). On a rotary platform the cups missed together because the udder swayed while they hid
the tips, not by a click's depth, so there the retry lowers the cups until the cameras see the
tips, lets the tracker re-measure them and rises again — only if the platform's remaining
workspace holds it with the abort reserve (reattach_rotary.py). What happened is kept in
`job.planned["reattach"]` and sent as "reattach" events.

After that, `abort_if_cups_missed_together`: when `[application] abort_when_cups_missed` cups or
more are still missed at the top (after the retries, or with none made), the udder is not where the
plan put them. No camera sees a tip once its cup is under it, so the sensors are the only witness:
the job aborts and retracts, the cups on their pads, rather than releasing them to fall and ending
as a "done" with most cups off. This holds on a rotary platform as on a static stall, with or
without the arm follower. (The retries come first: a common offset of 5–8 mm along the lines of
sight, the sway during the blind rise, is what they recover in the console.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from core.motion_profile import TrapezoidalProfile
from core.planning.reattach import reattach_aim_offsets_mm, stereo_centre_robot_mm
from server.executor.reattach_rotary import reattach_on_platform
from server.executor.run_state import Aborted, JobRun

if TYPE_CHECKING:
    from server.executor.context import ExecutorContext

AIM_TIMEOUT_S = 1.0   # clock seconds the re-aim may take before the rise starts anyway (the follower keeps aiming)


def _stroke(ctx: ExecutorContext, run: JobRun, target: NDArray[np.float64], speed_mm_s: float, guard: Any) -> None:
    limits = ctx.limits
    duration = TrapezoidalProfile(limits.stroke_mm, speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
    ctx.actions.robot_move(target, speed_mm_s, guard, run.cancel, ctx.waits.step_deadline(duration))


def abort_if_cups_missed_together(ctx: ExecutorContext, run: JobRun, retried: dict[str, Any] | None) -> None:
    """Raise Aborted when, at the top of the rise and after the re-attach attempts (`retried`: their
    record, None when none were made), at least `abort_when_cups_missed` held cups have no teat inside
    (module docstring). The reading is recorded in `run.job.planned["top_engaged"]` either way."""
    sensed = ctx.cups.engaged()
    if sensed is None:
        return
    engaged = [bool(e) for e in sensed]
    run.job.planned["top_engaged"] = engaged
    missed = [n + 1 for n, e in enumerate(engaged) if not e]
    limit = ctx.limits.abort_when_cups_missed
    if len(missed) >= limit:
        attempts = len((retried or {}).get("attempts") or [])
        after = f" after {attempts} re-attach attempt(s)" if attempts else ""
        refused = (retried or {}).get("refused")  # a rotary retry the platform's workspace had no room for
        if refused:
            after += f" ({refused})"
        raise Aborted(f"the teats are not where the plan put the cups: cups {', '.join(map(str, missed))} "
                      f"({len(missed)} of 4, limit {limit}) missed together at the top of the rise{after} — the "
                      "udder moved while the cups hid the tips from the cameras, or its estimate was off; "
                      "retracting instead of releasing")


def reattach_missed_cups(ctx: ExecutorContext, run: JobRun, top: NDArray[np.float64], rise_speed_mm_s: float,
                         guard: Any) -> dict[str, Any] | None:
    """Retry the missed cups (module docstring). `top`: the rise's end pose, where the robot is now.
    Returns what was done (also in run.job.planned["reattach"]), or None when nothing was to do."""
    limits, follower = ctx.limits, run.follower
    if run.predict is not None and follower is not None:  # a rotary platform: re-measured, not searched
        return reattach_on_platform(ctx, run, top, rise_speed_mm_s, guard)
    if limits.reattach_attempts <= 0 or follower is None or run.predict is not None or run.teats is None:
        return None
    sensed = ctx.cups.engaged()
    if sensed is None or all(sensed):
        return None
    engaged = np.array(sensed, bool)
    tips = np.asarray(run.teats, float)
    try:
        centre = stereo_centre_robot_mm(ctx.lab.rig)
        reattach_aim_offsets_mm(tips, centre, np.zeros(4, int), limits.reattach_offset_mm)
    except (AttributeError, ValueError) as error:
        record: dict[str, Any] = {"attempts": [], "all_engaged": False, "skipped": f"no search direction: {error}"}
        run.job.planned["reattach"] = record
        return record
    top = np.array(top, float)
    down = top.copy()
    down[2, 3] -= limits.stroke_mm  # the rise's start: clearance below the lowest tip
    retries = np.zeros(4, int)
    ever = engaged.copy()  # a cup that went on once keeps the aim that worked
    attempts: list[dict[str, Any]] = []
    record = {"attempts": attempts, "all_engaged": False, "first_missed_cups": [int(n) + 1 for n in np.flatnonzero(~engaged)]}
    run.job.planned["reattach"] = record
    for attempt in range(1, limits.reattach_attempts + 1):
        missed = ~engaged
        retries[missed & ~ever] += 1
        offsets = reattach_aim_offsets_mm(tips, centre, retries, limits.reattach_offset_mm)
        entry = {"attempt": attempt, "missed_cups": [int(n) + 1 for n in np.flatnonzero(missed)],
                 "aim_offsets_mm": np.round(offsets, 3).tolist(), "started_s": round(ctx.waits.now_s(), 4)}
        attempts.append(entry)
        ctx.events.emit("reattach", run, attempt=attempt, missed_cups=entry["missed_cups"],
                        aim_offsets_mm=entry["aim_offsets_mm"])
        _stroke(ctx, run, down, limits.robot_fast_speed_mm_s, guard)
        follower.set_aim_offsets(offsets)
        entry["aimed"] = follower.wait_aimed(tuple(int(n) for n in np.flatnonzero(missed)), timeout_s=AIM_TIMEOUT_S)
        _stroke(ctx, run, top, rise_speed_mm_s, guard)
        sensed = ctx.cups.engaged()
        engaged = np.array(sensed, bool)
        ever |= engaged
        entry["engaged_after"] = [bool(e) for e in engaged]
        entry["ended_s"] = round(ctx.waits.now_s(), 4)
        if engaged.all():
            break
    record["all_engaged"] = bool(engaged.all())
    record["still_missed_cups"] = [int(n) + 1 for n in np.flatnonzero(~engaged)]
    return record


__all__ = ["abort_if_cups_missed_together", "reattach_missed_cups"]
