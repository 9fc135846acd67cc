"""Where the console's calibrations live across restarts (issue 7, "save under a name; activate").

- Named calibrations: OpenCV FileStorage YAML files `<folder>/<name>.yaml` (the folder is
  `Settings.calibration_dir`, default `<data_dir>/calibrations`). A name is never overwritten
  unless the caller says `overwrite=True`; every write goes to a temporary file in the same folder,
  is fsynced, and is then linked (new name: fails if someone created it meanwhile) or renamed
  (overwrite) into place, so a crash leaves the old file or the new one, never half of one.
- Captured pairs: `<folder>/captures/<id>_left.png`, `<id>_right.png`, `<id>_thumb.jpg` and
  `<id>.json` (the detected corners, source, frame id, time). The JSON is written last: a capture
  without it is incomplete and is ignored (and cleaned up) on reload.
- The active calibration's name, whether its camera→robot transform is stale, and the transform
  kept while stale: one row of `calibration_state` in the console's SQLite (migration 103).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from core.calibration_format import stereo_rig_to_opencv_yaml
from core.stereo_rig import StereoRig
from server.storage.database import Database

__all__ = ["CalibrationStore", "ActiveState", "StoredCapture", "NameExists", "write_atomic"]

log = logging.getLogger(__name__)


class NameExists(FileExistsError):
    """A calibration of that name exists and overwrite was not asked for."""


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(target: Path, data: bytes, *, overwrite: bool) -> Path:
    """Write `data` to `target` atomically: temp file in the same folder, fsync, then rename over
    (overwrite) or hard-link into place (not overwrite: FileExistsError if `target` exists, even
    when it appeared while we wrote)."""
    folder = target.parent
    handle, temp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temp_name, 0o644)
        if overwrite:
            os.replace(temp_name, target)
        else:
            os.link(temp_name, target)  # atomic create-if-absent
            os.unlink(temp_name)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise
    _fsync_dir(folder)
    return target


@dataclass(frozen=True)
class ActiveState:
    """The row in SQLite: the active calibration's name, stale flag, and (while stale) the
    T_robot_camera kept from before the activation (None: the file's own)."""

    name: str
    stale: bool
    kept_T_robot_camera: NDArray[np.float64] | None
    updated_at: str
    actor: str | None
    reason: str | None


@dataclass(frozen=True, eq=False)
class StoredCapture:
    capture_id: int
    corners_left: NDArray[np.float64]
    corners_right: NDArray[np.float64]
    thumb_jpeg: bytes
    source: str
    frame_id: int | None
    at: float


class CalibrationStore:
    """Named calibrations and captures under `folder`; the active state in `db`."""

    def __init__(self, folder: str | os.PathLike[str], db: Database) -> None:
        self.folder = Path(folder)
        self.captures_dir = self.folder / "captures"
        self.captures_dir.mkdir(parents=True, exist_ok=True)
        self.db = db

    # -- named calibrations ---------------------------------------------------------------------

    def path(self, name: str) -> Path:
        return self.folder / f"{name}.yaml"

    def save(self, name: str, rig: StereoRig, *, comment: str | None = None, overwrite: bool = False) -> Path:
        """Write `rig` as `<name>.yaml`; NameExists if it exists and not `overwrite`."""
        target = self.path(name)
        text = stereo_rig_to_opencv_yaml(rig, comment=comment)
        try:
            return write_atomic(target, text.encode("utf-8"), overwrite=overwrite)
        except FileExistsError:
            raise NameExists(f"name: a calibration {name!r} exists already; choose another name or pass "
                             "overwrite (nothing was overwritten)") from None

    # -- the active state (SQLite) --------------------------------------------------------------

    def active(self) -> ActiveState | None:
        with self.db.reading() as conn:
            row = conn.execute(
                "SELECT active_name, t_robot_camera_stale, kept_t_robot_camera_json, updated_at, actor, reason "
                "FROM calibration_state WHERE id = 1").fetchone()
        if row is None:
            return None
        kept = None if row[2] is None else np.array(json.loads(row[2]), dtype=np.float64).reshape(4, 4)
        return ActiveState(str(row[0]), bool(row[1]), kept, str(row[3]), row[4], row[5])

    def set_active(self, name: str, stale: bool, *, kept_T_robot_camera: Any = None, actor: str | None = None,
                   reason: str | None = None) -> None:
        kept = None if kept_T_robot_camera is None else json.dumps(np.asarray(kept_T_robot_camera, float).tolist())
        with self.db.transaction() as tx:
            tx.execute(
                "INSERT INTO calibration_state (id, active_name, t_robot_camera_stale, kept_t_robot_camera_json, "
                "updated_at, actor, reason) VALUES (1, ?, ?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE SET "
                "active_name = excluded.active_name, t_robot_camera_stale = excluded.t_robot_camera_stale, "
                "kept_t_robot_camera_json = excluded.kept_t_robot_camera_json, updated_at = excluded.updated_at, "
                "actor = excluded.actor, reason = excluded.reason",
                (name, int(bool(stale)), kept, datetime.now(UTC).isoformat(timespec="milliseconds"), actor, reason))

    # -- captures -------------------------------------------------------------------------------

    def _capture_paths(self, capture_id: int) -> dict[str, Path]:
        stem = self.captures_dir / f"{capture_id:05d}"
        return {"left": Path(f"{stem}_left.png"), "right": Path(f"{stem}_right.png"),
                "thumb": Path(f"{stem}_thumb.jpg"), "meta": Path(f"{stem}.json")}

    def save_capture(self, capture: StoredCapture, left: NDArray[np.uint8], right: NDArray[np.uint8]) -> None:
        paths = self._capture_paths(capture.capture_id)
        for side, image in (("left", left), ("right", right)):
            ok, png = cv2.imencode(".png", image)
            if not ok:
                raise OSError(f"cannot encode capture {capture.capture_id} {side} as PNG")
            write_atomic(paths[side], png.tobytes(), overwrite=True)
        write_atomic(paths["thumb"], capture.thumb_jpeg, overwrite=True)
        meta = {"capture_id": capture.capture_id, "source": capture.source, "frame_id": capture.frame_id,
                "at": capture.at, "corners_left": np.asarray(capture.corners_left).tolist(),
                "corners_right": np.asarray(capture.corners_right).tolist()}
        write_atomic(paths["meta"], json.dumps(meta).encode("utf-8"), overwrite=True)

    def load_captures(self) -> list[StoredCapture]:
        """Every complete capture on disk, by id; incomplete or unreadable ones are logged and skipped."""
        found = []
        for meta_path in sorted(self.captures_dir.glob("*.json")):
            try:
                meta = json.loads(meta_path.read_text())
                capture_id = int(meta["capture_id"])
                paths = self._capture_paths(capture_id)
                if not (paths["left"].is_file() and paths["right"].is_file()):
                    raise ValueError("its PNG pair is missing")
                found.append(StoredCapture(capture_id, np.array(meta["corners_left"], dtype=np.float64),
                                           np.array(meta["corners_right"], dtype=np.float64),
                                           paths["thumb"].read_bytes() if paths["thumb"].is_file() else b"",
                                           str(meta.get("source", "live")), meta.get("frame_id"),
                                           float(meta.get("at", 0.0))))
            except (OSError, ValueError, KeyError, TypeError) as error:
                log.warning("calibration capture %s skipped: %s", meta_path.name, error)
        return sorted(found, key=lambda c: c.capture_id)

    def capture_images(self, capture_id: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        paths = self._capture_paths(capture_id)
        images = []
        for side in ("left", "right"):
            image = cv2.imread(str(paths[side]), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise FileNotFoundError(f"capture {capture_id}: {paths[side].name} cannot be read")
            images.append(image)
        return images[0], images[1]

    def delete_capture(self, capture_id: int) -> None:
        paths = self._capture_paths(capture_id)
        paths["meta"].unlink(missing_ok=True)  # first: without it the rest is an incomplete capture
        for key in ("left", "right", "thumb"):
            paths[key].unlink(missing_ok=True)
