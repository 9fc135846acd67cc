"""GET /api/v1/health — no sign-in needed: status, version, mode ("sim" or "hardware")."""

from __future__ import annotations

from fastapi import APIRouter

from server.routers.deps import ServicesDep
from server.schemas import Health

router = APIRouter(prefix="/health", tags=["health"])


@router.get("", response_model=Health)
def health(services: ServicesDep) -> dict:
    scene = services.scene3d
    return {"status": "ok", "version": services.version, "mode": services.lab.mode,
            "viser_port": None if scene is None else getattr(scene, "port", None)}
