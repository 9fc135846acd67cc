"""/api/v1/experiments — the thesis's experiments from the console (issue 8).

GET  /experiments                         the catalogue and the runs (viewer)
POST /experiments/{name}/runs             {"seed", "quick"} → a run id (operator; 409 while another
                                          experiment or a cup job runs; 404 unknown experiment)
GET  /experiments/{name}/runs/{id}        status, progress, summary JSON, report files (viewer)
GET  /experiments/{name}/runs/{id}/files/{file}   report.md, summary.json, CSV, PNG (viewer)
Progress goes out as "experiment" WS events.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from server.auth import Operator, Viewer
from server.experiment_runs import RunConflict, experiment_runs
from server.routers.deps import ServicesDep
from server.schemas import ExperimentRun, Experiments, StartRun, file_answer

router = APIRouter(prefix="/experiments", tags=["experiments"])


@router.get("", response_model=Experiments)
def catalogue(principal: Viewer, services: ServicesDep) -> dict:
    runs = experiment_runs(services)
    return {"experiments": runs.catalogue(), "runs": runs.runs()}


@router.post("/{name}/runs", status_code=202, response_model=ExperimentRun)
def start(name: str, principal: Operator, services: ServicesDep, body: StartRun | None = None) -> dict:
    body = body or StartRun()
    try:
        run = experiment_runs(services).start(name, body.seed, body.quick)
    except KeyError as error:
        raise HTTPException(404, str(error.args[0])) from None
    except RunConflict as error:
        raise HTTPException(409, str(error)) from None
    services.recorder.record("experiment", {"event": "started", "experiment": name, "run_id": run.run_id,
                                            "seed": body.seed, "quick": body.quick}, actor=principal.name)
    return run.as_dict()


@router.get("/{name}/runs/{run_id}", response_model=ExperimentRun)
def run(name: str, run_id: int, principal: Viewer, services: ServicesDep) -> dict:
    try:
        return experiment_runs(services).run(name, run_id).as_dict()
    except KeyError as error:
        raise HTTPException(404, str(error.args[0])) from None


@router.get("/{name}/runs/{run_id}/files/{file_name}", response_class=FileResponse,
            responses=file_answer(None, "report.md, summary.json, a CSV, a PNG or an SVG"))
def report_file(name: str, run_id: int, file_name: str, principal: Viewer, services: ServicesDep) -> FileResponse:
    try:
        path, media_type = experiment_runs(services).report_file(name, run_id, file_name)
    except KeyError as error:
        raise HTTPException(404, str(error.args[0])) from None
    return FileResponse(path, media_type=media_type)
