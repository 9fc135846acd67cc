"""The console's calibration workflow (issue 7, "In the console"; thesis §3.2.2, §3.2.4).

One `CalibrationService` per console (created on first use, kept on `Services.calibration`):

- live detection of the checkerboard in the latest frame (core.calibration.detect_board);
- captures: a frame pair kept only when BOTH cameras see the whole board, with a thumbnail;
  in simulation an automatic routine places the board at a spread of poses
  (server.calibration.sim_capture);
- runs: `calibrate_stereo` in a background thread, progress as "calibration" WS events, the
  results (RMS, per-view errors, Table 3.1) and the Figs. 3.8–3.10 plots as PNG;
- named calibrations: shipped ones in config/calibration/ (read-only) and the user's in
  `Settings.calibration_dir` (default `<data_dir>/calibrations/`; a user file shadows a shipped one
  of the same name); save, import (OpenCV YAML or Bouguet .mat), export (both), compare
  (`compare_calibrations`), activate. A name that exists (user or shipped) is never overwritten
  unless the request says `overwrite`;
- persistence (server/calibration/store.py): the YAML files, the captures as PNG pairs with their
  corners, and the active name with the stale flag in the console's SQLite; all reloaded when the
  console starts (the app creates this service in its lifespan), so a restart neither forgets a
  capture nor lifts a stale mark;
- the stale rule: activating a new stereo calibration replaces the lab's rig and marks the
  camera→robot transform STALE (two good calibrations of one rig disagree by millimetres in the
  camera frame — issue 7), so `POST /apply` is refused until the point-cloud re-fit ran
  (`run_point_cloud` against the twin in simulation) or an admin explicitly keeps the old
  T_robot_camera.

Everything here runs on the server's threads; the router only shapes requests and answers.
"""

from __future__ import annotations

import io
import itertools
import logging
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import scipy.io

from core.calibration.board import Board
from core.calibration.compare import compare_calibrations
from core.calibration.detect import detect_board
from core.calibration.figures import distortion_field, error_histogram, reprojection_errors
from core.calibration.stereo_calibration import MIN_VIEWS, StereoCalibration, StereoView, calibrate_stereo, \
    detect_stereo_views
from core.calibration.volume import working_volume_grid
from core.calibration_format import stereo_rig_from_bouguet_mat, stereo_rig_from_opencv_yaml
from core.frames import transform_points
from core.stereo_rig import StereoRig
from drivers.config_files import config_dir
from server.calibration.store import CalibrationStore, NameExists, StoredCapture
from server.camera_hub import SIDES
from server.events import jsonable
from server.per_console import one_per_console
from server.services import BadInput

__all__ = ["CalibrationService", "NotFound", "Busy", "STALE_MESSAGE", "calibration_service"]

log = logging.getLogger(__name__)

STALE_MESSAGE = "camera→robot transform is stale: run the re-fit"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
THUMB_WIDTH_PX = 200
MAX_CAPTURES = 60
DEFAULT_BOARD = Board(7, 7, 30.0)  # hardware default when no world says otherwise (thesis: 8×8 squares)


class NotFound(LookupError):
    """404: the named thing does not exist."""


class Busy(RuntimeError):
    """409: something else is running that this must not overlap."""


@dataclass
class Capture:
    capture_id: int
    view: StereoView
    thumb_jpeg: bytes
    source: str          # "live" (a frame pair) or "sim" (the automatic routine)
    frame_id: int | None
    at: float

    def as_dict(self) -> dict[str, Any]:
        return {"capture_id": self.capture_id, "source": self.source, "frame_id": self.frame_id,
                "corners": len(self.view.corners_left), "thumb": f"captures/{self.capture_id}/thumb.jpg"}


@dataclass
class Task:
    """A background run: a stereo calibration, an auto-capture or a camera→robot re-fit."""

    task_id: int
    kind: str
    status: str = "running"     # running | done | failed
    progress: float = 0.0
    message: str = "starting"
    error: str | None = None
    result: dict[str, Any] | None = None
    calibration: StereoCalibration | None = None
    started_at: float = field(default_factory=time.time)
    finished_at: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return jsonable({"run_id": self.task_id, "kind": self.kind, "status": self.status,
                         "progress": round(self.progress, 4), "message": self.message, "error": self.error,
                         "result": self.result, "started_at": self.started_at, "finished_at": self.finished_at})


def calibration_service(services: Any) -> CalibrationService:
    """The console's one CalibrationService (made on first use; kept on the Services object)."""
    return one_per_console(services, "calibration", CalibrationService)


class CalibrationService:
    def __init__(self, services: Any) -> None:
        self.services = services
        self._lock = threading.RLock()
        self._captures: dict[int, Capture] = {}
        self._tasks: dict[int, Task] = {}
        self._task_ids = itertools.count(1)
        settings = services.settings
        folder = getattr(settings, "calibration_dir", None) or Path(settings.data_dir) / "calibrations"
        self.user_dir = Path(folder)
        self.user_dir.mkdir(parents=True, exist_ok=True)
        self.store = CalibrationStore(self.user_dir, services.db)
        configured = (services.lab.config.get("calibration") or {}).get("file", "calibration/sim_lab.yaml")
        self.active_name = Path(str(configured)).stem
        self.stale = False
        self.restore_error: str | None = None
        services.calibration_stale = False  # read by POST /apply (server/routers/jobs.py)
        for stored in self.store.load_captures():
            self._captures[stored.capture_id] = Capture(
                stored.capture_id, StereoView(str(stored.capture_id), stored.corners_left, stored.corners_right),
                stored.thumb_jpeg, stored.source, stored.frame_id, stored.at)
        self._ids = itertools.count(max(self._captures, default=0) + 1)
        self._restore_active()

    def _restore_active(self) -> None:
        """The active calibration and its stale flag as the last run of the console left them."""
        state = self.store.active()
        if state is None:
            return
        try:
            rig = self.load(state.name)
            self._check_resolution(rig, "name")
        except (BadInput, NotFound) as error:
            # The active file is gone or unusable: keep the configured rig but refuse cups until
            # someone activates a calibration and re-fits (or keeps) the transform.
            self.restore_error = f"the active calibration {state.name!r} could not be restored: {error}"
            log.error("%s", self.restore_error)
            self._set_stale(True, self.restore_error, persist=False)
            return
        if state.kept_T_robot_camera is not None:
            rig = rig.with_T_robot_camera(state.kept_T_robot_camera)
        self.services.lab.rig = rig
        self.services.lab.calibration_error = None  # the console's own active calibration replaces the config's
        self.active_name = state.name
        self._set_stale(state.stale, "restored at start", persist=False)

    # -- the board and live detection ---------------------------------------------------------

    @property
    def board(self) -> Board:
        world = getattr(self.services.lab, "world", None)
        if world is not None:
            from server.calibration.sim_capture import world_board  # noqa: PLC0415

            return world_board(world)
        return DEFAULT_BOARD

    def image_size(self) -> tuple[int, int]:
        rig = self.services.lab.rig
        if rig is not None:
            return int(rig.left.width_px), int(rig.left.height_px)
        # No calibration yet (the console started without one, issue 19): the cameras say their size.
        latest = self.services.hub.peek_latest()
        if latest is not None:
            return latest.left.resolution
        try:
            return tuple(int(x) for x in self.services.lab.stereo.left.resolution)  # type: ignore[return-value]
        except Exception as error:  # noqa: BLE001 - a camera that is not open does not know its size
            raise BadInput("cameras", f"no calibration and no frame from the cameras yet ({error}): connect the "
                                      "cameras, then try again") from None

    def detect(self, cam: str) -> dict[str, Any]:
        self.services.camera(cam)
        pair = self.services.frame_pair(None)
        image = pair.frame(cam).image
        board = self.board
        found = detect_board(image, board, refine="none")
        height, width = np.shape(image)[:2]
        return {"cam": cam, "frame_id": pair.frame_id, "found": found.found, "reason": found.reason,
                "pattern": board.pattern_text, "image_size_px": [int(width), int(height)],
                "corners": None if found.corners is None else np.round(found.corners, 2).tolist()}

    # -- captures -----------------------------------------------------------------------------

    def capture_live(self, frame_id: int | None) -> dict[str, Any]:
        pair = self.services.frame_pair(frame_id)
        left, right = pair.frame("left").image, pair.frame("right").image
        return self._add_capture(left, right, source="live", frame_id=pair.frame_id)

    def _add_capture(self, left: np.ndarray, right: np.ndarray, *, source: str, frame_id: int | None) -> dict:
        with self._lock:
            if len(self._captures) >= MAX_CAPTURES:
                raise BadInput("captures", f"already {MAX_CAPTURES} captures; delete some first")
        board = self.board
        views, failures, _ = detect_stereo_views([("new", left, right)], board)
        if failures:
            raise BadInput("capture", f"both cameras must see the whole {board.pattern_text} board: {failures[0][1]}")
        with self._lock:
            capture_id = next(self._ids)
            view = views[0]
            view = StereoView(str(capture_id), view.corners_left, view.corners_right)
            capture = Capture(capture_id, view, _thumbnail(left, right, view), source, frame_id, time.time())
            self.store.save_capture(StoredCapture(capture_id, view.corners_left, view.corners_right, capture.thumb_jpeg,
                                                  source, frame_id, capture.at), left, right)
            self._captures[capture_id] = capture
        self.services.bus.publish("calibration", {"event": "captured", **capture.as_dict()})
        return capture.as_dict()

    def captures(self) -> list[dict[str, Any]]:
        with self._lock:
            return [c.as_dict() for c in self._captures.values()]

    def thumbnail(self, capture_id: int) -> bytes:
        with self._lock:
            capture = self._captures.get(capture_id)
        if capture is None:
            raise NotFound(f"capture_id: no capture {capture_id}")
        return capture.thumb_jpeg

    def delete_capture(self, capture_id: int) -> None:
        with self._lock:
            if self._captures.pop(capture_id, None) is None:
                raise NotFound(f"capture_id: no capture {capture_id}")
            self.store.delete_capture(capture_id)

    def capture_images(self, capture_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The captured pair as stored (PNG, lossless)."""
        with self._lock:
            if capture_id not in self._captures:
                raise NotFound(f"capture_id: no capture {capture_id}")
        return self.store.capture_images(capture_id)

    def clear_captures(self) -> int:
        with self._lock:
            count = len(self._captures)
            for capture_id in list(self._captures):
                self.store.delete_capture(capture_id)
            self._captures.clear()
        return count

    # -- background tasks ---------------------------------------------------------------------

    def _start(self, kind: str, work) -> Task:
        with self._lock:
            if any(t.status == "running" for t in self._tasks.values()):
                running = next(t for t in self._tasks.values() if t.status == "running")
                raise Busy(f"a calibration task is running ({running.kind} {running.task_id}); wait for it")
            task = Task(next(self._task_ids), kind)
            self._tasks[task.task_id] = task

        def progress(fraction: float, message: str) -> None:
            task.progress, task.message = min(max(float(fraction), 0.0), 1.0), message
            self.services.bus.publish("calibration", {"event": "progress", **task.as_dict()}, keep=False)

        def run() -> None:
            try:
                task.result = work(task, progress)
                task.status, task.progress, task.message = "done", 1.0, "done"
            except Exception as error:  # noqa: BLE001 - reported in the task, the console keeps running
                log.exception("calibration task %s failed", kind)
                task.status, task.error, task.message = "failed", f"{error}", "failed"
            task.finished_at = time.time()
            self.services.bus.publish("calibration", {"event": "finished", **task.as_dict()})

        threading.Thread(target=run, name=f"calibration-{kind}-{task.task_id}", daemon=True).start()
        return task

    def task(self, task_id: int, kind: str | None = None) -> Task:
        with self._lock:
            task = self._tasks.get(task_id)
        if task is None or (kind is not None and task.kind != kind):
            raise NotFound(f"run_id: no {kind or 'calibration'} run {task_id}")
        return task

    def tasks(self) -> list[dict[str, Any]]:
        with self._lock:
            return [t.as_dict() for t in self._tasks.values()]

    # -- the automatic routine (simulation) ----------------------------------------------------

    def start_sim_capture(self, n_pairs: int, seed: int) -> Task:
        world = getattr(self.services.lab, "world", None)
        if world is None or not self.services.is_sim:
            raise NotFound("the automatic board placement exists only in simulation")

        def work(task: Task, progress) -> dict:
            from server.calibration.sim_capture import sim_capture_calibration_pairs  # noqa: PLC0415

            def rendered(done: int, total: int, message: str) -> None:
                progress(0.7 * done / total, message)

            capture = sim_capture_calibration_pairs(world, n_pairs, seed, on_progress=rendered)
            added, refused = [], []
            for k, (name, left, right) in enumerate(capture.pairs):
                try:
                    added.append(self._add_capture(left, right, source="sim", frame_id=None)["capture_id"])
                except BadInput as error:
                    refused.append({"pair": name, "reason": error.message})
                progress(0.7 + 0.3 * (k + 1) / len(capture.pairs), f"detected pair {name}")
            return {"captured": added, "refused": refused}

        return self._start("auto_capture", work)

    # -- stereo calibration runs --------------------------------------------------------------

    def start_run(self, capture_ids: list[int] | None, drop_outliers: bool) -> Task:
        with self._lock:
            chosen = list(self._captures.values()) if not capture_ids else []
            for capture_id in capture_ids or []:
                if capture_id not in self._captures:
                    raise BadInput("capture_ids", f"no capture {capture_id}")
                chosen.append(self._captures[capture_id])
        if len(chosen) < MIN_VIEWS:
            raise BadInput("captures", f"a calibration needs at least {MIN_VIEWS} captured pairs, have {len(chosen)}")
        views = [c.view for c in chosen]
        board, size = self.board, self.image_size()

        def work(task: Task, progress) -> dict:
            result = calibrate_stereo(views, board, size, drop_outliers=drop_outliers,
                                      on_progress=lambda done, total, message: progress(done / total, message))
            task.calibration = result
            return _run_summary(result)

        return self._start("stereo", work)

    def run_calibration(self, run_id: int) -> StereoCalibration:
        task = self.task(run_id, "stereo")
        if task.calibration is None:
            raise Busy(f"run {run_id} has no result ({task.status})")
        return task.calibration

    def plot(self, run_id: int, figure: str) -> bytes:
        result = self.run_calibration(run_id)
        draw = PLOTS.get(figure)
        if draw is None:
            raise NotFound(f"figure: no plot {figure!r}; the plots are {sorted(PLOTS)}")
        return draw(result)

    # -- named calibrations -------------------------------------------------------------------

    def _check_name(self, name: str) -> str:
        if not NAME_PATTERN.match(name or ""):
            raise BadInput("name", "letters, digits, '_', '-' and '.' only (1–64 characters, not starting with '.')")
        return name

    def _path(self, name: str) -> tuple[Path, str]:
        self._check_name(name)
        for folder, source in ((self.user_dir, "user"), (config_dir() / "calibration", "shipped")):
            for suffix in (".yaml", ".yml"):
                path = folder / f"{name}{suffix}"
                if path.is_file():
                    return path, source
        raise NotFound(f"name: no calibration {name!r} (see GET /api/v1/calibration/saved)")

    def load(self, name: str) -> StereoRig:
        path, _ = self._path(name)
        try:
            return stereo_rig_from_opencv_yaml(path.read_text())
        except ValueError as error:
            raise BadInput("name", f"{path.name}: {error}") from None

    def saved(self) -> list[dict[str, Any]]:
        found: dict[str, dict[str, Any]] = {}
        for folder, source in ((config_dir() / "calibration", "shipped"), (self.user_dir, "user")):
            for path in sorted([*folder.glob("*.yaml"), *folder.glob("*.yml")]):
                found[path.stem] = {"name": path.stem, "source": source, "active": path.stem == self.active_name}
        return list(found.values())

    def _exists(self, name: str) -> str | None:
        """'user' or 'shipped' if a calibration of that name exists, else None."""
        try:
            return self._path(name)[1]
        except NotFound:
            return None

    def _save_named(self, name: str, rig: StereoRig, comment: str, overwrite: bool) -> Path:
        self._check_name(name)
        existing = self._exists(name)
        if existing is not None and not overwrite:
            raise BadInput("name", f"a calibration {name!r} exists already ({existing}); choose another name or "
                                   "set overwrite (nothing was overwritten)")
        if overwrite and name == self.active_name:
            raise BadInput("name", f"{name!r} is the active calibration; save under another name and activate it")
        try:
            return self.store.save(name, rig, comment=comment, overwrite=overwrite)
        except NameExists as error:
            raise BadInput("name", str(error).removeprefix("name: ")) from None

    def save_run(self, run_id: int, name: str, actor: str, overwrite: bool = False) -> dict[str, Any]:
        result = self.run_calibration(run_id)
        self._check_name(name)
        active = self.services.lab.rig
        rig = result.rig.with_T_robot_camera(None if active is None else active.T_robot_camera)
        path = self._save_named(name, rig, f"stereo calibration run {run_id}, rms {result.rms_px:.4f} px, "
                                           f"saved by {actor}; T_robot_camera copied from the active calibration "
                                           "(re-fit it after activating)", overwrite)
        return {"name": name, "source": "user", "path": path.name}

    def import_file(self, name: str, file_name: str, data: bytes, overwrite: bool = False) -> dict[str, Any]:
        self._check_name(name)
        suffix = Path(file_name or "").suffix.lower()
        try:
            if suffix == ".mat":
                rig = stereo_rig_from_bouguet_mat(data)
            elif suffix in (".yaml", ".yml"):
                rig = stereo_rig_from_opencv_yaml(data.decode("utf-8"))
            else:
                raise BadInput("file", f"unknown format {suffix or '(no extension)'!r}: upload a Bouguet "
                                       "Calib_Results_stereo.mat or an OpenCV .yaml/.yml")
        except UnicodeDecodeError:
            raise BadInput("file", "the YAML file is not UTF-8 text") from None
        except ValueError as error:
            if isinstance(error, BadInput):
                raise
            raise BadInput("file", str(error)) from None
        self._check_resolution(rig, "file")
        self._save_named(name, rig, f"imported from {Path(file_name).name}", overwrite)
        return {"name": name, "source": "user", "T_robot_camera": rig.T_robot_camera is not None}

    def _check_resolution(self, rig: StereoRig, field: str) -> None:
        width, height = self.image_size()
        for side in SIDES:
            model = getattr(rig, side)
            if (model.width_px, model.height_px) != (width, height):
                raise BadInput(field, f"the {side} camera of this calibration is {model.width_px}×{model.height_px} "
                                      f"but the lab's cameras are {width}×{height}; it is for another camera or "
                                      "resolution (nothing was saved or changed)")

    def export_yaml(self, name: str) -> bytes:
        path, _ = self._path(name)
        return path.read_bytes()

    def export_mat(self, name: str) -> bytes:
        return rig_to_bouguet_mat(self.load(name))

    def _load_as(self, field_name: str, name: str | None) -> StereoRig:
        """`load(name)` for the request field `field_name`: its errors name that field, not `name`."""
        if name is None:
            raise BadInput(field_name, "no calibration is active to compare with: name one (GET /api/v1/calibration/saved)")
        try:
            return self.load(name)
        except BadInput as error:
            raise BadInput(field_name, error.message) from None
        except NotFound as error:
            raise NotFound(f"{field_name}: {str(error).removeprefix('name: ')}") from None

    def compare(self, a: str, b: str | None) -> dict[str, Any]:
        """`a` against `b` (the request's query parameters; b None: no calibration is active)."""
        rig_a, rig_b = self._load_as("a", a), self._load_as("b", b)
        try:
            comparison = compare_calibrations(rig_a, rig_b)
        except ValueError as error:
            raise BadInput("b", str(error).removeprefix("b: ")) from None
        body = {"a": a, "b": b, "camera_frame": comparison.as_dict()}
        if rig_a.T_robot_camera is not None and rig_b.T_robot_camera is not None:
            # the figure that matters (issue 7): the same pixels, each through its own calibration
            # and its own camera→robot transform, compared in the robot frame
            in_a = transform_points(rig_a.T_robot_camera, comparison.points_a)
            in_b = transform_points(rig_b.T_robot_camera, comparison.points_b)
            distance = np.linalg.norm(in_a - in_b, axis=1)
            body["robot_frame_mm"] = {"median": float(np.median(distance)), "p95": float(np.percentile(distance, 95)),
                                      "max": float(distance.max())}
        return jsonable(body)

    # -- activation and the stale rule ----------------------------------------------------------

    def status(self) -> dict[str, Any]:
        rig = self.services.lab.rig
        try:
            size: list[int] | None = list(self.image_size())
        except BadInput:
            size = None  # no calibration and no camera frame yet: the page still loads
        return {"active": None if rig is None else self.active_name, "stale": self.stale,
                "stale_message": STALE_MESSAGE if self.stale else None,
                "calibration_error": getattr(self.services.lab, "calibration_error", None),
                "restore_error": self.restore_error, "folder": str(self.user_dir),
                "board": self.board.pattern_text, "square_mm": self.board.square_mm,
                "image_size_px": size, "captures": len(self._captures), "sim": self.services.is_sim,
                "T_robot_camera": None if rig is None or rig.T_robot_camera is None
                else np.round(rig.T_robot_camera, 4).tolist()}

    def _set_stale(self, stale: bool, reason: str, *, persist: bool = True, actor: str | None = None,
                   kept_T_robot_camera: Any = None) -> None:
        if persist:
            self.store.set_active(self.active_name, stale, kept_T_robot_camera=kept_T_robot_camera, actor=actor,
                                  reason=reason)
        self.stale = stale
        self.services.calibration_stale = stale
        self.services.bus.publish("calibration", {"event": "stale" if stale else "fresh", "reason": reason,
                                                  "active": self.active_name})

    def activate(self, name: str, actor: str) -> dict[str, Any]:
        self._busy_with_job("activate a calibration")
        rig = self.load(name)
        self._check_resolution(rig, "name")
        old = self.services.lab.rig
        # Keep the old T_robot_camera in the rig so selections still compute, but mark it stale:
        # it was fitted against another camera frame.
        keep_T = old.T_robot_camera if old is not None and old.T_robot_camera is not None else rig.T_robot_camera
        self.services.lab.rig = rig.with_T_robot_camera(keep_T)
        self.services.lab.calibration_error = None
        self.previous_T_robot_camera = keep_T
        self.active_name = name
        self.restore_error = None
        self._set_stale(True, f"{name} activated by {actor}", actor=actor, kept_T_robot_camera=keep_T)
        self.services.recorder.record("calibration", {"event": "activated", "name": name}, actor=actor)
        return self.status()

    def keep_transform(self, actor: str) -> dict[str, Any]:
        if self.services.lab.rig is None or self.services.lab.rig.T_robot_camera is None:
            raise BadInput("keep", "there is no camera→robot transform to keep: run the re-fit")
        self._set_stale(False, f"old T_robot_camera kept by {actor}", actor=actor,
                        kept_T_robot_camera=self.services.lab.rig.T_robot_camera)
        self.services.recorder.record("calibration", {"event": "kept_T_robot_camera", "name": self.active_name},
                                      actor=actor)
        return self.status()

    def _busy_with_job(self, what: str) -> None:
        executor = self.services.executor
        if executor is None:
            return
        try:
            busy = bool(executor.state().get("busy"))
        except Exception:  # noqa: BLE001
            busy = False
        if busy:
            raise Busy(f"a cup job is running: cannot {what} now")

    def marker_flange_mm(self) -> np.ndarray:
        """The marked point on the effector, flange frame, mm: `[calibration] marker_flange_mm` of the
        lab config (measured on the real effector); in simulation without it, what the simulated
        effector carries (`[world.marker] flange_mm`, config/world.toml)."""
        lab = self.services.lab
        configured = (lab.config.get("calibration") or {}).get("marker_flange_mm")
        if configured is not None:
            try:
                marker = np.asarray(configured, dtype=np.float64)
            except (TypeError, ValueError):
                marker = np.full(1, np.nan)
            if marker.shape != (3,) or not np.all(np.isfinite(marker)):
                raise BadInput("marker_flange_mm", f"[calibration] marker_flange_mm = {configured!r}: expected three "
                                                   "finite numbers [x, y, z] (flange frame, mm)")
            return marker
        world = getattr(lab, "world", None)
        if world is not None and self.services.is_sim and world.draws_marker:
            return world.marker.flange
        raise BadInput("marker_flange_mm", "set [calibration] marker_flange_mm = [x, y, z] (the marked point on the "
                                           "effector in the flange frame, mm) in the lab config first"
                       + ("; in simulation, or enable [world.marker] in config/world.toml" if world is not None else ""))

    def start_refit(self, points: int, seed: int, actor: str, visits: int = 2, click: Any = None) -> Task:
        """The point-cloud camera→robot procedure (issue 7 (b)) with the lab's robot, the same in
        simulation as on hardware: at each pose, after the robot reports stopped, a pair is taken
        from the lab's cameras (the camera hub: `LiveImages`) and the marker snapped in both images
        near the pixels the current calibration predicts (server.calibration.camera_to_robot_procedure.
        SnapMarkerObserver); poses where that fails (the teat rig hides the marker, the snaps
        disagree) are dropped and named. In simulation the world draws the marker on the twin's
        true flange in every frame.

        click: {"left": [u, v], "right": [u, v]} — the operator's click on the marker in both images
        at the robot's current pose; needed when no camera→robot transform is current (hardware
        bring-up): the procedure then follows the marker from the click through small moves to a
        rough transform first (bootstrap_from_click). Given while a transform is current, the
        click is used all the same.

        Saves into the active calibration (a user copy when the active one is shipped) and clears
        the stale mark. In simulation the result carries `sim_check`: the tips over the working
        volume against the ground truth as the robot realises it (the acceptance figure) and
        against the simulated world's frame (+ the robot's Table 5.4 mean error), after the fit."""
        from server.calibration.camera_to_robot_procedure import (  # noqa: PLC0415
            SnapMarkerObserver,
            bootstrap_from_click,
            check_click,
            cloud_targets_camera,
            poses_for_marker_targets,
            run_point_cloud,
            save_T_robot_camera,
        )

        lab = self.services.lab
        world = getattr(lab, "world", None)
        sim = world is not None and self.services.is_sim
        if points < 6:
            raise BadInput("points", "a point cloud needs at least 6 robot positions")
        marker = self.marker_flange_mm()
        rig = lab.rig
        if rig is None:
            raise BadInput("calibration", "no active stereo calibration: make one (capture, run, save) and activate "
                                          "it before the camera→robot procedure")
        supervisor = getattr(self.services, "devices", None)
        robot = None if supervisor is None else supervisor.status("robot")
        if robot is not None and robot.state != "connected":
            raise Busy(f"the camera→robot procedure needs the robot, which is {robot.state} ({robot.port}): "
                       f"{robot.error}; reconnect it first")
        if click is not None:
            try:
                check_click(click, self.image_size(), "click")
            except ValueError as error:
                field_name, _, message = str(error).partition(": ")
                raise BadInput(field_name, message) from None
        elif rig.T_robot_camera is None:
            raise BadInput("click", "no camera→robot transform is current to predict the marker from: put the "
                                    "marker in both cameras' view and click its dot in each image (click.left, "
                                    "click.right), or import a calibration that has T_robot_camera")
        self._busy_with_job("move the robot for the re-fit")
        if self.services.estop_state().get("latched"):
            raise Busy("E-stop is latched: POST /api/v1/reset first")
        twin = lab.twins.get("robot") if sim else None
        if sim and twin is None:
            raise Busy("the simulated robot twin is not available")
        speed = "fast" if sim else "slow"
        dot_mm = world.marker.dot_diameter_mm if sim else 3.0

        def work(task: Task, progress) -> dict:
            images = LiveImages(self.services.hub)
            guess = rig.T_robot_camera
            bootstrap = None
            home = lab.robot.pose()
            try:
                start = 0.0
                if click is not None:
                    bootstrap = bootstrap_from_click(lab.robot, images, rig, marker_flange_mm=marker, click=click,
                                                     speed=speed, observer_options={"dot_diameter_mm": dot_mm},
                                                     on_progress=lambda d, t, m: progress(0.15 * d / t, m))
                    guess, start = bootstrap.T_robot_camera, 0.15
                observer = SnapMarkerObserver(images, rig, T_robot_camera_guess=guess, dot_diameter_mm=dot_mm)
                poses = poses_for_marker_targets(transform_points(guess, cloud_targets_camera(rig, points, seed)),
                                                 marker)
                cloud = run_point_cloud(lab.robot, observer, rig, poses=poses, marker_flange_mm=marker, speed=speed,
                                        visits=visits,
                                        on_progress=lambda d, t, m: progress(start + (0.9 - start) * d / t, m))
            finally:
                lab.robot.move_linear(home, speed=speed, wait=True)
            progress(0.95, "saving into the active calibration")
            lab.rig = save_T_robot_camera(rig, cloud.rigid.T_robot_camera, self._active_user_path(),
                                          comment=f"T_robot_camera re-fitted by {actor} (point cloud, "
                                                  f"{len(cloud.points_camera)} points × {visits} visits, marker "
                                                  "snapped in both images of the lab's cameras"
                                                  + (", started from a click)" if click is not None else ")"))
            self._set_stale(False, f"re-fit by {actor}", actor=actor)
            self.services.recorder.record("calibration", {"event": "refit", "name": self.active_name,
                                                          "rms_mm": cloud.as_dict()["rigid"]["rms_mm"]}, actor=actor)
            body = {**cloud.as_dict(), "saved_as": self.active_name,
                    "marker": {"accepted": observer.accepted, "rejected": len(observer.rejected),
                               "flange_mm": marker.tolist(), "pairs": images.pairs,
                               "images": "the lab's cameras (camera hub), each pair grabbed after the robot stopped"}}
            if bootstrap is not None:
                body["click_start"] = bootstrap.as_dict()
            if sim:
                from server.calibration.sim_session import sim_ground_truth_check  # noqa: PLC0415

                body["sim_check"] = sim_ground_truth_check(world, twin, lab.rig, cloud.rigid.T_robot_camera)
            return body

        return self._start("camera_robot", work)

    def _active_user_path(self) -> Path:
        """Where the active calibration is written: its user file (a user copy of a shipped one)."""
        return self.user_dir / f"{self._check_name(self.active_name)}.yaml"


class LiveImages:
    """The camera hub's frames as (left, right) images for SnapMarkerObserver: a pair whose grab
    STARTED after the call (the robot has stopped by then). The hub stamps a pair when its read
    finishes, so the first pair finished after the call may have been exposed before it (while the
    robot still moved): the pair after that one is taken. Errors: frozen feeds, no new frame."""

    def __init__(self, hub: Any, *, timeout_s: float = 5.0) -> None:
        self.hub = hub
        self.timeout_s = float(timeout_s)
        self.pairs = 0

    def __call__(self) -> tuple[np.ndarray, np.ndarray]:
        asked = time.monotonic()
        deadline = asked + self.timeout_s
        boundary: float | None = None   # when the first pair finished after the call
        while True:
            if self.hub.frozen is not None:
                raise RuntimeError("the camera feeds are frozen: unfreeze them for the re-fit")
            pair = self.hub.latest()
            if pair is not None and pair.grabbed_monotonic_s > asked:
                if boundary is None:
                    boundary = pair.grabbed_monotonic_s
                elif pair.grabbed_monotonic_s > boundary:
                    self.pairs += 1
                    return pair.frame("left").image, pair.frame("right").image
            if time.monotonic() > deadline:
                raise RuntimeError(f"no new camera frame within {self.timeout_s:g} s")
            time.sleep(0.01)


# -- pictures ---------------------------------------------------------------------------------


def _thumbnail(left: np.ndarray, right: np.ndarray, view: StereoView) -> bytes:
    """Both images side by side, THUMB_WIDTH_PX wide each, the detected corners drawn (JPEG)."""
    tiles = []
    for image, corners in ((left, view.corners_left), (right, view.corners_right)):
        colour = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        scale = THUMB_WIDTH_PX / colour.shape[1]
        small = cv2.resize(colour, (THUMB_WIDTH_PX, round(colour.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        for u, v in corners * scale:
            cv2.circle(small, (int(round(u)), int(round(v))), 1, (0, 200, 0), -1)
        tiles.append(small)
    ok, encoded = cv2.imencode(".jpg", np.hstack(tiles), [cv2.IMWRITE_JPEG_QUALITY, 80])
    return encoded.tobytes()


def _run_summary(result: StereoCalibration) -> dict[str, Any]:
    per_view = [{"capture_id": int(name) if name.isdigit() else name, "left_px": float(l), "right_px": float(r)}
                for name, (l, r) in zip(result.view_names, result.per_view_rms_px)]
    return jsonable({"rms_px": result.rms_px, "views": len(result.view_names), "dropped_views": list(result.dropped_views),
                     "per_view_rms_px": per_view, "table_3_1": result.table_3_1(),
                     "plots": [f"plots/{name}.png" for name in PLOTS]})


def _figure(ncols: int) -> tuple[Any, Any]:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    from matplotlib.figure import Figure  # noqa: PLC0415 - no pyplot state: safe from any thread

    fig = Figure(figsize=(4.2 * ncols, 3.8))
    return fig, fig.subplots(1, ncols)


def _png_figure(fig: Any) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    return buffer.getvalue()


def plot_reprojection(result: StereoCalibration) -> bytes:
    """Fig. 3.8: the reprojection error (reprojected − detected) of every corner, per camera."""
    fig, axes = _figure(2)
    for ax, side in zip(axes, SIDES):
        errors = reprojection_errors(result, side)
        ax.plot(errors[:, 0], errors[:, 1], "+", ms=4)
        limit = float(np.max(np.abs(errors))) * 1.1 or 1.0
        ax.set(xlim=(-limit, limit), ylim=(-limit, limit), xlabel="u error (px)", ylabel="v error (px)",
               title=f"{side}: reprojection error (Fig. 3.8)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    return _png_figure(fig)


def plot_histograms(result: StereoCalibration) -> bytes:
    """Fig. 3.9: histograms of the u and v reprojection errors, per camera."""
    fig, axes = _figure(2)
    for ax, side in zip(axes, SIDES):
        histogram = error_histogram(reprojection_errors(result, side))
        edges = np.asarray(histogram["edges"])
        centres, width = 0.5 * (edges[1:] + edges[:-1]), float(edges[1] - edges[0])
        ax.bar(centres - width / 4, histogram["u"], width / 2, label="u")
        ax.bar(centres + width / 4, histogram["v"], width / 2, label="v")
        ax.set(xlabel="error (px)", ylabel="corners", title=f"{side}: error histogram (Fig. 3.9)")
        ax.legend()
    return _png_figure(fig)


def plot_distortion(result: StereoCalibration) -> bytes:
    """Fig. 3.10: how far the lens distortion moves each pixel, across the image, per camera."""
    fig, axes = _figure(2)
    for ax, side in zip(axes, SIDES):
        camera = getattr(result.rig, side)
        pixels, shift = distortion_field(camera)
        magnitude = np.linalg.norm(shift, axis=1)
        ax.quiver(pixels[:, 0], pixels[:, 1], shift[:, 0], shift[:, 1], magnitude, angles="xy")
        ax.set(xlim=(0, camera.width_px), ylim=(camera.height_px, 0), title=f"{side}: distortion, max "
               f"{magnitude.max():.1f} px (Fig. 3.10)", xlabel="u (px)", ylabel="v (px)")
        ax.set_aspect("equal")
    return _png_figure(fig)


PLOTS = {"reprojection": plot_reprojection, "histogram": plot_histograms, "distortion": plot_distortion}


def rig_to_bouguet_mat(rig: StereoRig) -> bytes:
    """The rig as Bouguet's Calib_Results_stereo.mat variables (1σ std × 3 as his *_error), MATLAB v5."""
    variables: dict[str, Any] = {"om": rig.om.reshape(3, 1), "T": rig.T.reshape(3, 1),
                                 "nx": float(rig.left.width_px), "ny": float(rig.left.height_px)}
    for side in SIDES:
        model = getattr(rig, side)
        variables.update({f"fc_{side}": model.fc.reshape(2, 1), f"cc_{side}": model.cc.reshape(2, 1),
                          f"alpha_c_{side}": float(model.alpha_c), f"kc_{side}": model.kc.reshape(5, 1)})
        std = getattr(model, "std", None)
        if std is not None:
            variables.update({f"fc_{side}_error": 3 * np.asarray(std.fc).reshape(2, 1),
                              f"cc_{side}_error": 3 * np.asarray(std.cc).reshape(2, 1),
                              f"alpha_c_{side}_error": 3 * float(std.alpha_c),
                              f"kc_{side}_error": 3 * np.asarray(std.kc).reshape(5, 1)})
    if rig.om_std is not None:
        variables["om_error"] = 3 * rig.om_std.reshape(3, 1)
    if rig.T_std is not None:
        variables["T_error"] = 3 * rig.T_std.reshape(3, 1)
    buffer = io.BytesIO()
    scipy.io.savemat(buffer, variables)
    return buffer.getvalue()
