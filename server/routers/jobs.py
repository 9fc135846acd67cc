"""POST /api/v1/apply → a job id (409 busy, E-stop latched, or what is missing — server/readiness.py: no
calibration, a device not connected, axes not homed — each in `reasons`; 422 stale transform, no valid plan);
GET /api/v1/jobs, GET /api/v1/jobs/{id} (steps, timings, per-cup outcome). The executor
(server/executor) runs the plan; this router only hands it the latest selection."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import JSONResponse

from server.auth import Operator, Viewer
from server.control import require_control
from server.events import jsonable
from server.routers.deps import ServicesDep
from server.schemas import Applied, Apply, Job, Jobs
from server.services import BadInput, NoExecutorError, Services
from server.stall_prediction import PlatformUnreadable, platform_json, stall_prediction

router = APIRouter(tags=["jobs"])


def _executor(services: Services) -> Any:
    if services.executor is None:
        raise NoExecutorError("the job executor is not available in this build; apply and jobs are disabled")
    return services.executor


def _as_dict(job: Any) -> dict:
    if hasattr(job, "as_dict"):
        return jsonable(job.as_dict())
    if hasattr(job, "to_json"):
        return jsonable(job.to_json())
    return jsonable(job if isinstance(job, dict) else vars(job))


@router.post("/apply", status_code=202, response_model=Applied)
def apply(principal: Operator, services: ServicesDep, body: Apply | None = None) -> dict:
    return start_apply(principal, services, body)


def start_apply(principal: Any, services: Services, body: Apply | None = None, *,
                record: dict[str, Any] | None = None) -> dict | JSONResponse:
    """POST /apply's work, for other routers too (server/routers/auto_apply.py): every check, then the
    job; `record` is added to the job's "requested" record (e.g. `automatic` and the detection's scores).
    Refused (409 naming the holder) when another operator holds control of the robot (server/control.py)."""
    executor = _executor(services)
    require_control(services, principal, "apply")
    from server.readiness import apply_blockers, refusal  # noqa: PLC0415

    blockers = apply_blockers(services)  # no calibration, stale transform, a device not connected, not homed
    if blockers:
        status, content = refusal(blockers)
        return JSONResponse(status_code=status, content=content)
    if body is not None and body.wait_for_selection:
        return _apply_before_selection(principal, services, executor)
    result, selection = services.selection_result, services.selection
    if result is None or selection is None:
        raise BadInput("selection", "no selection yet: POST /api/v1/selection first")
    if body is not None and body.selection_id is not None and body.selection_id != selection.get("selection_id"):
        raise BadInput("selection_id", f"selection {body.selection_id} is not the latest "
                                       f"({selection.get('selection_id')}); select again")
    if services.estop_state().get("latched"):
        raise HTTPException(409, "E-stop is latched: POST /api/v1/reset first")
    if not selection.get("usable", False):
        reasons = list((selection.get("placement") or {}).get("reasons") or [])
        verdict = selection.get("misidentification") or {}
        if verdict.get("status") == "rejected":
            reasons.append(f"misidentification: {verdict.get('reason')}")
        raise HTTPException(422, "plan: the latest selection cannot be applied: " + ("; ".join(reasons) or "unusable"))
    from drivers.errors import DeviceError  # noqa: PLC0415
    from server.executor.errors import EstopLatchedError, JobBusyError, NoValidPlanError  # noqa: PLC0415

    live = services.live
    # The live tracker's view of the tips (server/live_tracking.py): the arms follow it, a teat that
    # moves aborts, the cup retries have it. Without it (not following: no selection tracked yet) the
    # job runs on the clicks alone, as the record says.
    watch = live.watch if live is not None and live.following else None
    # The tips where the tracker sees them now (the clicks carried forward by every pair since) and
    # the instant of that pair; before its first pair, the clicks and the instant they were made.
    tips, observed_at_s = result.tips_robot_mm, selection.get("timestamp_s")
    from server.live_tracking import CamerasLostError  # noqa: PLC0415

    try:
        latest = watch() if watch is not None else None
    except CamerasLostError as error:  # the cameras stopped: no job on teats nobody sees
        raise HTTPException(503, f"device {error.device}: {error}; nothing was moved") from None
    if latest is not None:
        tips, observed_at_s = latest[0], latest[1]
    try:  # a rotary parlour: the stall predicted from the platform encoder (None: a standing stall)
        predict = stall_prediction(services, tips, observed_at_s)
    except PlatformUnreadable as error:
        raise HTTPException(503, f"{error}; nothing was moved") from None
    try:
        job_id = executor.start_job(teats_robot_mm=tips, schedule=services.settings.schedule,
                                    cow_tag=services.cow_tag, teat_watch=watch, predict_tips_at=predict,
                                    observed_at_s=None if observed_at_s is None else float(observed_at_s))
    except (JobBusyError, EstopLatchedError) as error:
        raise HTTPException(409, str(error)) from None
    except NoValidPlanError as error:
        raise HTTPException(422, f"plan: {error}") from None
    except DeviceError as error:  # reading where the devices are failed: nothing was sent, say which device
        raise HTTPException(503, f"device {error.device}: {error}; nothing was moved") from None
    services.recorder.record("job", {"event": "requested", "selection_id": selection.get("selection_id"),
                                     "teats_tracked": watch is not None,
                                     "platform": platform_json(predict), **(record or {})},
                             job_id=str(job_id), actor=principal.name, frame_id=selection.get("frame_id"))
    services.audit.record(principal, "apply", target=job_id,
                          detail={"selection_id": selection.get("selection_id"), "cow": services.cow_tag,
                                  "automatic": bool((record or {}).get("automatic", False))})
    return {"job_id": job_id, "selection_id": selection.get("selection_id"), "teats_tracked": watch is not None,
            "platform": platform_json(predict)}


def _apply_before_selection(principal: Any, services: Services, executor: Any) -> dict:
    """The retrieval now; the next usable selection's tips go to this job (Services.select)."""
    from drivers.errors import DeviceError  # noqa: PLC0415
    from server.executor.errors import EstopLatchedError, JobBusyError, NoValidPlanError  # noqa: PLC0415

    if services.estop_state().get("latched"):
        raise HTTPException(409, "E-stop is latched: POST /api/v1/reset first")
    if services.settings.schedule != "overlapped":
        raise BadInput("wait_for_selection", "the sequential schedule retrieves only once the teats are known; "
                                             "select first, or run the overlapped schedule")
    live = services.live
    if live is not None:  # the job's teats are the next selection's, not one made before it
        live.stop_following("a job waits for the next selection")
    try:
        job_id = executor.start_job(schedule="overlapped", cow_tag=services.cow_tag,
                                    teat_watch=None if live is None else live.watch)
    except (JobBusyError, EstopLatchedError) as error:
        raise HTTPException(409, str(error)) from None
    except NoValidPlanError as error:
        raise HTTPException(422, f"plan: {error}") from None
    except DeviceError as error:
        raise HTTPException(503, f"device {error.device}: {error}; nothing was moved") from None
    with services._lock:
        services.waiting_job_id = job_id
    services.recorder.record("job", {"event": "requested", "waiting_for_selection": True}, job_id=str(job_id),
                             actor=principal.name)
    services.audit.record(principal, "apply", target=job_id,
                          detail={"waiting_for_selection": True, "cow": services.cow_tag, "automatic": False})
    return {"job_id": job_id, "selection_id": None, "teats_tracked": live is not None,
            "waiting_for_selection": True, "platform": None}


JOBS_PAGE_DEFAULT = 100  # what a dashboard shows; older ones a page at a time (`before`)
JOBS_PAGE_MAX = 500


@router.get("/jobs", response_model=Jobs)
def jobs(principal: Viewer, services: ServicesDep,
         limit: Annotated[int, Query(ge=1, le=JOBS_PAGE_MAX, description="how many of the newest jobs")] = JOBS_PAGE_DEFAULT,
         before: Annotated[str | None, Query(min_length=1, max_length=64,
                                             description="a job id: the page ends just before it (the previous "
                                                         "page's next_before)")] = None) -> dict:
    """The newest `limit` jobs (oldest first), or those before job `before`; `total` counts every job and
    `next_before` names the page of older ones (null: this page starts at the first job). One job whole:
    GET /jobs/{id}."""
    executor = _executor(services)
    try:
        page, total, next_before = executor.jobs_page(limit, before)
    except KeyError:
        raise HTTPException(404, f"before: no job {before!r}; give a job id from GET /jobs, or leave it out") from None
    return {"jobs": [_as_dict(job) for job in page], "total": total, "next_before": next_before}


@router.get("/jobs/{job_id}", response_model=Job)
async def job(job_id: str, principal: Viewer, services: ServicesDep) -> dict:
    # async, on the event loop, no thread: every open dashboard reads the job an event names at the same
    # moment, and twenty such requests through the thread pool grew it by twenty threads (and their SQLite
    # connections) after every job — the soak bench's threads and fds growth. The read takes no lock.
    executor = _executor(services)
    try:
        found = executor.job_snapshot(job_id)
    except KeyError:
        found = None
    if found is None:
        raise HTTPException(404, f"job_id: no job {job_id!r}")
    return _as_dict(found)
