"""The calibration API against the real simulated lab (issue 7, "In the console").

One console per module (conftest), but no test depends on another having run: what a test needs
(captures, a finished run, a saved calibration) comes from the fixtures below, which make it on
first use, and a test that activates a calibration puts the shipped one back (`restore_active`).
Any single test, or the file in any order, passes.
"""

from __future__ import annotations

import time

import json

import numpy as np
import pytest

from tests.server.api.conftest import wait_run  # the module-scoped `console` fixture is conftest's

N_PAIRS = 5


@pytest.fixture(scope="module")
def calibration_run(console) -> int:
    """A finished stereo run on N_PAIRS auto-captured pairs (the run id)."""
    c = console.client
    started = c.post("/api/v1/calibration/sim/auto-capture", json={"n_pairs": N_PAIRS, "seed": 11},
                     headers=console.headers("operator"))
    assert started.status_code == 202, started.text
    assert wait_run(console, f"/api/v1/calibration/runs/{started.json()['run_id']}")["status"] == "done"
    ids = [cap["capture_id"] for cap in c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]]
    run = c.post("/api/v1/calibration/runs", json={"capture_ids": ids[-N_PAIRS:]}, headers=console.headers("operator"))
    assert run.status_code == 202, run.text
    done = wait_run(console, f"/api/v1/calibration/runs/{run.json()['run_id']}")
    assert done["status"] == "done", done
    return run.json()["run_id"]


_names = iter(range(1, 1000))


def save_new(console, run_id: int) -> str:
    """Save the run under a fresh name; return the name."""
    name = f"mine{next(_names)}"
    saved = console.client.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": name},
                                headers=console.headers("admin"))
    assert saved.status_code == 201, saved.text
    return name


@pytest.fixture()
def restore_active(console):
    """After the test: the shipped sim_lab active again with a fresh transform (its own)."""
    yield
    c = console.client
    assert c.post("/api/v1/calibration/saved/sim_lab/activate", headers=console.headers("admin")).status_code == 200
    assert c.post("/api/v1/calibration/camera-robot/keep", headers=console.headers("admin")).status_code == 200


def test_roles_viewer_reads_operator_cannot_activate(console):
    c = console.client
    assert c.get("/api/v1/calibration").status_code == 401
    status = c.get("/api/v1/calibration", headers=console.headers("viewer"))
    assert status.status_code == 200
    assert status.json()["board"] == "7x7" and isinstance(status.json()["stale"], bool)
    assert c.post("/api/v1/calibration/captures", headers=console.headers("viewer")).status_code == 403
    assert c.post("/api/v1/calibration/runs", headers=console.headers("viewer")).status_code == 403
    assert c.post("/api/v1/calibration/saved/sim_lab/activate", headers=console.headers("operator")).status_code == 403
    assert c.post("/api/v1/calibration/camera-robot/keep", headers=console.headers("operator")).status_code == 403


def test_live_detection_and_capture_without_a_board_is_refused_with_a_reason(console):
    c = console.client
    detect = c.get("/api/v1/calibration/detect?cam=left", headers=console.headers("viewer")).json()
    assert detect["found"] is False and "7x7" in detect["reason"] and detect["corners"] is None
    assert c.get("/api/v1/calibration/detect?cam=middle", headers=console.headers("viewer")).status_code == 422
    before = c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]
    refused = c.post("/api/v1/calibration/captures", headers=console.headers("operator"))
    assert refused.status_code == 422
    assert "both cameras must see the whole 7x7 board" in refused.json()["message"]
    assert c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"] == before
    ids = [cap["capture_id"] for cap in before][:3]
    too_few = c.post("/api/v1/calibration/runs", json={"capture_ids": ids or [999]}, headers=console.headers("operator"))
    assert too_few.status_code == 422 and ("at least 4" in too_few.json()["message"] or "no capture" in too_few.json()["message"])
    if ids:
        assert "at least 4" in too_few.json()["message"]


def wait_new_frame(console, after_id: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while console.frame_id() <= after_id + 1:  # +1: the frame being rendered may predate the change
        assert time.monotonic() < deadline, "no new frame"
        time.sleep(0.1)


def test_live_detection_and_capture_when_both_cameras_see_the_board(console):
    """The board held in front of the cameras (the teats moved aside, as they would be taken down
    in the lab): the overlay finds all 49 corners and the capture is kept, with a thumbnail."""
    from core.calibration.synthetic import board_poses
    from core.frames import make_transform
    from server.calibration.sim_capture import world_board

    world = console.services.lab.world
    tips = world.true_tips_robot()
    check, board = world.checkerboard, world_board(world)
    T_left_board = board_poses(world.true_rig, board, 1, seed=0, depth_range_mm=(780.0, 860.0), max_tilt_deg=10.0,
                               extra_extent_mm=check.square_mm + 0.5 * check.margin_mm)[0]
    T_robot_left = world.camera_poses(world.clock.now_s())[0]
    try:
        world.set_teats(tips + np.array([0.0, 600.0, 0.0]))
        world.place_checkerboard(T_robot_left @ T_left_board @ make_transform(np.eye(3), [-check.square_mm, -check.square_mm, 0.0]))
        wait_new_frame(console, console.frame_id())
        c = console.client
        for cam in ("left", "right"):
            detect = c.get(f"/api/v1/calibration/detect?cam={cam}", headers=console.headers("viewer")).json()
            assert detect["found"] is True and len(detect["corners"]) == 49, cam
        kept = c.post("/api/v1/calibration/captures", json={}, headers=console.headers("operator"))
        assert kept.status_code == 201, kept.text
        capture_id = kept.json()["capture_id"]
        assert kept.json()["source"] == "live" and kept.json()["corners"] == 49
        assert c.get(f"/api/v1/calibration/captures/{capture_id}/thumb.jpg", headers=console.headers("viewer")).status_code == 200
        assert c.delete(f"/api/v1/calibration/captures/{capture_id}", headers=console.headers("viewer")).status_code == 403
        assert c.delete(f"/api/v1/calibration/captures/{capture_id}", headers=console.headers("operator")).status_code == 200
        left = c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]
        assert capture_id not in [cap["capture_id"] for cap in left]
        assert not list((console.data_dir / "calibrations" / "captures").glob(f"{capture_id:05d}*"))
    finally:
        world.place_checkerboard(None)
        world.set_teats(tips)


def test_sim_auto_capture_places_the_board_and_keeps_every_pair(console):
    c = console.client
    before = len(c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"])
    started = c.post("/api/v1/calibration/sim/auto-capture", json={"n_pairs": N_PAIRS, "seed": 3},
                     headers=console.headers("operator"))
    assert started.status_code == 202, started.text
    done = wait_run(console, f"/api/v1/calibration/runs/{started.json()['run_id']}")
    assert done["status"] == "done", done
    assert len(done["result"]["captured"]) == N_PAIRS and done["result"]["refused"] == []
    captures = c.get("/api/v1/calibration/captures", headers=console.headers("viewer")).json()["captures"]
    assert len(captures) == before + N_PAIRS and all(cap["corners"] == 49 for cap in captures)
    on_disk = console.data_dir / "calibrations" / "captures"
    for capture_id in done["result"]["captured"]:  # a PNG pair and its corners per capture
        assert {p.name for p in on_disk.glob(f"{capture_id:05d}*")} >= {f"{capture_id:05d}_left.png",
                                                                         f"{capture_id:05d}_right.png",
                                                                         f"{capture_id:05d}.json"}
    thumb = c.get(f"/api/v1/calibration/captures/{captures[0]['capture_id']}/thumb.jpg",
                  headers=console.headers("viewer"))
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg" and thumb.content[:2] == b"\xff\xd8"
    assert c.get("/api/v1/calibration/captures/999/thumb.jpg", headers=console.headers("viewer")).status_code == 404


def test_calibration_run_reports_rms_per_view_errors_table_3_1_and_plots(console, calibration_run):
    c = console.client
    done = c.get(f"/api/v1/calibration/runs/{calibration_run}", headers=console.headers("viewer")).json()
    assert done["status"] == "done", done
    result = done["result"]
    truth = c.get("/api/v1/sim/truth", headers=console.headers("viewer")).json()["cameras"]["left"]
    assert 0 < result["rms_px"] < 0.5
    assert len(result["per_view_rms_px"]) == N_PAIRS
    table = result["table_3_1"]
    # five views are few, but the rendered truth is recovered to well under 1 %
    assert np.allclose(table["left"]["fc_px"], truth["fc"], rtol=0.01)
    assert all(s > 0 for s in table["left"]["fc_std_px"])
    for figure in ("reprojection", "histogram", "distortion"):
        png = c.get(f"/api/v1/calibration/runs/{calibration_run}/plots/{figure}.png",
                    headers=console.headers("viewer"))
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n", figure
    assert c.get(f"/api/v1/calibration/runs/{calibration_run}/plots/nope.png",
                 headers=console.headers("viewer")).status_code == 404


def test_saving_never_overwrites_a_name_without_the_flag(console, calibration_run):
    c = console.client
    run_id = calibration_run
    assert c.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": "mine"},
                  headers=console.headers("operator")).status_code == 403
    assert c.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": "../evil"},
                  headers=console.headers("admin")).status_code == 422
    name = save_new(console, run_id)
    path = console.data_dir / "calibrations" / f"{name}.yaml"
    first = path.read_bytes()
    again = c.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": name}, headers=console.headers("admin"))
    assert again.status_code == 422 and "exists already" in again.json()["message"]
    shipped = c.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": "sim_lab"},
                     headers=console.headers("admin"))
    assert shipped.status_code == 422 and "shipped" in shipped.json()["message"]
    assert path.read_bytes() == first
    forced = c.post("/api/v1/calibration/saved", json={"run_id": run_id, "name": name, "overwrite": True},
                    headers=console.headers("admin"))
    assert forced.status_code == 201, forced.text
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_save_activate_marks_stale_and_apply_is_refused_until_the_refit(console, calibration_run, restore_active):
    c = console.client
    name = save_new(console, calibration_run)
    assert (console.data_dir / "calibrations" / f"{name}.yaml").is_file()
    unknown = c.post("/api/v1/calibration/saved/nobody/activate", headers=console.headers("admin"))
    assert unknown.status_code == 404 and "nobody" in unknown.json()["message"]

    before = console.services.lab.rig
    active = c.post(f"/api/v1/calibration/saved/{name}/activate", headers=console.headers("admin"))
    assert active.status_code == 200 and active.json()["stale"] is True and active.json()["active"] == name
    assert console.services.lab.rig is not before
    refused = c.post("/api/v1/apply", headers=console.headers("operator"))
    assert refused.status_code == 422
    assert refused.json()["message"] == "camera→robot transform is stale: run the re-fit"

    # an admin may keep the old transform explicitly; activating again makes it stale again
    assert c.post("/api/v1/calibration/camera-robot/keep", headers=console.headers("admin")).json()["stale"] is False
    assert c.post("/api/v1/apply", headers=console.headers("operator")).json().get("message") != \
        "camera→robot transform is stale: run the re-fit"
    assert c.post(f"/api/v1/calibration/saved/{name}/activate", headers=console.headers("admin")).json()["stale"] is True

    started = c.post("/api/v1/calibration/camera-robot", json={"points": 8, "visits": 1, "seed": 1},
                     headers=console.headers("operator"))
    assert started.status_code == 202, started.text
    done = wait_run(console, f"/api/v1/calibration/runs/{started.json()['run_id']}", timeout_s=120)
    assert done["status"] == "done", done
    rigid = done["result"]["rigid"]
    assert rigid["rms_mm"] < 2.0 and max(abs(e) for e in rigid["orthogonality_errors"]) < 1e-9
    # the marker was measured in the rendered images (snapped), and the sim's ground-truth check
    # reports both figures: the robot-realised one and the world frame's (+ Table 5.4's 0.63 mm)
    assert done["result"]["marker"]["accepted"] >= 6 and done["result"]["points"] >= 6
    check = done["result"]["sim_check"]
    assert check["robot_mm"]["median"] < 3.0 and check["world_mm"]["median"] > 0.0
    assert np.allclose(check["robot_mean_error_mm"], [-0.44, -0.45, 0.02])
    status = c.get("/api/v1/calibration", headers=console.headers("viewer")).json()
    assert status["stale"] is False
    assert np.allclose(status["T_robot_camera"], rigid["T_robot_camera"], atol=1e-3)
    after = c.post("/api/v1/apply", headers=console.headers("operator"))
    assert after.json().get("message") != "camera→robot transform is stale: run the re-fit"


def test_compare_in_the_camera_and_the_robot_frame(console, calibration_run):
    c = console.client
    name = save_new(console, calibration_run)
    # its T_robot_camera is the active one's: compare with the camera→robot transform each carries
    body = c.get(f"/api/v1/calibration/compare?a=sim_lab&b={name}", headers=console.headers("viewer"))
    assert body.status_code == 200, body.text
    body = body.json()
    assert body["camera_frame"]["points"] > 10
    # five views, the shipped transform: the robot frame agrees within millimetres
    assert body["robot_frame_mm"]["median"] < 5.0
    assert c.get("/api/v1/calibration/compare?a=nobody", headers=console.headers("viewer")).status_code == 404


def test_export_and_import_yaml_and_bouguet_mat(console, calibration_run):
    c = console.client
    name = save_new(console, calibration_run)
    yaml_text = c.get("/api/v1/calibration/saved/sim_lab/export.yaml", headers=console.headers("viewer")).text
    mat = c.get(f"/api/v1/calibration/saved/{name}/export.mat", headers=console.headers("viewer"))
    assert mat.status_code == 200 and mat.content[:6] == b"MATLAB"
    target = f"from_mat_{name}"
    imported = c.post(f"/api/v1/calibration/import?name={target}&filename=Calib_Results_stereo.mat", content=mat.content,
                      headers={**console.headers("admin"), "Content-Type": "application/octet-stream"})
    assert imported.status_code == 201, imported.text
    twice = c.post(f"/api/v1/calibration/import?name={target}&filename=Calib_Results_stereo.mat", content=mat.content,
                   headers={**console.headers("admin"), "Content-Type": "application/octet-stream"})
    assert twice.status_code == 422 and "exists already" in twice.json()["message"]
    from core.calibration_format import stereo_rig_from_opencv_yaml

    rig = stereo_rig_from_opencv_yaml((console.data_dir / "calibrations" / f"{target}.yaml").read_text())
    mine = stereo_rig_from_opencv_yaml((console.data_dir / "calibrations" / f"{name}.yaml").read_text())
    assert np.allclose(rig.left.fc, mine.left.fc) and np.allclose(rig.T, mine.T)

    width = console.services.lab.rig.left.width_px
    other = yaml_text.replace(f"image_width: {width}", "image_width: 640")
    assert other != yaml_text
    wrong = c.post("/api/v1/calibration/import?name=other_res&filename=other.yaml", content=other.encode(),
                   headers={**console.headers("admin"), "Content-Type": "application/octet-stream"})
    assert wrong.status_code == 422 and "resolution" in wrong.json()["message"]
    assert not (console.data_dir / "calibrations" / "other_res.yaml").exists()
    assert c.post("/api/v1/calibration/import?name=x&filename=x.yaml", content=yaml_text.encode(),
                  headers={**console.headers("operator"), "Content-Type": "application/octet-stream"}).status_code == 403
    garbage = c.post("/api/v1/calibration/import?name=junk&filename=junk.mat", content=b"not a mat file",
                     headers={**console.headers("admin"), "Content-Type": "application/octet-stream"})
    assert garbage.status_code == 422
    names = {s["name"] for s in c.get("/api/v1/calibration/saved", headers=console.headers("viewer")).json()["saved"]}
    assert {"sim_lab", name, target} <= names and "other_res" not in names


def test_live_images_for_the_hardware_refit_are_grabbed_after_the_call_and_refused_when_frozen(console):
    """The hardware re-fit snaps the marker in the hub's frames: a pair grabbed after the robot
    stopped (here: after the call), never a frozen or older one."""
    import time as _time

    from server.calibration_service import LiveImages

    hub = console.services.hub
    asked = _time.monotonic()
    left, right = LiveImages(hub, timeout_s=30)()
    assert hub.latest().grabbed_monotonic_s > asked
    assert left.shape[:2] == (console.services.lab.rig.left.height_px, console.services.lab.rig.left.width_px)
    hub.freeze(True)
    try:
        with pytest.raises(RuntimeError, match="frozen"):
            LiveImages(hub, timeout_s=1)()
    finally:
        hub.freeze(False)


def test_the_refit_needs_the_marker_offset_when_the_effector_carries_no_marker(console):
    """[calibration] marker_flange_mm (hardware), or in simulation the marker the world draws."""
    from drivers.sim.render.marker import MarkerMount

    world = console.services.lab.world
    world.marker = MarkerMount(enabled=False)
    try:
        refused = console.client.post("/api/v1/calibration/camera-robot", json={"points": 8, "visits": 1},
                                      headers=console.headers("operator"))
    finally:
        world.marker = MarkerMount()
    assert refused.status_code == 422
    assert refused.json()["detail"][0]["loc"] == ["marker_flange_mm"]
    assert "[calibration] marker_flange_mm" in refused.json()["message"]


def _marker_click(console, offset=(0.0, 0.0)):
    """TEST ORACLE: where the marker's dot is in the true cameras now (what an operator clicks)."""
    world = console.services.lab.world
    point = world.true_marker_robot()
    out = {}
    for side, T in zip(("left", "right"), world.camera_poses()):
        from core.frames import invert_transform, transform_points

        pixel = world.camera_model(side).project(transform_points(invert_transform(T), point[None, :]))[0]
        out[side] = (pixel + np.asarray(offset)).tolist()
    return out


@pytest.mark.parametrize("click, field, says", [
    ({"left": [400.0, 500.0]}, "click.right", "Field required"),
    ('{"left": [400.0, NaN], "right": [300.0, 500.0]}', "click.left", "finite"),  # Python's JSON reads these
    ('{"left": [400.0, 500.0], "right": [Infinity, 500.0]}', "click.right", "finite"),
    ({"left": [400.0, 500.0, 1.0], "right": [300.0, 500.0]}, "click.left", "at most 2"),
    ({"left": [1360.0, 500.0], "right": [300.0, 500.0]}, "click.left", "outside the 1360×1024 image"),
    ({"left": [400.0, 500.0], "right": [300.0, -0.5]}, "click.right", "outside the 1360×1024 image"),
])
def test_the_operator_click_is_checked_at_the_boundary(console, click, field, says):
    text = click if isinstance(click, str) else json.dumps(click)
    answer = console.client.post("/api/v1/calibration/camera-robot",
                                 content=f'{{"points": 8, "visits": 1, "click": {text}}}',
                                 headers={**console.headers("operator"), "Content-Type": "application/json"})
    assert answer.status_code == 422, answer.text
    assert field in answer.json()["message"] and says in answer.json()["message"], answer.json()


def test_with_no_transform_the_refit_starts_from_the_operators_click(console):
    """Hardware bring-up, in simulation: no T_robot_camera is current, so the re-fit is refused
    without a click; with the marker clicked (a few px off) in both live images it follows the
    marker from there (small moves, a box) to a rough transform, then runs the cloud — all on the
    camera hub's frames — and the fitted transform is right."""
    from core.frames import transform_points
    from server.calibration.camera_to_robot_procedure import poses_for_marker_targets

    services = console.services
    lab, world = services.lab, services.lab.world
    before = lab.rig
    target = transform_points(world.camera_poses()[0], np.array([[-60.0, 60.0, 700.0]]))
    lab.robot.move_linear(poses_for_marker_targets(target, world.marker.flange)[0], speed="fast", wait=True)
    lab.rig = before.with_T_robot_camera(None)
    try:
        refused = console.client.post("/api/v1/calibration/camera-robot", json={"points": 6, "visits": 1},
                                      headers=console.headers("operator"))
        assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["click"], refused.text
        click = _marker_click(console, offset=(4.0, -3.0))
        started = console.client.post("/api/v1/calibration/camera-robot",
                                      json={"points": 8, "visits": 1, "click": click},
                                      headers=console.headers("operator"))
        assert started.status_code == 202, started.text
        done = wait_run(console, f"/api/v1/calibration/runs/{started.json()['run_id']}", timeout_s=180)
    finally:
        fitted = lab.rig
        lab.rig = before
    assert done["status"] == "done", (done["error"], done["message"])
    result = done["result"]
    stages = result["click_start"]["stages"]
    assert stages[0]["points"] >= 4 and stages[1]["points"] >= 6
    assert result["points"] >= 6 and result["marker"]["pairs"] >= result["points"]
    assert result["sim_check"]["robot_mm"]["median"] < 1.0, result["sim_check"]
    assert fitted.T_robot_camera is not None
    assert np.linalg.norm(fitted.T_robot_camera[:3, 3] - world.camera_poses()[0][:3, 3]) < 5.0
