"""/api/v1/calibration — the console's stereo and camera→robot calibration (issue 7, "In the console").

Viewer: status, detection overlay, captures and thumbnails, runs, plots, saved list, compare, export.
Operator: capture, auto-capture (simulation), run a calibration, run the camera→robot re-fit.
Admin: save, import, activate, keep the old T_robot_camera.
The work lives in server/calibration_service.py; progress goes out as "calibration" WS events.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import Response

from server.auth import Admin, Operator, Viewer
from server.calibration_service import Busy, CalibrationService, NotFound, calibration_service
from server.routers.deps import ServicesDep
from server.schemas import (AutoCapture, BoardDetection, CalibrationCapture, CalibrationCaptures,
                            CalibrationComparison, CalibrationOverview, CalibrationStatus, CalibrationTask, CaptureBody,
                            Deleted, RefitBody, RunBody, Saved, SavedList, SaveBody, file_answer)

router = APIRouter(prefix="/calibration", tags=["calibration"])

MAX_UPLOAD_BYTES = 2_000_000


def get_calibration(services: ServicesDep) -> CalibrationService:
    return calibration_service(services)


CalibrationDep = Annotated[CalibrationService, Depends(get_calibration)]


def _call(fn, *args, **kwargs):
    """NotFound → 404, Busy → 409; BadInput passes through (422 by the app's handler)."""
    try:
        return fn(*args, **kwargs)
    except NotFound as error:
        raise HTTPException(404, str(error)) from None
    except Busy as error:
        raise HTTPException(409, str(error)) from None


@router.get("", response_model=CalibrationOverview)
def status(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {**calibration.status(), "saved": calibration.saved(), "runs": calibration.tasks()}


@router.get("/detect", response_model=BoardDetection)
def detect(principal: Viewer, calibration: CalibrationDep, cam: Annotated[str, Query()] = "left") -> dict:
    return _call(calibration.detect, cam)


@router.get("/captures", response_model=CalibrationCaptures)
def captures(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {"captures": calibration.captures()}


@router.post("/captures", status_code=201, response_model=CalibrationCapture)
def capture(principal: Operator, calibration: CalibrationDep, body: CaptureBody | None = None) -> dict:
    return _call(calibration.capture_live, None if body is None else body.frame_id)


@router.delete("/captures", response_model=Deleted)
def clear_captures(principal: Operator, calibration: CalibrationDep) -> dict:
    return {"deleted": calibration.clear_captures()}


@router.get("/captures/{capture_id}/thumb.jpg", response_class=Response,
            responses=file_answer("image/jpeg", "the thumbnail"))
def thumbnail(capture_id: int, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.thumbnail, capture_id), media_type="image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600"})


@router.delete("/captures/{capture_id}", response_model=Deleted)
def delete_capture(capture_id: int, principal: Operator, calibration: CalibrationDep) -> dict:
    _call(calibration.delete_capture, capture_id)
    return {"deleted": capture_id}


@router.post("/sim/auto-capture", status_code=202, response_model=CalibrationTask)
def auto_capture(body: AutoCapture, principal: Operator, calibration: CalibrationDep) -> dict:
    return _call(calibration.start_sim_capture, body.n_pairs, body.seed).as_dict()


@router.post("/runs", status_code=202, response_model=CalibrationTask)
def start_run(principal: Operator, calibration: CalibrationDep, body: RunBody | None = None) -> dict:
    body = body or RunBody()
    return _call(calibration.start_run, body.capture_ids, body.drop_outliers).as_dict()


@router.get("/runs/{run_id}", response_model=CalibrationTask)
def run(run_id: int, principal: Viewer, calibration: CalibrationDep) -> dict:
    return _call(calibration.task, run_id).as_dict()


@router.get("/runs/{run_id}/plots/{figure}.png", response_class=Response,
            responses=file_answer("image/png", "the figure"))
def plot(run_id: int, figure: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.plot, run_id, figure), media_type="image/png")


@router.get("/saved", response_model=SavedList)
def saved(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {"saved": calibration.saved(), "active": calibration.active_name}


@router.post("/saved", status_code=201, response_model=Saved)
def save(body: SaveBody, principal: Admin, calibration: CalibrationDep) -> dict:
    return _call(calibration.save_run, body.run_id, body.name, principal.name, body.overwrite)


@router.post("/saved/{name}/activate", response_model=CalibrationStatus)
def activate(name: str, principal: Admin, calibration: CalibrationDep, services: ServicesDep) -> dict:
    answer = _call(calibration.activate, name, principal.name)
    services.audit.record(principal, "calibration_activate", target=name, detail={"stale": answer.get("stale")})
    return answer


@router.get("/saved/{name}/export.yaml", response_class=Response,
            responses=file_answer("application/x-yaml", "OpenCV YAML"))
def export_yaml(name: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.export_yaml, name), media_type="application/x-yaml",
                    headers={"Content-Disposition": f'attachment; filename="{name}.yaml"'})


@router.get("/saved/{name}/export.mat", response_class=Response,
            responses=file_answer("application/x-matlab-data", "the toolbox's Calib_Results_stereo.mat"))
def export_mat(name: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.export_mat, name), media_type="application/x-matlab-data",
                    headers={"Content-Disposition": f'attachment; filename="Calib_Results_stereo_{name}.mat"'})


@router.post("/import", status_code=201, response_model=Saved)
async def import_file(request: Request, principal: Admin, calibration: CalibrationDep,
                      name: Annotated[str, Query(min_length=1, max_length=64)],
                      filename: Annotated[str, Query(min_length=1, max_length=255,
                                                     description="the uploaded file's name: .mat, .yaml or .yml")],
                      overwrite: Annotated[bool, Query(description="replace an existing calibration of that name")] = False
                      ) -> dict:
    """The request body is the file's bytes (Content-Type: application/octet-stream)."""
    data = await request.body()
    if not data:
        raise HTTPException(422, "file: the upload is empty")
    if len(data) > MAX_UPLOAD_BYTES:
        raise HTTPException(413, f"file: larger than {MAX_UPLOAD_BYTES} bytes; a calibration file is a few kB")
    return _call(calibration.import_file, name, filename, data, overwrite)


@router.get("/compare", response_model=CalibrationComparison)
def compare(principal: Viewer, calibration: CalibrationDep, a: Annotated[str, Query()],
            b: Annotated[str | None, Query(description="default: the active calibration")] = None) -> dict:
    return _call(calibration.compare, a, b or calibration.active_name)


@router.post("/camera-robot", status_code=202, response_model=CalibrationTask)
def refit(principal: Operator, calibration: CalibrationDep, body: RefitBody | None = None) -> dict:
    body = body or RefitBody()
    click = None if body.click is None else {"left": list(body.click.left), "right": list(body.click.right)}
    return _call(calibration.start_refit, body.points, body.seed, principal.name, body.visits, click).as_dict()


@router.post("/camera-robot/keep", response_model=CalibrationStatus)
def keep(principal: Admin, calibration: CalibrationDep, services: ServicesDep) -> dict:
    answer = _call(calibration.keep_transform, principal.name)
    services.audit.record(principal, "calibration_keep", target=calibration.active_name,
                          detail={"stale": answer.get("stale")})
    return answer
