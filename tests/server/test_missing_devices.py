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
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"
TWINS = {"robot": ("robot", 0), "linear": ("linear", 1), "servo_1": ("epos", 3), "servo_2": ("epos", 3),
         "servo_3": ("epos", 3), "servo_4": ("epos", 3)}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return probe.getsockname()[1]


def wait_for(what: str, check: Callable[[], Any], timeout_s: float = 60.0, poll_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = check()
        except (OSError, urllib.error.URLError) as error:  # the console is not listening yet
            last = error
        else:
            if last:
                return last
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not within {timeout_s} s (last: {last!r:.600})")


class Twin:
    """`mothership twin KIND --listen socket://127.0.0.1:PORT` as its own process."""

    def __init__(self, kind: str, seed: int, port: int, log_dir: Path) -> None:
        self.kind, self.seed, self.port, self.log_dir = kind, seed, port, log_dir
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"socket://{HOST}:{self.port}"

    def start(self) -> Twin:
        log = open(self.log_dir / f"twin-{self.kind}-{self.port}.log", "ab")  # noqa: SIM115 - the process keeps it
        self.process = subprocess.Popen([sys.executable, "-m", "server.cli", "twin", self.kind, "--listen", self.url,
                                         "--seed", str(self.seed)], cwd=ROOT, stdout=subprocess.PIPE, stderr=log)
        return self

    def wait_listening(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        line = self.process.stdout.readline().decode().strip()  # the URL, once it listens
        assert line == self.url, f"the {self.kind} twin printed {line!r}"

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)  # as a cable pulled: no goodbye on the socket
            self.process.wait(10)
        self.process = None


class Console:
    """`mothership serve` in hardware mode; `api()` signs in with the admin token (operator and more)."""

    def __init__(self, config: Path, work: Path) -> None:
        self.port = free_port()
        self.data_dir = work / "data"
        self.output = work / "serve.log"
        with open(self.output, "wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "server.cli", "serve", "--config", str(config), "--data-dir", str(self.data_dir),
                 "--host", HOST, "--port", str(self.port), "--viser-port", "0"],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OPENCV_LOG_LEVEL": "ERROR"})
        token = self.data_dir / "admin-token"
        try:
            wait_for("the console answers /health", lambda: self.process.poll() is not None
                     or (token.exists() and self._health()), 90)
            assert self.process.poll() is None, f"the console exited {self.process.returncode}:\n{self.text()}"
            self.token = token.read_text().strip()
        except BaseException:
            self.close()  # no console left behind by a failed start
            raise

    def _health(self) -> bool:
        with urllib.request.urlopen(f"http://{HOST}:{self.port}/api/v1/health", timeout=5) as answer:
            return answer.status == 200

    def api(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(f"http://{HOST}:{self.port}/api/v1{path}", data=data, method=method,
                                         headers={"Authorization": f"Bearer {self.token}",
                                                  "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=60) as answer:
                return answer.status, json.loads(answer.read() or b"null")
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"null")

    def state(self) -> dict[str, Any]:
        status, body = self.api("GET", "/state")
        assert status == 200, body
        return body

    def text(self) -> str:
        return self.output.read_text(errors="replace")

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


@pytest.fixture(scope="module")
def replay_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("replay")
    for side in ("left", "right"):  # the size of the shipped calibration's cameras (sim_lab.yaml)
        assert cv2.imwrite(str(folder / f"{side}01.png"), np.zeros((1024, 1360), np.uint8))
    return folder


def hardware_config(path: Path, ports: dict[str, int], *, replay: Path,
                    calibration: str = "calibration/sim_lab.yaml") -> Path:
    """A hardware-mode config (as config/hardware.example.toml) with every device on a local socket."""
    import tomllib  # noqa: PLC0415

    from drivers.lab import PTY_TWIN_TIMEOUT_FLOOR_S  # noqa: PLC0415

    table = tomllib.loads((ROOT / "config" / "default.toml").read_text())
    table["mode"] = "hardware"
    table.pop("sim", None)
    table["calibration"]["file"] = calibration
    for key, port in ports.items():
        device = table["devices"][key]
        device["port"] = f"socket://{HOST}:{port}"
        # twins share this host's cores: the read-timeout floors the lab gives its own twin links
        for name, floor_s in PTY_TWIN_TIMEOUT_FLOOR_S.get(str(device.get("type")), {}).items():
            device[name] = max(float(device.get(name, 0.0)), floor_s)
    table["devices"]["cameras"] = {"type": "replay", "folder": str(replay), "fps": 5.0, "loop": True, "cache": True}
    path.write_text(_toml(table))
    return path


def _toml(table: dict[str, Any], prefix: str = "") -> str:
    scalars = [f"{key} = {json.dumps(value)}" for key, value in table.items() if not isinstance(value, dict)]
    tables = [(key, value) for key, value in table.items() if isinstance(value, dict)]
    text = "\n".join(scalars) + "\n"
    for key, value in tables:
        name = f"{prefix}{key}"
        text += f"\n[{name}]\n" + _toml(value, f"{name}.")
    return text


@pytest.fixture
def lab_twins(tmp_path):
    """Every device's port, and its twin (not started: each test starts the ones it wants)."""
    twins = {key: Twin(kind, seed, free_port(), tmp_path) for key, (kind, seed) in TWINS.items()}
    try:
        yield twins
    finally:
        for twin in twins.values():
            twin.kill()


def start_twins(twins: list[Twin]) -> None:
    for twin in twins:
        twin.start()
    for twin in twins:
        twin.wait_listening()


def assert_no_traceback(console: Console) -> None:
    text = console.text()
    assert "Traceback" not in text and "Application startup failed" not in text, text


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
        lost = wait_for("the linear controller seen lost", lambda: (d := console.state()["devices"]["linear"])[
            "state"] == "disconnected" and d, 60)
        assert "link lost" in lost["error"], lost
        state = console.state()
        assert state["bringup"]["state"] == "needed", state["bringup"]
        assert any(f["source"] == "device linear" for f in state["faults"]), state["faults"]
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
        robot = wait_for("the robot seen disconnected", lambda: (d := console.state()["devices"]["robot"])[
            "state"] == "disconnected" and d, 60)
        assert "link lost" in robot["error"], robot
        state = console.state()
        assert state["bringup"]["state"] == "needed", state["bringup"]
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
