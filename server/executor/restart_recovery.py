"""After a console restart that found an interrupted job: the "recovery needed" latch and the one
confirmed retract from wherever the devices are (issue 18, "Crashes").

The console (server/crash_recovery.py) latches the executor's one latch (latch.py) with
`recovery_source(job_id)` before anything can move: the send gate stays closed, no job starts,
`reset()` refuses (a reset must not let the robot be driven from under a cow without the retract)
and the executor's state is "recovery_needed". Only `retract_after_restart`, called by the
executor once an operator has confirmed, clears it — and runs, with the executor claimed by a
"recovery" run so that no job can start meanwhile:

1. the E-stop input must be released;
2. the devices are made commandable (`Recovery.recover_devices`: robot reset, linear unlock,
   servos enabled and homed — nothing moves); the servo drives get the planner's profile;
3. `Recovery.retract` from where the devices ARE (read from them now, never from the journal):
   down by the stroke, the arms folded home, out through the cow's entry point if the flange is
   under the cow, to neutral. Under the cow: the flange between her legs — past the entry point
   along the legs band's centreline and inside its outer half-width. Beside her (the cup stand's
   side, ahead of neutral): out along the aisle first, back to neutral's distance at the same y,
   then to neutral — the retrieval's own route (core/planning/retrieval.py): a straight line from
   the stand to neutral would sweep the effector through her hind leg. The entry point and the band
   are the only things taken from the journal: where the gap between her legs was for the teats
   the job was given.

If the retract cannot finish (a device fault, an E-stop meanwhile), the latch is left latched by
what stopped it and the console still needs a recovery (server/crash_recovery.py keeps that).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.errors import DeviceError
from server.executor.actions import Cancelled
from server.executor.context import ExecutorContext
from server.executor.errors import ResetRefusedError, TargetRefusedError
from server.executor.recovery import Recovery
from server.executor.run_state import Estopped, Failed, JobRun

__all__ = ["RECOVERY_PREFIX", "recovery_source", "is_recovery_source", "retract_after_restart", "under_the_cow",
           "EntryOnly"]

RECOVERY_PREFIX = "recovery needed"
UNDER_COW_MARGIN_MM = 1.0   # the flange counts as under the cow once this far past the entry point (along the band)


def recovery_source(job_ids: list[str]) -> str:
    """The latch's source for interrupted job(s): names them and says what to do."""
    return (f"{RECOVERY_PREFIX}: job {', '.join(job_ids)} was interrupted (the console stopped while it ran); "
            "nothing moves until an operator confirms the recovery: POST /api/v1/recovery {\"confirm\": true}")[:300]


def is_recovery_source(source: str | None) -> bool:
    return source is not None and source.startswith(RECOVERY_PREFIX)


@dataclass(frozen=True)
class EntryOnly:
    """What `Recovery.retract` reads of a job's application plan: its entry pose (no legs band moving
    with a stall: a rotary job's tracking is not kept across a restart)."""

    info: dict[str, Any] = field(default_factory=dict)
    envelope: Any = None


def under_the_cow(T_robot_flange: Any, entry_pose: Any | None, band: Any | None) -> bool:
    """The flange is between her legs: past the entry point along the legs band (core/planning/envelope.py
    LegsEnvelope) and inside its outer half-width. False without an entry point or a band."""
    if entry_pose is None or band is None:
        return False
    along, lateral = band.along_lateral(np.asarray(T_robot_flange, float)[:2, 3])
    entry_along, _ = band.along_lateral(np.asarray(entry_pose, float)[:2, 3])
    return bool(float(along) > float(entry_along) + UNDER_COW_MARGIN_MM
                and abs(float(lateral)) < float(band.outer_half_width_mm))


def retract_after_restart(ctx: ExecutorContext, recovery: Recovery, run: JobRun,
                          entry_pose: Any | None, band: Any | None = None) -> dict[str, Any]:
    """Clear the recovery latch and retract (module docstring). Returns {ok, under_cow, start_mm, end_mm,
    reason}; the latch is cleared only by this and stays latched by whatever stopped a failed retract."""
    lab, latch = ctx.lab, ctx.latch
    if not is_recovery_source(latch.source) and latch.is_latched:
        raise ResetRefusedError(f"latched by {latch.source}: reset that first, then confirm the recovery")
    try:
        inputs = lab.io.inputs()
    except DeviceError as error:
        raise ResetRefusedError(f"cannot read the inputs ({error}); check the robot controller link") from error
    if inputs.get("estop"):
        raise ResetRefusedError("the E-stop input is active: release the E-stop button, then confirm the recovery")
    source = latch.source
    latch.clear()
    result: dict[str, Any] = {"ok": False, "under_cow": False, "reason": None}
    try:
        recovery.recover_devices()
        limits = ctx.limits
        for servo in lab.servos:  # the planner's servo limits are the drives' profile (as prepare_lab sets)
            if hasattr(servo, "speed_rad_s"):
                servo.speed_rad_s = limits.servo_speed_rad_s
                servo.accel_rad_s2 = limits.servo_acceleration_rad_s2
        T = np.asarray(lab.robot.pose(), float)
        result["start_mm"] = np.round(T[:3, 3], 3).tolist()
        entry = None if entry_pose is None else np.asarray(entry_pose, float)
        under = under_the_cow(T, entry, band)
        way_out, result["way_out"] = None, "straight to neutral"
        if under:
            way_out, result["way_out"] = entry, "through the entry point"
        elif float(T[0, 3]) > float(limits.neutral_xyz[0]) + UNDER_COW_MARGIN_MM:
            way_out = T.copy()  # beside her: back along the aisle to neutral's distance first
            way_out[0, 3] = float(limits.neutral_xyz[0])
            result["way_out"] = "along the aisle"
        # the retract goes out through `entry_pose` (at its down height) before neutral when under_cow is set
        run.under_cow = way_out is not None
        run.application = None if way_out is None else EntryOnly({"entry_pose": way_out})  # type: ignore[assignment]
        result["under_cow"] = under
        recovery.retract(run)
        result["end_mm"] = np.round(np.asarray(lab.robot.pose(), float)[:3, 3], 3).tolist()
        result["ok"] = True
    except Estopped:
        result["reason"] = f"stopped by the E-stop ({latch.source}) before the retract ended"
    except (DeviceError, TimeoutError, TargetRefusedError, Cancelled, Failed) as error:
        ctx.stop_all(f"recovery retract failed: {error}"[:200])
        result["reason"] = f"the retract failed: {type(error).__name__}: {error}"
        latch.latch(f"fault: recovery retract failed: {error}"[:300])
    except BaseException:
        if not latch.is_latched and source is not None:
            latch.latch(source)  # an unexpected error: nothing may move until someone looks
        raise
    return result
