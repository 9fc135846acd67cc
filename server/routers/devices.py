"""GET /api/v1/devices (each device: connected | disconnected | faulted, port, error, fix, since),
POST /api/v1/devices/{name}/reconnect (operator: close, open and hello now — server/devices.py), and
POST /api/v1/bringup (operator: home the axes again, e.g. after a device came back — server/device_watch.py)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse

from server.auth import Operator, Viewer
from server.routers.deps import ServicesDep
from server.schemas import BringUp, Devices, Reconnected
from server.services import Services

router = APIRouter(tags=["devices"])


def _supervisor(services: Services):
    if services.devices is None:
        raise HTTPException(503, "device supervision is not running (the console is starting)")
    return services.devices


@router.get("/devices", response_model=Devices)
def devices(principal: Viewer, services: ServicesDep) -> dict:
    return {"devices": _supervisor(services).as_json()}


@router.post("/devices/{name}/reconnect", response_model=Reconnected)
def reconnect(name: str, principal: Operator, services: ServicesDep) -> JSONResponse:
    """200 with the device's state when it connected; 503 with the reason (and the same body) when not."""
    from server.devices import CONNECTED, DeviceBusy, UnknownDevice  # noqa: PLC0415

    supervisor = _supervisor(services)
    try:
        status = supervisor.reconnect(name)
    except UnknownDevice as error:
        raise HTTPException(404, f"name: {error}") from None
    except DeviceBusy as error:
        raise HTTPException(409, str(error)) from None
    body = {"name": name, **supervisor.as_json()[name]}
    services.recorder.record("device", {"event": "reconnect", "by": principal.name, **body}, actor=principal.name)
    services.monitor_nudge()
    if status.state == CONNECTED:
        return JSONResponse(body)
    message = f"{name} is still {status.state}: {status.error}; fix: {status.fix}"
    return JSONResponse(status_code=503, content={**body, "detail": message, "message": message})


@router.post("/bringup", status_code=202, response_model=BringUp)
def bringup(principal: Operator, services: ServicesDep) -> dict:
    from server.device_watch import BringUpRefused, home_again  # noqa: PLC0415

    try:
        started = home_again(services)
    except BringUpRefused as error:
        raise HTTPException(409, f"bring-up refused: {error}") from None
    services.recorder.record("bringup", {"event": "requested", "by": principal.name}, actor=principal.name)
    return {"bringup": {k: v for k, v in started.items() if k != "result"}}
