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
from pydantic import BaseModel, ConfigDict, Field

from server.auth import Admin, Operator, Viewer
from server.calibration_service import Busy, CalibrationService, NotFound, calibration_service
from server.routers.deps import ServicesDep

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


class CaptureBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame_id: int | None = Field(default=None, ge=0, description="a buffered frame pair; default the latest")


class AutoCapture(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n_pairs: int = Field(default=20, ge=1, le=40)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class RunBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    capture_ids: list[int] | None = Field(default=None, description="default: every capture")
    drop_outliers: bool = False


class SaveBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run_id: int = Field(ge=1)
    name: str = Field(min_length=1, max_length=64)
    overwrite: bool = Field(default=False, description="replace an existing calibration of that name")


class MarkerClick(BaseModel):
    """The operator's click on the marker's dot in BOTH images (pixels, u right, v down)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    left: tuple[float, float] = Field(description="(u, v) in the left image")
    right: tuple[float, float] = Field(description="(u, v) in the right image")


class RefitBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    points: int = Field(default=48, ge=6, le=72, description="robot positions spread through the working volume")
    visits: int = Field(default=2, ge=1, le=4, description="passes through the cloud (averages the robot's "
                        "per-move error)")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    click: MarkerClick | None = Field(default=None, description="the marker's first position, clicked in both "
                                      "images at the robot's current pose: needed when no camera→robot transform "
                                      "is current (hardware bring-up); checked to lie inside the images")


@router.get("")
def status(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {**calibration.status(), "saved": calibration.saved(), "runs": calibration.tasks()}


@router.get("/detect")
def detect(principal: Viewer, calibration: CalibrationDep, cam: Annotated[str, Query()] = "left") -> dict:
    return _call(calibration.detect, cam)


@router.get("/captures")
def captures(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {"captures": calibration.captures()}


@router.post("/captures", status_code=201)
def capture(principal: Operator, calibration: CalibrationDep, body: CaptureBody | None = None) -> dict:
    return _call(calibration.capture_live, None if body is None else body.frame_id)


@router.delete("/captures")
def clear_captures(principal: Operator, calibration: CalibrationDep) -> dict:
    return {"deleted": calibration.clear_captures()}


@router.get("/captures/{capture_id}/thumb.jpg", response_class=Response)
def thumbnail(capture_id: int, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.thumbnail, capture_id), media_type="image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600"})


@router.delete("/captures/{capture_id}")
def delete_capture(capture_id: int, principal: Operator, calibration: CalibrationDep) -> dict:
    _call(calibration.delete_capture, capture_id)
    return {"deleted": capture_id}


@router.post("/sim/auto-capture", status_code=202)
def auto_capture(body: AutoCapture, principal: Operator, calibration: CalibrationDep) -> dict:
    return _call(calibration.start_sim_capture, body.n_pairs, body.seed).as_dict()


@router.post("/runs", status_code=202)
def start_run(principal: Operator, calibration: CalibrationDep, body: RunBody | None = None) -> dict:
    body = body or RunBody()
    return _call(calibration.start_run, body.capture_ids, body.drop_outliers).as_dict()


@router.get("/runs/{run_id}")
def run(run_id: int, principal: Viewer, calibration: CalibrationDep) -> dict:
    return _call(calibration.task, run_id).as_dict()


@router.get("/runs/{run_id}/plots/{figure}.png", response_class=Response)
def plot(run_id: int, figure: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.plot, run_id, figure), media_type="image/png")


@router.get("/saved")
def saved(principal: Viewer, calibration: CalibrationDep) -> dict:
    return {"saved": calibration.saved(), "active": calibration.active_name}


@router.post("/saved", status_code=201)
def save(body: SaveBody, principal: Admin, calibration: CalibrationDep) -> dict:
    return _call(calibration.save_run, body.run_id, body.name, principal.name, body.overwrite)


@router.post("/saved/{name}/activate")
def activate(name: str, principal: Admin, calibration: CalibrationDep, services: ServicesDep) -> dict:
    answer = _call(calibration.activate, name, principal.name)
    services.audit.record(principal, "calibration_activate", target=name, detail={"stale": answer.get("stale")})
    return answer


@router.get("/saved/{name}/export.yaml", response_class=Response)
def export_yaml(name: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.export_yaml, name), media_type="application/x-yaml",
                    headers={"Content-Disposition": f'attachment; filename="{name}.yaml"'})


@router.get("/saved/{name}/export.mat", response_class=Response)
def export_mat(name: str, principal: Viewer, calibration: CalibrationDep) -> Response:
    return Response(_call(calibration.export_mat, name), media_type="application/x-matlab-data",
                    headers={"Content-Disposition": f'attachment; filename="Calib_Results_stereo_{name}.mat"'})


@router.post("/import", status_code=201)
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


@router.get("/compare")
def compare(principal: Viewer, calibration: CalibrationDep, a: Annotated[str, Query()],
            b: Annotated[str | None, Query(description="default: the active calibration")] = None) -> dict:
    return _call(calibration.compare, a, b or calibration.active_name)


@router.post("/camera-robot", status_code=202)
def refit(principal: Operator, calibration: CalibrationDep, body: RefitBody | None = None) -> dict:
    body = body or RefitBody()
    click = None if body.click is None else {"left": list(body.click.left), "right": list(body.click.right)}
    return _call(calibration.start_refit, body.points, body.seed, principal.name, body.visits, click).as_dict()


@router.post("/camera-robot/keep")
def keep(principal: Admin, calibration: CalibrationDep, services: ServicesDep) -> dict:
    answer = _call(calibration.keep_transform, principal.name)
    services.audit.record(principal, "calibration_keep", target=calibration.active_name,
                          detail={"stale": answer.get("stale")})
    return answer
