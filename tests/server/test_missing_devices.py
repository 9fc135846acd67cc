"""The console starts with whatever is missing and says what (issue 19, items 1–2), as hardware.

A real `mothership serve` process in hardware mode, its devices on TCP sockets served by
`mothership twin` processes (the devices' bytes, as the bench's product phase runs them), its
cameras replaying a folder: with no calibration file, with a twin never started (then started
late and reconnected), with a twin killed and restarted, and with the robot's twin killed while a
job moves it. The bring-up checklist (GET /api/v1/setup) is checked in each. Every wait polls with a
deadline.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.hardware_lab import (
    ROOT,
    TWINS,
    Console,
    Twin,
    assert_no_traceback,
    free_port,
    hardware_config,
    start_twins,
    wait_for,
    write_replay_frames,
)


@pytest.fixture(scope="module")
def replay_folder(tmp_path_factory) -> Path:
    return write_replay_frames(tmp_path_factory.mktemp("replay"))


@pytest.fixture
def lab_twins(tmp_path):
    """Every device's port, and its twin (not started: each test starts the ones it wants)."""
    twins = {key: Twin(kind, seed, free_port(), tmp_path) for key, (kind, seed) in TWINS.items()}
    try:
        yield twins
    finally:
        for twin in twins.values():
            twin.kill()


def setup_steps(console: Console) -> dict[str, dict[str, Any]]:
    """GET /api/v1/setup's steps by id (in their order); "ready" must agree with Apply's blockers."""
    status, body = console.api("GET", "/setup")
    assert status == 200, body
    steps = {step["id"]: step for step in body["steps"]}
    assert list(steps) == ["devices", "homed", "stereo", "transform", "ready"], body
    assert body["ready"] == (body["apply_blockers"] == []) == (steps["ready"]["state"] == "done"), body
    return steps


def test_no_calibration_file_starts_says_so_and_apply_names_it(tmp_path, lab_twins, replay_folder):
    start_twins(list(lab_twins.values()))
    config = hardware_config(tmp_path / "hw.toml", {k: t.port for k, t in lab_twins.items()}, replay=replay_folder,
                             calibration="calibration/lab.yaml")
    console = Console(config, tmp_path)
    try:
        state = console.state()
        assert state["calibration"]["active"] is False
        assert "calibration/lab.yaml" in state["calibration"]["error"] and "not found" in state["calibration"]["error"]
        wait_for("every device connected", lambda: all(
            d["state"] == "connected" for d in console.state()["devices"].values()))
        status, body = console.api("POST", "/apply", {})
        assert status == 409, body
        assert [r["code"] for r in body["reasons"]][0] == "no_calibration"
        assert "no active calibration" in body["message"] and "calibration page" in body["message"]
        wait_for("the bring-up", lambda: console.state()["bringup"]["state"] == "done", 180)
        steps = setup_steps(console)
        assert steps["devices"]["state"] == "done" and steps["homed"]["state"] == "done", steps
        assert steps["stereo"]["state"] == "todo" and "no active calibration" in steps["stereo"]["why"]
        assert "calibration/lab.yaml" in steps["stereo"]["why"], steps["stereo"]
        assert {"kind": "link", "label": "Calibration page", "href": "calibration.html#run-panel"} in steps[
            "stereo"]["actions"]
        assert steps["transform"]["state"] == "waiting" and "stereo calibration first" in steps["transform"]["why"]
        assert steps["ready"]["state"] == "waiting" and "no active calibration" in steps["ready"]["why"]
        # the calibration page works without a calibration: it is how the file gets made
        status, calibration = console.api("GET", "/calibration")
        assert status == 200, calibration
        assert calibration["active"] is None and calibration["T_robot_camera"] is None
        assert calibration["image_size_px"] == [1360, 1024]  # from the cameras, there being no calibration
        status, detected = wait_for("a board detection on the replayed frame", lambda: (
            answer := console.api("GET", "/calibration/detect?cam=left"))[0] == 200 and answer, 30)
        assert detected["found"] is False and detected["reason"], detected  # a blank image: no board, in words
        # selecting needs a calibration: refused naming it, not a crash
        status, refused = console.api("POST", "/selection", {"frame_id": 1, "left": [[1, 1]] * 4,
                                                              "right": [[1, 1]] * 4})
        assert status == 422 and "no active calibration" in json.dumps(refused), refused
        assert "no active calibration" in console.text()
        assert_no_traceback(console)
    finally:
        console.close()


def test_a_twin_never_started_is_disconnected_named_in_apply_and_reconnects_when_started(
        tmp_path, lab_twins, replay_folder):
    late = lab_twins["servo_2"]
    start_twins([twin for key, twin in lab_twins.items() if key != "servo_2"])
    config = hardware_config(tmp_path / "hw.toml", {k: t.port for k, t in lab_twins.items()}, replay=replay_folder)
    console = Console(config, tmp_path)
    try:
        servo = console.state()["devices"]["servo_2"]
        assert servo["state"] == "disconnected", servo
        assert servo["port"] == late.url and "connection refused" in servo["error"], servo
        assert "mothership twin" in servo["fix"] and "devices.servo_2.port" in servo["fix"]
        others = wait_for("the other devices connected", lambda: all(
            d["state"] == "connected" for k, d in console.state()["devices"].items() if k != "servo_2"))
        assert others
        state = console.state()
        assert state["bringup"]["state"] == "waiting" and "servo_2" in state["bringup"]["error"]
        status, body = console.api("POST", "/apply", {})
        assert status == 409, body
        codes = [r["code"] for r in body["reasons"]]
        assert codes == ["device_disconnected", "not_homed"], body
        assert "device servo_2 is disconnected" in body["message"] and late.url in body["message"]
        assert "devices/servo_2/reconnect" in body["message"]
        steps = setup_steps(console)
        assert steps["devices"]["state"] in ("todo", "failed"), steps["devices"]
        assert "servo_2 is disconnected" in steps["devices"]["why"] and late.url in steps["devices"]["why"]
        assert "mothership twin" in steps["devices"]["why"]  # the fix, as the supervisor words it
        assert steps["devices"]["actions"] == [{"kind": "post", "label": "Reconnect servo_2", "method": "POST",
                                                "path": "/api/v1/devices/servo_2/reconnect", "role": "operator",
                                                "device": "servo_2"}]
        assert steps["homed"]["state"] == "waiting" and "servo_2" in steps["homed"]["why"]
        assert steps["stereo"]["state"] == "done" and steps["transform"]["state"] == "done"
        assert steps["ready"]["state"] == "waiting"
        # reconnecting while nothing listens: still disconnected, said why
        status, again = console.api("POST", "/devices/servo_2/reconnect")
        assert status == 503 and again["state"] == "disconnected" and "connection refused" in again["message"], again
        assert console.api("POST", "/devices/nobody/reconnect")[0] == 404

        late.start().wait_listening()  # the twin comes up late
        status, body = console.api("POST", "/devices/servo_2/reconnect")
        assert status == 200 and body["state"] == "connected" and body["error"] is None, body
        # every motion device is there now: the bring-up that waited starts by itself and homes
        done = wait_for("the bring-up after the reconnect", lambda: console.state()["bringup"]["state"] == "done", 180)
        assert done
        state = console.state()
        assert all(d["state"] == "connected" for d in state["devices"].values()), state["devices"]
        assert state["apply_blockers"] == [], state["apply_blockers"]
        assert {step["state"] for step in setup_steps(console).values()} == {"done"}
        assert "device servo_2 disconnected" in console.text()  # said once at start, in one line
        assert_no_traceback(console)
    finally:
        console.close()


def test_a_twin_killed_is_lost_and_comes_back_by_itself_when_restarted(tmp_path, lab_twins, replay_folder):
    start_twins(list(lab_twins.values()))
    config = hardware_config(tmp_path / "hw.toml", {k: t.port for k, t in lab_twins.items()}, replay=replay_folder)
    console = Console(config, tmp_path)
    try:
        wait_for("the bring-up", lambda: console.state()["bringup"]["state"] == "done", 180)
        linear = lab_twins["linear"]
        linear.kill()  # the cable out
        # the supervisor marks the device, then tells the console (bring-up "needed", the fault): a snapshot may
        # fall between the two, so wait for the whole of it
        state = wait_for("the linear controller seen lost", lambda: (s := console.state())["devices"]["linear"][
            "state"] == "disconnected" and s["bringup"]["state"] == "needed" and any(
            f["source"] == "device linear" for f in s["faults"]) and s, 60)
        lost = state["devices"]["linear"]
        assert "link lost" in lost["error"], lost
        status, body = console.api("POST", "/apply", {})
        assert status == 409 and {"device_disconnected", "not_homed"} <= {r["code"] for r in body["reasons"]}, body
        assert console.api("POST", "/bringup")[0] == 409  # homing needs every motion device

        linear.start().wait_listening()  # the cable back in: the background reconnect finds it (backoff ≤ 30 s)
        wait_for("the linear controller back", lambda: console.state()["devices"]["linear"]["state"] == "connected", 90)
        status, body = console.api("POST", "/apply", {})
        assert status == 409 and [r["code"] for r in body["reasons"]] == ["not_homed"], body
        status, started = console.api("POST", "/bringup")
        assert status == 202, started
        wait_for("homed again", lambda: console.state()["bringup"]["state"] == "done", 180)
        assert console.state()["apply_blockers"] == []
        assert_no_traceback(console)
    finally:
        console.close()


def rig_tip_pixels() -> tuple[list[list[float]], list[list[float]]]:
    """Where the calibration the console uses (calibration/sim_lab.yaml) sees the lab rig's four
    tips (config/world.toml [world.rig], a reachable udder): the clicks an operator would make.
    The replayed frames are blank, so the clicks are computed, not found — the selection then
    triangulates them back to those tips, exactly."""
    import tomllib  # noqa: PLC0415

    from core.calibration_format import stereo_rig_from_opencv_yaml  # noqa: PLC0415
    from core.frames import invert_transform, transform_points  # noqa: PLC0415

    rig = stereo_rig_from_opencv_yaml((ROOT / "config" / "calibration" / "sim_lab.yaml").read_text())
    tips_robot_mm = np.asarray(tomllib.loads((ROOT / "config" / "world.toml").read_text())["world"]["rig"]["tips_mm"])
    tips_left_mm = transform_points(invert_transform(rig.T_robot_camera), tips_robot_mm)
    tips_right_mm = transform_points(rig.T_right_left, tips_left_mm)
    return rig.left.project(tips_left_mm).tolist(), rig.right.project(tips_right_mm).tolist()


def test_the_robot_killed_mid_job_faults_the_job_naming_it_and_homes_again_when_back(
        tmp_path, lab_twins, replay_folder):
    start_twins(list(lab_twins.values()))
    config = hardware_config(tmp_path / "hw.toml", {k: t.port for k, t in lab_twins.items()}, replay=replay_folder)
    console = Console(config, tmp_path)
    try:
        wait_for("the bring-up", lambda: console.state()["bringup"]["state"] == "done", 180)
        frame_id = wait_for("a replayed frame pair", lambda: console.api("GET", "/cameras")[1]["latest_frame_id"], 30)
        left, right = rig_tip_pixels()
        status, selection = console.api("POST", "/selection", {"frame_id": frame_id, "left": left, "right": right})
        assert status == 200 and selection["usable"], selection
        status, started = console.api("POST", "/apply", {"selection_id": selection["selection_id"]})
        assert status == 202, started
        job_id = started["job_id"]
        # the first steps carry the effector to the cup stand: the robot moving on the console's command
        wait_for("the robot moving in the job", lambda: (s := console.state())["job"] and s["job"].get("running")
                 and s["robot"].get("moving"), 30, 0.05)
        lab_twins["robot"].kill()  # the robot controller's cable out, mid-move

        job = wait_for("the job ended", lambda: (j := console.api("GET", f"/jobs/{job_id}")[1])["state"] in (
            "done", "aborted", "fault") and j, 60)
        assert job["state"] in ("fault", "aborted"), job
        assert "robot" in job["reason"], job["reason"]
        # the console keeps serving, and shows the robot lost
        assert console._health()
        state = wait_for("the robot seen disconnected", lambda: (s := console.state())["devices"]["robot"][
            "state"] == "disconnected" and s["bringup"]["state"] == "needed" and s, 60)
        robot = state["devices"]["robot"]
        assert "link lost" in robot["error"], robot
        steps = setup_steps(console)
        assert "robot is disconnected" in steps["devices"]["why"], steps["devices"]
        assert [a["label"] for a in steps["devices"]["actions"]] == ["Reconnect robot"]
        assert steps["homed"]["state"] == "todo" and "robot was lost" in steps["homed"]["why"], steps["homed"]
        if state["estop"]["latched"]:  # a job that could not recover latches it: Reset before homing
            assert [a["label"] for a in steps["homed"]["actions"]] == ["Reset", "Home axes"], steps["homed"]
        assert steps["ready"]["state"] == "waiting"
        assert console.api("POST", "/bringup")[0] == 409  # not without the robot

        lab_twins["robot"].start().wait_listening()  # the cable back in: the background reconnect finds it
        wait_for("the robot back", lambda: console.state()["devices"]["robot"]["state"] == "connected", 90)
        if console.state()["estop"]["latched"]:
            status, body = console.api("POST", "/reset")
            assert status == 200, body
        status, body = console.api("POST", "/bringup")
        assert status == 202, body
        wait_for("homed again", lambda: console.state()["bringup"]["state"] == "done", 180)
        assert console.state()["apply_blockers"] == []
        assert {step["state"] for step in setup_steps(console).values()} == {"done"}
        assert_no_traceback(console)
    finally:
        console.close()
