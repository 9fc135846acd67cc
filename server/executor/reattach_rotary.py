"""On a rotary platform, at the top of the rise: lower the cups, re-measure the tips, rise again.

Why (`bench --only rotary`, 0.1 m/s): the floor cameras see a stall for ~2 s before the effector,
coming in under the udder, hides the tips (the live tracker measures fewer and fewer tips from
half-way through the approach; none at the rise's start). A sway the tracker could not pin down
in those 2 s puts all four cups 5–7 mm off at the top and `abort_if_cups_missed_together`
retracts. The static rig's retry (reattach.py: a search along the line of sight from the clicks)
does not fit that error: its cause is the blind time, not the click's depth. Here, when at least
`abort_when_cups_missed` held cups have no teat inside at the top (the cup sensors; the job would
abort anyway — with fewer missed, the plan releases as made: lowering would pull the others off):

1. plan the retry (core/planning/conveyor_reattach.py): the cups down, from the top, to where the
   cameras see every tip past them (`sight_clear_drop_mm`, from the calibrated rig and the stall's
   predicted tips: the rise's start is not enough, the front tips' lines pass through the rear cups
   there), a wait for the tracker (`REMEASURE_TIMEOUT_S`, the budget), fast back up to the rise's
   start, the rise again at its own speed — and the rest of the plan after it, shifted. It runs only
   if `conveyor_plan_reasons` passes it (validated in C like the plan, the carried path inside the
   workspace box with the abort's retract reserve after the shifted routine); else nothing moves,
   the record says why (`refused`) and so does the abort's reason;
2. lower the cups (poses in C: the controller carries them with the platform, as every move of the
   plan; each goes through the plan's TargetGuard and the send gate, inside the rise step, so the
   E-stop, the guard, faults and the plan loop's abort checks keep working);
3. wait, on the clock, until the teat track has `FRESH_SAMPLES` new samples from frames taken with
   the cups down (the watch hands out only pairs whose tips passed the tracker's gate, three tips or
   more), or the timeout; the arm follower re-aims from them meanwhile (it runs until the rise step
   ends) and the arms get until the same deadline to take the new aims. No fresh samples: the job
   aborts from there (`Aborted`, saying so) — a rise with nothing new to aim by would miss again;
4. rise again; read the sensors. Up to `limits.reattach_attempts` times, each planned anew.

What happened goes to `job.planned["reattach"]` (the static record's keys, plus the drop, the fresh
samples, the tracked udder's shift, the room) and out as the same "reattach" events; their aim
offsets are zeros (the re-aim comes from the tracker, not from a search step). A cup still missed
stays missed in the record, in the abort's reason and in the job's outcome.

Measured on the twins (issue 15, the helper's note): at 0.1 m/s the routine's carried path and the
abort point leave ~240 mm (2.4 s) of the workspace's downstream y, and the cheapest retry costs
~3.9 s (lateness ~0.4 s included), so the bench's misses are refused for room; at 50 mm/s the retry
fits, but by the top of the rise the stall has moved out of the floor cameras' images (3 of 4 tips
outside the 1360 px width) and the console's tracker, blind for ~3 s, does not find the tips again:
it aborts "not re-measured". The retry attaches where the watch sees the tips again (the tests).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from core.motion_profile import TrapezoidalProfile
from core.planning.conveyor import conveyor_workspace_excess
from core.planning.conveyor_reattach import (conveyor_reattach_plan, conveyor_reattach_reasons, rise_start_pose,
                                             sight_clear_drop_mm)
from core.planning.durations import robot_segment_length_mm
from server.executor.run_state import Aborted, JobRun

if TYPE_CHECKING:
    from server.executor.context import ExecutorContext

__all__ = ["reattach_on_platform", "camera_centres_robot_mm", "REMEASURE_TIMEOUT_S", "FRESH_SAMPLES"]

REMEASURE_TIMEOUT_S = 1.2   # clock seconds at the lowered pose at most: the tracker's re-measure and the arms' re-aim
FRESH_SAMPLES = 4           # new teat-track samples (a 15 Hz tracker: ~0.27 s) wanted before rising again
SIGHT_MARGIN_MM = 10.0      # the cups' radius is grown by this for the line-of-sight test
POLL_S = 0.02               # clock seconds between looks at the teat track while waiting


def camera_centres_robot_mm(rig: Any) -> NDArray[np.float64]:
    """(2, 3) the two camera centres in the robot frame, from the calibrated rig (not the world)."""
    if rig.T_robot_camera is None:
        raise ValueError("rig.T_robot_camera: the calibration has no camera→robot transform; "
                         "run the camera→robot procedure first")
    T = np.asarray(rig.T_robot_camera, float)
    right_in_left = -np.asarray(rig.R_right_left, float).T @ np.asarray(rig.T, float)
    return np.stack([T[:3, 3], T[:3, :3] @ right_in_left + T[:3, 3]])


def _move(ctx: ExecutorContext, run: JobRun, T_from: NDArray, target: NDArray, speed_mm_s: float, guard: Any) -> None:
    limits = ctx.limits
    length = robot_segment_length_mm(T_from, target, limits.robot_rotation_radius_mm)
    if length < 1e-6:
        return
    duration = TrapezoidalProfile(length, speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
    ctx.actions.robot_move(target, speed_mm_s, guard, run.cancel, ctx.waits.step_deadline(duration))


def _remeasure_pose(ctx: ExecutorContext, run: JobRun, T_start: NDArray, now_s: float) -> tuple[NDArray, float]:
    """Where the cups wait for the tracker (C) and how far below the rise's start that is (mm)."""
    frame = run.conveyor
    assert frame is not None and run.application is not None
    tips_C = np.asarray(run.application.info["tips_C_mm"], float)
    tips = frame.robot_points(tips_C, np.full(len(tips_C), now_s))  # the stall's tips now, robot frame
    constants = ctx.lab.effector
    drop = sight_clear_drop_mm(tips, camera_centres_robot_mm(ctx.lab.rig), tips[:, :2],
                               float(T_start[2, 3]) + constants.cup_rim_height_mm, constants.cup_radius_mm,
                               margin_mm=SIGHT_MARGIN_MM)
    low = np.array(T_start, float)
    low[2, 3] -= drop
    return low, drop


def _wait_for_fresh(ctx: ExecutorContext, run: JobRun, since_s: float, deadline_s: float) -> list[float]:
    """Clock times of the new teat-track samples from frames after `since_s`, until FRESH_SAMPLES came
    or the deadline passed (a condition on the clock, never a fixed sleep)."""
    track, fresh = run.track, []
    assert track is not None
    while True:
        newest = track.newest_sample_s()
        if newest is not None and newest > since_s and (not fresh or newest > fresh[-1]):
            fresh.append(float(newest))
        if len(fresh) >= FRESH_SAMPLES or ctx.waits.now_s() >= deadline_s:
            return fresh
        ctx.actions.sleep(min(POLL_S, max(deadline_s - ctx.waits.now_s(), 0.0)), run.cancel)


def _last_rise_end_s(plan: Any) -> float:
    """Planned clock time the last rise (the plan's, or a retry's) ends."""
    return max(s.end_s for s in plan.steps
               if s.name == "rise" or (s.name.startswith("reattach") and s.name.endswith("_rise")))


def _room(ctx: ExecutorContext, plan: Any, retry: Any) -> dict[str, Any]:
    """The carried y range and abort point of the plan and of the refused retry (for the record)."""
    out: dict[str, Any] = {}
    for key, p in (("plan", plan), ("retry", retry)):
        if p is None:
            continue
        excess = conveyor_workspace_excess(p, p.info["conveyor"], ctx.lab.robot.workspace, p.info["conveyor_limits"])
        out[key] = {"y_range_mm": [round(v, 1) for v in excess["y_range_mm"]],
                    "abort_y_mm": None if excess["abort_y_mm"] is None else round(excess["abort_y_mm"], 1),
                    "downstream_mm": round(excess["downstream_mm"], 1)}
    if retry is not None:
        out["shift_s"] = round(float(retry.info["reattach_shift_s"]), 3)
    return out


def reattach_on_platform(ctx: ExecutorContext, run: JobRun, top: NDArray[np.float64], rise_speed_mm_s: float,
                         guard: Any) -> dict[str, Any] | None:
    """The retry on a rotary platform (module docstring). `top`: the rise's end pose (C), where the
    robot is now. Returns the record (also in run.job.planned["reattach"]), or None with nothing to do.
    Raises Aborted when the cups were lowered but the tracker measured no tip again."""
    limits, follower, plan = ctx.limits, run.follower, run.application
    if (limits.reattach_attempts <= 0 or follower is None or run.conveyor is None or plan is None
            or run.track is None or "tips_C_mm" not in plan.info):
        return None
    sensed = ctx.cups.engaged()
    if sensed is None or all(sensed):
        return None
    engaged = np.array(sensed, bool)
    if int(np.count_nonzero(~engaged)) < limits.abort_when_cups_missed:
        # A cup or two missed: the others are on their teats. Lowering would pull them off, and without a
        # re-measure (module docstring) the rise again has nothing new to aim by: the plan releases as made.
        return None
    top = np.array(top, float)
    T_start = rise_start_pose(plan)
    attempts: list[dict[str, Any]] = []
    record: dict[str, Any] = {"attempts": attempts, "all_engaged": False, "platform": True,
                              "first_missed_cups": [int(n) + 1 for n in np.flatnonzero(~engaged)]}
    run.job.planned["reattach"] = record
    current = plan
    for attempt in range(1, limits.reattach_attempts + 1):
        if int(np.count_nonzero(~engaged)) < limits.abort_when_cups_missed:
            break  # most are on now: release them as planned rather than pull them off again
        now = ctx.waits.now_s()
        retry = None
        try:
            low, drop = _remeasure_pose(ctx, run, T_start, now)
            retry = conveyor_reattach_plan(current, start_s=now, T_top=top, T_rise_start=T_start, T_remeasure=low,
                                           measure_s=REMEASURE_TIMEOUT_S, limits=limits, attempt=attempt)
            reasons = conveyor_reattach_reasons(retry, ctx.lab.robot.workspace, ctx.lab.effector)
        except (ValueError, KeyError) as error:
            reasons = [f"re-attach: no retry could be planned: {error}"]
        if reasons:
            record["refused"] = f"re-attach attempt {attempt} not made: " + "; ".join(reasons[:3])
            record["room"] = _room(ctx, current, retry)
            record["room"]["late_s"] = round(now - _last_rise_end_s(current), 3)
            break
        assert retry is not None
        current = retry
        entry: dict[str, Any] = {"attempt": attempt, "missed_cups": [int(n) + 1 for n in np.flatnonzero(~engaged)],
                                 "aim_offsets_mm": np.zeros((4, 2)).tolist(), "started_s": round(now, 4),
                                 "drop_mm": round(drop, 1), "shift_s": round(float(retry.info["reattach_shift_s"]), 3)}
        attempts.append(entry)
        ctx.events.emit("reattach", run, attempt=attempt, missed_cups=entry["missed_cups"],
                        aim_offsets_mm=entry["aim_offsets_mm"])
        before = run.track.predict_mm(now)
        _move(ctx, run, top, low, limits.robot_fast_speed_mm_s, guard)
        down_s = ctx.waits.now_s()
        deadline = down_s + REMEASURE_TIMEOUT_S
        fresh = _wait_for_fresh(ctx, run, down_s, deadline)
        entry["fresh_samples"] = len(fresh)
        entry["remeasured_s"] = round(ctx.waits.now_s() - down_s, 3)
        if len(fresh) < FRESH_SAMPLES:
            entry["ended_s"] = round(ctx.waits.now_s(), 4)
            record["still_missed_cups"] = entry["missed_cups"]
            record["not_remeasured"] = (f"the cups were lowered {drop + limits.stroke_mm:.0f} mm to re-measure the "
                                        f"tips, but the tracker measured them {len(fresh)} time(s) in "
                                        f"{REMEASURE_TIMEOUT_S:g} s "
                                        f"(wanted {FRESH_SAMPLES}): the stall has left the cameras' view, or they are "
                                        "still hidden")
            raise Aborted(f"the teats are not where the plan put the cups: cups "
                          f"{', '.join(map(str, entry['missed_cups']))} missed together at the top of the rise, and "
                          f"{record['not_remeasured']}; retracting instead of rising again blind")
        after = run.track.predict_mm(ctx.waits.now_s())
        if before is not None and after is not None:
            entry["udder_shift_mm"] = np.round(np.asarray(after, float) - np.asarray(before, float), 2).tolist()
        left = max(deadline - ctx.waits.now_s(), 0.0)
        entry["aimed"] = follower.wait_aimed(tuple(range(4)), timeout_s=left) if left > 0 else False
        _move(ctx, run, low, T_start, limits.robot_fast_speed_mm_s, guard)
        _move(ctx, run, T_start, top, rise_speed_mm_s, guard)
        engaged = np.array(ctx.cups.engaged(), bool)
        entry["engaged_after"] = [bool(e) for e in engaged]
        entry["ended_s"] = round(ctx.waits.now_s(), 4)
        if engaged.all():
            break
    record["all_engaged"] = bool(engaged.all())
    record["still_missed_cups"] = [int(n) + 1 for n in np.flatnonzero(~engaged)]
    return record
