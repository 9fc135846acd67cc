"""The console's experiment runs (issue 8: "each experiment is a command and a page in the console,
with a progress bar").

`ExperimentRuns` starts one experiment at a time (server.experiments.framework.run_experiment) in a
background thread, with its report written to `<data_dir>/experiments/<run_id>-<name>/`; progress
goes out as "experiment" WS events. Never while a cup job runs (the experiments build their own
simulated lab, but they share the machine's two cores with the executor's timing).
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from server.events import jsonable
from server.per_console import one_per_console

__all__ = ["ExperimentRuns", "experiment_runs", "REPORT_TYPES"]

log = logging.getLogger(__name__)

REPORT_TYPES = {".md": "text/markdown; charset=utf-8", ".png": "image/png", ".csv": "text/csv; charset=utf-8",
                ".json": "application/json", ".svg": "image/svg+xml"}


class RunConflict(RuntimeError):
    """409: another experiment or a cup job is running."""


@dataclass
class ExperimentRun:
    run_id: int
    name: str
    seed: int
    quick: bool
    out_dir: Path
    status: str = "running"
    progress: float = 0.0
    message: str = "starting"
    error: str | None = None
    summary: dict[str, Any] | None = None
    started_at: float = field(default_factory=time.time)
    finished_at: float | None = None

    def as_dict(self) -> dict[str, Any]:
        files = sorted(p.name for p in self.out_dir.iterdir() if p.is_file()) if self.out_dir.is_dir() else []
        return jsonable({"run_id": self.run_id, "experiment": self.name, "seed": self.seed, "quick": self.quick,
                         "status": self.status, "progress": round(self.progress, 4), "message": self.message,
                         "error": self.error, "summary": self.summary, "files": files,
                         "started_at": self.started_at, "finished_at": self.finished_at})


def experiment_runs(services: Any) -> ExperimentRuns:
    """The console's one ExperimentRuns (made on first use; kept on the Services object)."""
    return one_per_console(services, "experiment_runs", ExperimentRuns)


class ExperimentRuns:
    def __init__(self, services: Any) -> None:
        from server.experiments.framework import discover_experiments  # noqa: PLC0415

        self.services = services
        self.experiments = discover_experiments()
        self.root = Path(services.settings.data_dir) / "experiments"
        self._runs: dict[int, ExperimentRun] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def catalogue(self) -> list[dict[str, Any]]:
        return [{"name": e.name, "description": e.description, "needs_truth": e.needs_truth,
                 "long_variant": e.long_variant, "params": list(e.params)} for e in self.experiments.values()]

    def _job_running(self) -> bool:
        executor = self.services.executor
        if executor is None:
            return False
        try:
            return bool(executor.state().get("busy"))
        except Exception:  # noqa: BLE001
            return False

    def start(self, name: str, seed: int, quick: bool) -> ExperimentRun:
        experiment = self.experiments.get(name)
        if experiment is None:
            raise KeyError(f"name: no experiment {name!r}; the experiments are {sorted(self.experiments)}")
        with self._lock:
            running = [r for r in self._runs.values() if r.status == "running"]
            if running:
                raise RunConflict(f"experiment {running[0].name} (run {running[0].run_id}) is running; one at a time")
            if self._job_running():
                raise RunConflict("a cup job is running: experiments wait until it has finished")
            run_id = next(self._ids)
            run = ExperimentRun(run_id, name, seed, quick, self.root / f"{run_id}-{name}")
            self._runs[run_id] = run
        thread = threading.Thread(target=self._work, args=(run, experiment), name=f"experiment-{name}", daemon=True)
        thread.start()
        return run

    def _work(self, run: ExperimentRun, experiment: Any) -> None:
        from server.experiments.framework import ExperimentContext, run_experiment  # noqa: PLC0415

        last = [0.0]

        def progress(fraction: float, message: str) -> None:
            run.progress, run.message = fraction, message
            now = time.monotonic()
            if now - last[0] >= 0.1 or fraction >= 1.0:  # at most ~10 events a second
                last[0] = now
                self.services.bus.publish("experiment", {"event": "progress", "run_id": run.run_id,
                                                         "experiment": run.name, "progress": round(fraction, 4),
                                                         "message": message}, keep=False)

        try:
            report = run_experiment(experiment, ExperimentContext(seed=run.seed, out_dir=run.out_dir, quick=run.quick,
                                                                  on_progress=progress))
            run.summary = json.loads(json.dumps(report.summary()))
            run.status, run.progress, run.message = "done", 1.0, "done"
        except Exception as error:  # noqa: BLE001 - reported in the run; the console keeps going
            log.exception("experiment %s failed", run.name)
            run.status, run.error, run.message = "failed", f"{type(error).__name__}: {error}", "failed"
        run.finished_at = time.time()
        self.services.bus.publish("experiment", {"event": "finished", **run.as_dict()})

    def run(self, name: str, run_id: int) -> ExperimentRun:
        with self._lock:
            run = self._runs.get(run_id)
        if run is None or run.name != name:
            raise KeyError(f"run_id: no run {run_id} of experiment {name!r}")
        return run

    def runs(self) -> list[dict[str, Any]]:
        with self._lock:
            runs = list(self._runs.values())
        return [r.as_dict() for r in runs]

    def report_file(self, name: str, run_id: int, file_name: str) -> tuple[Path, str]:
        run = self.run(name, run_id)
        suffix = Path(file_name).suffix.lower()
        # Only plain file names inside the run's own folder: no path can leave it.
        if "/" in file_name or "\\" in file_name or file_name.startswith(".") or suffix not in REPORT_TYPES:
            raise KeyError(f"file: {file_name!r} is not a report file (md, png, csv, json, svg)")
        path = run.out_dir / file_name
        if not path.is_file():
            raise KeyError(f"file: run {run_id} has no {file_name!r}" + ("" if run.status != "running" else " yet"))
        return path, REPORT_TYPES[suffix]
