"""POST /api/v1/selection — eight clicked pixels → teats, misidentification verdict, placement
(thesis §3.2.4–3.2.5); GET /api/v1/teats — the current estimates.

Pixels are floats in full-resolution image pixels (the client zooms, §5.2), teats in the
thesis's order 1–4. `snap` refines each click to the hole's centroid (core/vision/snap_to_tip.py).
Optional `sigma_px` (> 0) or `covariance_px2` (2×2 symmetric positive definite; its largest
eigenvalue's root is used as the isotropic click σ) set the pixel uncertainty.

A teat not visible in one image (outside it, or hidden by a leg) is `null` in place of its
[u, v] in that image's list, e.g. `"right": [null, [u, v], [u, v], [u, v]]`: it becomes a row of
NaN for the estimation (server/estimation.py), which places that teat from the cow's stored
pattern fitted to the other clicks (its teat then has `"source": "pattern"`, the others
`"stereo"`). Snapping skips it (its snap report says "not visible"). Refused with 422 naming
the field, e.g. `right[0]`: a null when the cow in the stall has no stored pattern, a teat null
in both images, fewer than two teats clicked in both.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator
from starlette.concurrency import run_in_threadpool

from server.auth import Operator, Viewer
from server.control import require_control
from server.routers.deps import ServicesDep
from server.services import BadInput
from server.timing import Phases

router = APIRouter(tags=["selection"])


def four_pixels(value: Any) -> list[list[float] | None]:
    """Four [u, v] pixels (finite numbers), or null for a teat not visible in this image."""
    if not isinstance(value, (list, tuple)):
        raise ValueError("expected four [u, v] pixels (teats 1–4), null for a teat not visible in this image")
    if len(value) != 4:
        raise ValueError(f"expected four [u, v] pixels (teats 1–4), got {len(value)}")
    pixels: list[list[float] | None] = []
    for index, point in enumerate(value):
        if point is None:  # not visible in this image
            pixels.append(None)
            continue
        if not isinstance(point, (list, tuple)) or len(point) != 2:
            raise ValueError(f"point {index} (teat {index + 1}): expected [u, v], or null if it is not visible "
                             f"in this image; got {point!r:.40}")
        pair = []
        for x in point:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ValueError(f"point {index} (teat {index + 1}): pixel coordinates must be numbers")
            if not math.isfinite(float(x)):
                raise ValueError(f"point {index} (teat {index + 1}): pixel coordinates must be finite (no NaN/inf)")
            pair.append(float(x))
        pixels.append(pair)
    return pixels


class Selection(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame_id: int = Field(ge=0)
    left: list[list[float] | None]
    right: list[list[float] | None]
    snap: bool = False
    sigma_px: Annotated[float | None, Field(gt=0, le=100, allow_inf_nan=False)] = None
    covariance_px2: list[list[float]] | None = None

    _pixels = field_validator("left", "right", mode="before")(four_pixels)

    @field_validator("covariance_px2", mode="before")
    @classmethod
    def positive_definite(cls, value: Any) -> Any:
        if value is None:
            return None
        try:
            matrix = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("expected a 2×2 matrix of numbers") from None
        if matrix.shape != (2, 2):
            raise ValueError(f"expected a 2×2 matrix, got shape {matrix.shape}")
        if not np.all(np.isfinite(matrix)):
            raise ValueError("must be finite (no NaN/inf)")
        if not np.allclose(matrix, matrix.T, atol=1e-9 * max(1.0, float(np.abs(matrix).max()))):
            raise ValueError("must be symmetric")
        if np.linalg.eigvalsh(matrix).min() <= 0:
            raise ValueError("must be positive definite (both eigenvalues > 0)")
        return matrix.tolist()


@router.post("/selection")
async def select(body: Selection, principal: Operator, services: ServicesDep) -> JSONResponse:
    require_control(services, principal, "selection")  # 409 naming the holder if another operator holds control
    sigma_px = body.sigma_px
    if body.covariance_px2 is not None:
        sigma_px = float(math.sqrt(np.linalg.eigvalsh(np.asarray(body.covariance_px2)).max()))
        if sigma_px > 100:
            raise BadInput("covariance_px2", "σ above 100 px is not a click")
    phases = Phases()
    # the live tracker pauses from here, not only once a worker thread runs the selection (see held())
    with services.live.held() if services.live is not None else nullcontext(), phases("thread"):
        result = await run_in_threadpool(services.select, body.frame_id, body.left, body.right, snap=body.snap,
                                         sigma_px=sigma_px, actor=principal.name, phases=phases)
    with phases("encode"):  # already plain JSON types: skip FastAPI's encoder walk
        response = JSONResponse(result)
    response.headers["server-timing"] = phases.header()  # the steps' times, beside the middleware's `app`
    return response


@router.get("/teats")
def teats(principal: Viewer, services: ServicesDep) -> dict:
    selection = services.selection
    if selection is None:
        return {"selection_id": None, "frame_id": None, "teats": [], "misidentification": None,
                "placement": None, "cow": services.cow_tag}
    return selection
