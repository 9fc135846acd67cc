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

Each teat of the answer carries its final estimate in `robot_mm` (what the placement uses, equal to
`tips_robot_mm`), its triangulation in `measured_robot_mm` (null when not triangulated) and a
`source`: "stereo", "pattern", or "repaired" when the misidentification check replaced a wrong pick
with her stored pattern's prediction (server/estimation.py).
"""

from __future__ import annotations

import math
from contextlib import nullcontext

import numpy as np
from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from server.auth import Operator, Viewer
from server.control import require_control
from server.routers.deps import ServicesDep
from server.schemas import LatestSelection, Selection, SelectionAnswer, four_pixels
from server.services import BadInput
from server.timing import Phases

__all__ = ["router", "Selection", "four_pixels"]  # the body and its check live in server/schemas.py

router = APIRouter(tags=["selection"])


# The answer is plain JSON already (server/estimation.py): sent as it is, its model documents it.
@router.post("/selection", response_model=SelectionAnswer)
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


@router.get("/teats", response_model=LatestSelection)
def teats(principal: Viewer, services: ServicesDep) -> dict:
    selection = services.selection
    if selection is None:
        return {"selection_id": None, "frame_id": None, "teats": [], "misidentification": None,
                "placement": None, "cow": services.cow_tag}
    return selection
