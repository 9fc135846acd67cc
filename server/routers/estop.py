"""POST /api/v1/estop (every signed-in role: stop everything, latch; never subject to control) and
POST /api/v1/reset (operator; refused with 409 naming the holder when another operator holds control
of the robot, server/control.py). Both are in the audit log."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from server.auth import Operator, Viewer
from server.control import require_control
from server.routers.deps import ServicesDep
from server.schemas import EstopAnswer, ResetAnswer

router = APIRouter(tags=["estop"])


@router.post("/estop", response_model=EstopAnswer)
def estop(principal: Viewer, services: ServicesDep) -> dict:
    entry = services.estop(f"{principal.role}:{principal.name}")
    services.audit.safely(principal, "estop", detail={"stopped": entry.get("stopped"), "errors": entry.get("errors")})
    return entry


@router.post("/reset", response_model=ResetAnswer)
def reset(principal: Operator, services: ServicesDep) -> dict:
    require_control(services, principal, "reset")
    try:
        entry = services.reset(principal.name)
    except Exception as error:  # noqa: BLE001 - the executor refuses (e.g. a job still stopping): say why
        raise HTTPException(409, f"reset refused: {error}") from None
    services.audit.record(principal, "reset", detail={"errors": entry.get("errors")})
    return entry
