"""Who holds control of the robot (server/control.py; issue 18).

- `GET /control` (viewer): the holder (token id, name, role, since, what took it) or null, and you.
- `POST /control/take` (operator): you hold control from now, whoever held it (recorded in the audit
  log with whom it was taken from). Already yours: nothing changes.
- `POST /control/release` (operator): no one holds control (the next operator to select or apply takes
  it). Only the holder releases it: 409 naming the holder otherwise; nothing to release: 200.
"""

from __future__ import annotations

from fastapi import APIRouter

from server.auth import Operator, Principal, Viewer
from server.control import announce
from server.routers.deps import ServicesDep
from server.schemas import ControlState, Holder, You
from server.services import Services

router = APIRouter(prefix="/control", tags=["control"])


def _state(services: Services, principal: Principal, previous=None) -> ControlState:
    holder = services.control.holder
    return ControlState(holder=None if holder is None else Holder(**holder.as_json()),
                        you=You(token_id=principal.token_id, name=principal.name, role=principal.role),
                        yours=holder is not None and holder.token_id == principal.token_id,
                        previous=None if previous is None else Holder(**previous.as_json()))


@router.get("")
def control(principal: Viewer, services: ServicesDep) -> ControlState:
    return _state(services, principal)


@router.post("/take")
def take(principal: Operator, services: ServicesDep) -> ControlState:
    previous, changed = services.control.take(principal)
    if changed:
        services.audit.record(principal, "control_take", target=principal.name,
                              detail={"implicit": False, "from": None if previous is None else previous.as_json()})
        announce(services)
    return _state(services, principal, previous)


@router.post("/release")
def release(principal: Operator, services: ServicesDep) -> ControlState:
    released = services.control.release(principal)  # ControlRefused (409) if another token holds it
    if released is not None:
        services.audit.record(principal, "control_release", target=principal.name, detail={"reason": "released"})
        announce(services)
    return _state(services, principal, released)
