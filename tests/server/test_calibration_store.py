"""server/calibration/store.py on a real folder and a real SQLite file (the console's migrations)."""

from __future__ import annotations

import numpy as np
import pytest

from core.calibration_format import stereo_rig_from_opencv_yaml
from drivers.calibration_files import load_stereo_rig
from server.calibration.store import CalibrationStore, NameExists, StoredCapture
from server.storage.recording import open_database


@pytest.fixture()
def rig():
    return load_stereo_rig("calibration/thesis_table_3_1.yaml")


def _store(tmp_path):
    return CalibrationStore(tmp_path / "calibrations", open_database(tmp_path / "db.sqlite"))


def test_a_name_is_never_overwritten_without_the_flag_and_writes_leave_no_temp_files(tmp_path, rig):
    store = _store(tmp_path)
    path = store.save("a", rig, comment="first")
    first = path.read_text()
    other = rig.with_T_robot_camera(np.eye(4))
    with pytest.raises(NameExists, match="exists already.*nothing was overwritten"):
        store.save("a", other)
    assert path.read_text() == first
    store.save("a", other, overwrite=True)
    assert np.allclose(stereo_rig_from_opencv_yaml(path.read_text()).T_robot_camera, np.eye(4))
    assert sorted(p.name for p in store.folder.iterdir()) == ["a.yaml", "captures"]  # no .tmp left behind


def test_active_state_survives_reopening_the_database(tmp_path):
    store = _store(tmp_path)
    assert store.active() is None
    kept = np.arange(16.0).reshape(4, 4)
    store.set_active("mine", True, kept_T_robot_camera=kept, actor="admin", reason="activated")
    store.db.close()
    again = _store(tmp_path)
    state = again.active()
    assert state.name == "mine" and state.stale is True and np.array_equal(state.kept_T_robot_camera, kept)
    again.set_active("mine", False, actor="admin", reason="re-fit")
    assert again.active().stale is False and again.active().kept_T_robot_camera is None
    assert 103 in {r[0] for r in again.db.connection().execute("SELECT version FROM schema_version")}


def test_captures_round_trip_as_png_pairs_and_incomplete_ones_are_skipped(tmp_path):
    store = _store(tmp_path)
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (40, 60), dtype=np.uint8) for _ in range(2))
    corners = rng.uniform(0, 50, (9, 2))
    store.save_capture(StoredCapture(7, corners, corners + 1, b"\xff\xd8jpeg", "sim", None, 12.5), left, right)
    store.save_capture(StoredCapture(8, corners, corners, b"", "live", 3, 13.0), left, right)
    (store.captures_dir / "00008_right.png").unlink()  # a crash mid-way: the pair is incomplete
    loaded = store.load_captures()
    assert [c.capture_id for c in loaded] == [7]
    assert np.allclose(loaded[0].corners_right, corners + 1) and loaded[0].source == "sim"
    assert loaded[0].thumb_jpeg == b"\xff\xd8jpeg"
    back_left, back_right = store.capture_images(7)
    assert np.array_equal(back_left, left) and np.array_equal(back_right, right)  # PNG: lossless
    store.delete_capture(7)
    assert store.load_captures() == []
