"""Automatic apply, opt-in (issue 17 item 3): detect the teats on the newest pair and, only when the
detection is sure of all four, make the selection and apply it — no operator in the loop.

- `GET /api/v1/teats/auto_apply` (viewer): `{"enabled", "min_score", "changed_by", "changed_at"}`.
  Off at every start of the console.
- `POST /api/v1/teats/auto_apply {"enabled": bool, "min_score": float in (0, 1]}` (operator): the
  switch; every change is recorded (kind "auto_apply") with the operator who made it.
- `POST /api/v1/teats/detect_and_apply` (operator; an automation client): refused with 409 while
  auto-apply is off, a job runs, the E-stop is latched or Apply would be refused (the same reasons
  as POST /apply, server/readiness.py). Otherwise it detects on the newest grabbed pair (frozen feeds
  or not: a new one first when the cameras were idle) as POST /teats/detect does, and refuses with
  422 naming each teat that lacks a pixel in an image or scores below `min_score`. Only then it posts
  the detection's pixels as the selection (as an operator's eight clicks at those pixels would) and
  applies it through POST /apply's own function (server/routers/jobs.py `start_apply`: the same
  checks, the misidentification check included). The job's "requested" record says
  `"automatic": true` with the detection's frame, scores and the threshold. 202 with the job.
"""

from __future__ import annotations

import threading
from datetime import UTC, datetime
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from server.auth import Operator, Viewer
from server.control import require_control
from server.routers.deps import ServicesDep
from server.schemas import AutoApplied, AutoApply, AutoApplySetting
from server.services import BadInput, Services

router = APIRouter(prefix="/teats", tags=["selection"])

NEW_PAIR_TIMEOUT_S = 10.0  # wall time: the grabber's own pace, when the cameras were idle
# One detect_and_apply at a time in this process: a second one's selection must not replace the
# tracked tips of the job the first one is starting.
_ONE_AT_A_TIME = threading.Lock()


def _setting(services: Services) -> dict[str, Any]:
    with services._lock:
        return dict(services.auto_apply)


@router.get("/auto_apply", response_model=AutoApplySetting)
def get_auto_apply(principal: Viewer, services: ServicesDep) -> dict[str, Any]:
    return _setting(services)


@router.post("/auto_apply", response_model=AutoApplySetting)
def set_auto_apply(body: AutoApply, principal: Operator, services: ServicesDep) -> dict[str, Any]:
    with services._lock:
        before = dict(services.auto_apply)
        services.auto_apply.update(enabled=body.enabled,
                                   min_score=before["min_score"] if body.min_score is None else float(body.min_score),
                                   changed_by=principal.name,
                                   changed_at=datetime.now(UTC).isoformat(timespec="milliseconds"))
        after = dict(services.auto_apply)
    services.recorder.record("auto_apply", {"enabled": after["enabled"], "min_score": after["min_score"],
                                            "was": {"enabled": before["enabled"], "min_score": before["min_score"]}},
                             actor=principal.name)
    services.audit.record(principal, "settings_change", target="auto_apply",
                          detail={"enabled": after["enabled"], "min_score": after["min_score"],
                                  "was": {"enabled": before["enabled"], "min_score": before["min_score"]}})
    services.bus.publish("auto_apply", after)
    return after


@router.post("/detect_and_apply", status_code=202, response_model=AutoApplied)
async def detect_and_apply_route(principal: Operator, services: ServicesDep) -> Any:
    return await run_in_threadpool(detect_and_apply, principal, services)


def detect_and_apply(principal: Any, services: Services) -> Any:
    require_control(services, principal, "detect_and_apply")  # 409 naming the holder (server/control.py)
    if not _ONE_AT_A_TIME.acquire(blocking=False):
        raise HTTPException(409, "another detect_and_apply is running; try again when it has answered")
    try:
        return _detect_and_apply(principal, services)
    finally:
        _ONE_AT_A_TIME.release()


def _detect_and_apply(principal: Any, services: Services) -> Any:
    from server.readiness import apply_blockers, refusal  # noqa: PLC0415
    from server.routers.detect import detect  # noqa: PLC0415
    from server.routers.jobs import Apply, start_apply  # noqa: PLC0415

    setting = _setting(services)
    if not setting["enabled"]:
        raise HTTPException(409, "auto-apply is off: an operator switches it on with POST /api/v1/teats/auto_apply "
                                 '{"enabled": true, "min_score": ...}')
    # What would refuse the apply is checked before anything is selected: a selection made now would
    # replace the tips the live tracker follows for a running job.
    blockers = apply_blockers(services)
    if blockers:
        status, content = refusal(blockers)
        return JSONResponse(status_code=status, content={**content, "detail": f"auto-apply: {content['detail']}"})
    if services.estop_state().get("latched"):
        raise HTTPException(409, "auto-apply: E-stop is latched: POST /api/v1/reset first")
    executor = services.executor
    if executor is not None and executor.state().get("busy"):
        raise HTTPException(409, "auto-apply: a job is running; one job at a time")
    detection = detect(services, _newest_frame_id(services))
    summary = _summary(detection, setting["min_score"])
    problems = _problems(detection, setting["min_score"])
    if problems:
        message = "auto-apply: not sure of every teat, nothing selected or applied: " + "; ".join(problems)
        return JSONResponse(status_code=422, content={"detail": message, "message": message, "detection": summary})
    selection = services.select(detection["frame_id"], [t["left"] for t in detection["teats"]],
                                [t["right"] for t in detection["teats"]], snap=False, sigma_px=None,
                                actor=principal.name)
    answer = start_apply(principal, services, Apply(selection_id=selection["selection_id"]),
                         record={"automatic": True, "detection": summary})
    if isinstance(answer, JSONResponse):  # refused by a check of POST /apply (409/422 with its reasons)
        return answer
    return {**answer, "automatic": True, "detection": summary}


def _newest_frame_id(services: Services) -> int:
    """The newest grabbed pair (frozen feeds or not); one grabbed from now when the cameras were idle."""
    hub = services.hub
    idle = bool(hub.idle)
    newest = hub.newest_grabbed_id()
    pair = hub.newest_after(newest if idle else None, NEW_PAIR_TIMEOUT_S)
    if pair is None:
        raise BadInput("frame_id", f"no new frame pair in {NEW_PAIR_TIMEOUT_S:.0f} s: check the cameras")
    return pair.frame_id


def _summary(detection: dict[str, Any], min_score: float) -> dict[str, Any]:
    return {"frame_id": detection["frame_id"], "min_score": min_score,
            "scores": [t["score"] for t in detection["teats"]],
            "teats": [{k: t.get(k) for k in ("id", "left", "right", "score", "source")} for t in detection["teats"]]}


def _problems(detection: dict[str, Any], min_score: float) -> list[str]:
    """Why this detection is not applied automatically, per teat (empty: every teat is sure)."""
    problems = []
    for teat in detection["teats"]:
        unseen = [side for side in ("left", "right") if teat.get(side) is None]
        if unseen:
            problems.append(f"teat {teat['id']} not found in the {' and '.join(unseen)} image")
        if teat["score"] < min_score:
            problems.append(f"teat {teat['id']} score {teat['score']:.3f} < min_score {min_score:.3f}")
    return problems
