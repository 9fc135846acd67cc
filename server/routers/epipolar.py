"""GET /api/v1/epipolar?cam=left&u=&v= — the epipolar curve of that pixel in the OTHER image
(distorted pixels, a polyline; core/stereo_rig.py), for the client to draw while clicking."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from server.auth import Viewer
from server.routers.deps import ServicesDep
from server.schemas import Epipolar

router = APIRouter(tags=["selection"])


@router.get("/epipolar", response_model=Epipolar)
def epipolar(principal: Viewer, services: ServicesDep, cam: str, u: Annotated[float, Query(allow_inf_nan=False)],
             v: Annotated[float, Query(allow_inf_nan=False)]) -> dict:
    return services.epipolar(cam, u, v)
