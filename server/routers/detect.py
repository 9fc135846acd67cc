"""POST /api/v1/teats/detect — find the four teat tips in a buffered stereo pair with no clicks
(issue 17; core/vision/teat_detect.py).

Body `{"frame_id": int, "scene": "lab" | "parlour" | "auto"}`, both optional: the newest pair when
`frame_id` is absent; `scene` picks what is looked for (core/vision/teat_candidates.py: "lab" the
dummy rig's and the lab herd's holed tips, "parlour" real-looking rounded teats with no hole, "auto"
both and the answer whose teats score more), the console's `detect_scene` setting when absent —
never the simulated world's own scene, which is truth. The pair is found as the selection finds its
frame (the camera hub's recent-frames buffer: 422 naming `frame_id` when it is not buffered); the
detection uses the active calibration, the selection's triangulation method and click σ, and the
stored pattern of the cow in the stall when she has one. Answer:

    {"frame_id", "scene", "teats": [{"id", "left": [u, v] | null, "right": [u, v] | null,
      "robot_mm": [x, y, z] | null, "sigma_mm": [sx, sy, sz] | null, "score", "source"} × 4],
     "candidates": {"left": n, "right": n}, "cow", "notes": [...], "elapsed_ms"}

`left`/`right` go into `POST /api/v1/selection` as they are (null: not found in that image) and give
the selection the operator's eight clicks at those pixels would; `source` says how a teat was placed
("stereo", "pattern": seen in one image or none and placed from her pattern, "missing": not placed).
Nothing is selected or recorded here: the operator confirms by sending the selection. `scene` in
the answer is the scene the teats were found as (with "auto": the one kept).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from server.auth import Operator
from server.routers.deps import ServicesDep
from server.schemas import DetectRequest, Detection
from server.services import BadInput, Services

router = APIRouter(prefix="/teats", tags=["selection"])


def _round(values: Any, digits: int) -> list[float] | None:
    if values is None:
        return None
    return [round(float(v), digits) for v in np.asarray(values, dtype=np.float64).ravel()]


def _pixel(values: Any) -> list[float] | None:
    # full precision: the selection must get exactly the pixels the positions were computed from
    return None if values is None else [float(v) for v in np.asarray(values, dtype=np.float64)]


def detect(services: Services, frame_id: int | None, scene: str | None = None) -> dict[str, Any]:
    """The detection of pair `frame_id` as JSON, as `scene` (None: the console's detect_scene setting)
    (BadInput for a frame not buffered or no calibration)."""
    from core.vision.teat_detect import detect_teats  # noqa: PLC0415 - OpenCV work, only when asked

    started = time.perf_counter()  # wall time: the answer's elapsed_ms, a report
    pair = services.frame_pair(frame_id)
    rig = services.rig()
    tag = services.cow_tag
    record = services.cows.get(tag) if tag is not None else None
    pattern = None if record is None else record.pattern
    settings = services.settings
    try:
        result = detect_teats(pair.left.image, pair.right.image, rig, pattern=pattern,
                              scene=scene or settings.detect_scene, method=settings.selection_method,
                              sigma_px=settings.sigma_px)
    except ValueError as error:  # e.g. a calibration without T_robot_camera
        field_name, _, message = str(error).partition(": ")
        raise BadInput(field_name if message else "detection", message or str(error)) from None
    teats = [{"id": teat.id, "left": _pixel(teat.left), "right": _pixel(teat.right),
              "robot_mm": _round(teat.robot_mm, 3), "sigma_mm": _round(teat.sigma_mm, 4),
              "score": round(teat.score, 3) if math.isfinite(teat.score) else 0.0, "source": teat.source}
             for teat in result.teats]
    elapsed_ms = (time.perf_counter() - started) * 1e3  # wall time: a report
    return {"frame_id": pair.frame_id, "scene": result.scene, "teats": teats,
            "candidates": {side: len(result.candidates[side]) for side in ("left", "right")},
            "cow": tag, "notes": list(result.notes), "elapsed_ms": round(elapsed_ms, 2)}


@router.post("/detect", response_model=Detection)
async def detect_route(principal: Operator, services: ServicesDep, body: DetectRequest | None = None) -> dict[str, Any]:
    return await run_in_threadpool(detect, services, None if body is None else body.frame_id,
                                   None if body is None else body.scene)
