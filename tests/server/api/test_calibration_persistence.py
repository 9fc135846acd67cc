"""Calibration state survives a console restart (issue 7): two apps, one after the other, on the
same data dir — real files for the calibrations and captures, the real SQLite for the active name
and the camera→robot stale flag."""

from __future__ import annotations

import numpy as np

from tests.server.api.conftest import start_console, wait_run


class _SameDir:
    """A tmp_path_factory stand-in that always hands out the same folder."""

    def __init__(self, path):
        self.path = path

    def mktemp(self, name):
        self.path.mkdir(parents=True, exist_ok=True)
        return self.path


def test_a_restart_keeps_captures_calibrations_the_active_name_and_the_stale_flag(tmp_path):
    data_dir = tmp_path / "console"
    console, client = start_console(_SameDir(data_dir))
    try:
        c = console.client
        started = c.post("/api/v1/calibration/sim/auto-capture", json={"n_pairs": 4, "seed": 5},
                         headers=console.headers("operator"))
        assert wait_run(console, f"/api/v1/calibration/runs/{started.json()['run_id']}")["status"] == "done"
        captures = c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]
        run = c.post("/api/v1/calibration/runs", json={}, headers=console.headers("operator"))
        assert wait_run(console, f"/api/v1/calibration/runs/{run.json()['run_id']}")["status"] == "done"
        assert c.post("/api/v1/calibration/saved", json={"run_id": run.json()["run_id"], "name": "kept"},
                      headers=console.headers("admin")).status_code == 201
        before = c.post("/api/v1/calibration/saved/kept/activate", headers=console.headers("admin")).json()
        assert before["stale"] is True and before["active"] == "kept"
        thumb = c.get(f"/api/v1/calibration/captures/{captures[0]['capture_id']}/thumb.jpg",
                      headers=console.headers("viewer")).content
        rig_before = console.services.lab.rig
    finally:
        client.__exit__(None, None, None)

    console, client = start_console(_SameDir(data_dir))
    try:
        c = console.client
        status = c.get("/api/v1/calibration", headers=console.headers("viewer")).json()
        assert status["active"] == "kept" and status["stale"] is True and status["restore_error"] is None
        rig = console.services.lab.rig
        assert np.allclose(rig.left.fc, rig_before.left.fc) and np.allclose(rig.T, rig_before.T)
        assert np.allclose(rig.T_robot_camera, rig_before.T_robot_camera)  # the kept (stale) transform
        refused = c.post("/api/v1/apply", headers=console.headers("operator"))
        assert refused.status_code == 422 and refused.json()["message"] == "camera→robot transform is stale: run the re-fit"
        again = c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]
        assert again == captures
        assert c.get(f"/api/v1/calibration/captures/{captures[0]['capture_id']}/thumb.jpg",
                     headers=console.headers("viewer")).content == thumb
        # the reloaded captures calibrate again (corners from disk), and new ids continue after the old
        rerun = c.post("/api/v1/calibration/runs", json={}, headers=console.headers("operator"))
        assert wait_run(console, f"/api/v1/calibration/runs/{rerun.json()['run_id']}")["status"] == "done"
        assert c.post("/api/v1/calibration/camera-robot/keep", headers=console.headers("admin")).json()["stale"] is False
    finally:
        client.__exit__(None, None, None)

    console, client = start_console(_SameDir(data_dir))
    try:
        status = console.client.get("/api/v1/calibration", headers=console.headers("viewer")).json()
        assert status["active"] == "kept" and status["stale"] is False
    finally:
        client.__exit__(None, None, None)
