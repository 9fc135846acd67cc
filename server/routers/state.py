"""GET /api/v1/state — robot pose, effector joints, cups, vacuum, job, faults, E-stop latch, cow,
cameras. Answered from the state monitor's latest sample (server/services.py), so no request
waits on a device; `events` gives the recent event log for the dashboard."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from server.auth import Viewer
from server.routers.deps import ServicesDep
from server.schemas import Events, State

router = APIRouter(tags=["state"])


@router.get("/state", response_model=State, response_class=JSONResponse)
async def state(principal: Viewer, services: ServicesDep) -> Response:
    """The composed snapshot, serialised once per tick by the monitor (no per-request encoding: the
    bytes are sent as they are; the model documents them)."""
    return Response(services.monitor.snapshot_json(), media_type="application/json",
                    headers={"Cache-Control": "no-store"})


@router.get("/events", response_model=Events)
def events(principal: Viewer, services: ServicesDep, limit: Annotated[int, Query(ge=1, le=500)] = 100) -> dict:
    return {"events": services.bus.recent(limit)}
