"""GET /api/v1/recovery (viewer) and POST /api/v1/recovery {"confirm": true} (operator, audited): after a
restart that found a job the console never saw end, nothing moves until an operator confirms the
recovery — the retract from where the devices are and every cup accounted for (server/crash_recovery.py).

POST answers 202 at once with the recovery "running"; GET (or /state's `recovery`) says how it went.
409 when none is needed, one is running, or the E-stop input is pressed; 409 naming the holder when
another operator holds control of the robot; 422 when `confirm` is not true.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from server.auth import Operator, Viewer
from server.control import require_control
from server.crash_recovery import RecoveryRefused
from server.routers.deps import ServicesDep
from server.schemas import Recovery, RecoveryConfirm
from server.services import BadInput, Services

router = APIRouter(prefix="/recovery", tags=["recovery"])

NOT_NEEDED = {"needed": False, "state": "not needed", "job_ids": [], "interrupted_at_start": [], "result": None,
              "how": None}


def _recovery(services: Services):  # noqa: ANN202
    return services.recovery


@router.get("", response_model=Recovery)
def recovery(principal: Viewer, services: ServicesDep) -> dict:
    found = _recovery(services)
    return NOT_NEEDED if found is None else found.as_json()


@router.post("", status_code=202, response_model=Recovery)
def confirm(body: RecoveryConfirm, principal: Operator, services: ServicesDep) -> dict:
    if not body.confirm:
        raise BadInput("confirm", "must be true: the recovery moves the robot (down, arms folded, out through the "
                                  "cow's entry point) — confirm it only with the stall clear of people")
    found = _recovery(services)
    if found is None or not found.needed:
        raise HTTPException(409, "recovery: none is needed (no interrupted job waits for one)")
    require_control(services, principal, "recovery")
    try:
        started = found.confirm(principal)
    except RecoveryRefused as error:
        raise HTTPException(409, f"recovery: {error}") from None
    services.audit.record(principal, "recovery", target=",".join(found.job_ids),
                          detail={"job_ids": list(found.job_ids)})
    return started
