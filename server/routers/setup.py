"""GET /api/v1/setup: the bring-up checklist (devices connected → homed → stereo calibration →
camera→robot transform → ready), each step's state, why, and the link or button that does it —
server/setup_steps.py builds it; web/setup.html shows it."""

from __future__ import annotations

from fastapi import APIRouter

from server.auth import Viewer
from server.routers.deps import ServicesDep
from server.schemas import Setup
from server.setup_steps import setup_steps

router = APIRouter(tags=["setup"])


@router.get("/setup", response_model=Setup)
def setup(principal: Viewer, services: ServicesDep) -> dict:
    return setup_steps(services)
