"""What stops Apply now, each reason in words with what to do (issue 19 item 2).

`apply_blockers(services)` is asked by POST /api/v1/apply (server/routers/jobs.py), which refuses
with every reason at once, and by the state monitor (/state's `apply_blockers`), so the operator
page shows them before anyone presses Apply. The reasons, in the order an operator fixes them:
no active calibration, no or a stale camera→robot transform, a device not connected, the axes not
homed (bring-up waiting, running, failed, or needed again after a device came back).

A reason's `status` is the HTTP status it stands for: 422 for the stale transform (as before:
"camera→robot transform is stale: run the re-fit"), 409 for the rest (the console's state, not the
request, is what is wrong). The selection, the E-stop latch and the plan are checked after these,
as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Blocker", "apply_blockers", "refusal"]

STALE_MESSAGE = "camera→robot transform is stale: run the re-fit"  # = server.calibration_service.STALE_MESSAGE


@dataclass(frozen=True)
class Blocker:
    code: str       # no_calibration, no_transform, stale_transform, device_disconnected, not_homed, bringing_up,
    #                 recovery_needed (server/crash_recovery.py)
    message: str
    status: int = 409

    def as_json(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message}


def apply_blockers(services: Any) -> list[Blocker]:
    reasons: list[Blocker] = []
    lab = services.lab
    rig = getattr(lab, "rig", None)
    if rig is None:
        why = getattr(lab, "calibration_error", None) or "no calibration file was loaded"
        reasons.append(Blocker("no_calibration", f"no active calibration ({why}): make one on the calibration page "
                                                 "(capture the board, run, save, activate) or fix calibration.file"))
    elif getattr(rig, "T_robot_camera", None) is None:
        reasons.append(Blocker("no_transform", "the active calibration has no camera→robot transform: run the "
                                               "camera→robot procedure on the calibration page"))
    if getattr(services, "calibration_stale", False):
        reasons.append(Blocker("stale_transform", STALE_MESSAGE, 422))
    devices = getattr(services, "devices", None)
    if devices is not None:
        for status in devices.not_connected():
            reasons.append(Blocker("device_disconnected",
                                   f"device {status.name} is disconnected ({status.port}): {status.error}; "
                                   f"fix: {status.fix}; then Reconnect (setup page, dashboard) or POST /api/v1/devices/"
                                   f"{status.name}/reconnect"))
    recovery = getattr(services, "recovery", None)  # server/crash_recovery.py: a job the console never saw end
    if recovery is not None and recovery.needed:
        reasons.insert(0, Blocker("recovery_needed", f"job {', '.join(recovery.job_ids)} was interrupted (the console "
                                                     "stopped while it ran): confirm the recovery first — the panel "
                                                     "under the top bar, or POST /api/v1/recovery {\"confirm\": true}; "
                                                     "it retracts from where the "
                                                     f"devices are (recovery {recovery.state})"))
    bringup = getattr(services, "bringup", {}) or {}
    state = bringup.get("state")
    if state == "running":
        reasons.append(Blocker("bringing_up", "the lab is still being brought up (homing); try again in a few seconds"))
    elif state == "waiting":  # bring-up starts by itself once the motion devices are connected
        reasons.append(Blocker("not_homed", f"axes not homed: {bringup.get('error') or 'bring-up is waiting'}"))
    elif state in ("failed", "needed"):
        reasons.append(Blocker("not_homed", f"axes not homed: {bringup.get('error') or state}; home them with "
                                            "Home axes (setup page, dashboard) or POST /api/v1/bringup"))
    return reasons


def refusal(reasons: list[Blocker]) -> tuple[int, dict[str, Any]]:
    """The status and JSON body of Apply refused for `reasons` (one message naming all of them)."""
    message = "; ".join(reason.message for reason in reasons)
    status = 422 if all(reason.status == 422 for reason in reasons) else 409
    return status, {"detail": message, "message": message, "reasons": [reason.as_json() for reason in reasons]}
