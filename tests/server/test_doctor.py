"""`mothership doctor`: through the real CLI entry, against twins on real ptys and real driver framing.

The hardware-style configs point each device at a twin served on a pty by drivers/sim/transport.py
(the bytes of the real protocols, answered by the twins of drivers/sim/), at a path that does not
exist, or at a pty nobody serves. No driver is mocked.
"""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.calibration_files import load_stereo_rig, save_stereo_rig
from drivers.sim import epos_twin, linear_twin, robot_twin
from drivers.sim.clock import RealTimeClock
from drivers.sim.transport import TwinEndpoint
from server.cli import main
from server.doctor_checks import BoundedCheck, Row, access_advice, check_database, run_bounded

ROOT = Path(__file__).resolve().parents[2]
SERVOS = ("servo_1", "servo_2", "servo_3", "servo_4")


@pytest.fixture(scope="module")
def twins():
    """The robot, linear and four EPOS twins, each on its own pty: {device key: pty path}."""
    clock = RealTimeClock(1.0)
    made = {"robot": robot_twin.make_standalone_twin(0, clock), "linear": linear_twin.make_standalone_twin(0, clock)}
    made.update({key: epos_twin.make_standalone_twin(index, clock) for index, key in enumerate(SERVOS)})
    endpoints = {key: TwinEndpoint(twin) for key, twin in made.items()}
    try:
        yield {key: endpoint.start() for key, endpoint in endpoints.items()}
    finally:
        for endpoint in endpoints.values():
            endpoint.stop()


@pytest.fixture(scope="module")
def replay_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("replay")
    for side in ("left", "right"):
        assert cv2.imwrite(str(folder / f"{side}01.png"), np.zeros((1024, 1360), np.uint8))
    return folder


def hardware_config(path: Path, ports: dict[str, str], *, replay: Path, calibration: str = "calibration/sim_lab.yaml",
                    robot_timeout_s: float = 1.5, extra: str = "", cameras: str | None = None) -> Path:
    """A hardware-mode config (like config/hardware.example.toml) with the given ports."""
    servo_tables = "".join(
        f'[devices.{key}]\ntype = "epos"\nport = "{ports[key]}"\nname = "servo{index + 1}"\ntimeout_s = 1.0\n\n'
        for index, key in enumerate(SERVOS))
    cameras = cameras or f'[devices.cameras]\ntype = "replay"\nfolder = "{replay}"\n'
    path.write_text(
        f'mode = "hardware"\n\n[calibration]\nfile = "{calibration}"\n\n[effector]\nfile = "effector.toml"\n\n'
        f'[motion]\nfile = "motion.toml"\n\n'
        f'[devices.robot]\ntype = "line"\nport = "{ports["robot"]}"\ntimeout_s = {robot_timeout_s}\nretries = 1\n'
        f'{extra}\n'
        f'[devices.linear]\ntype = "grbl"\nport = "{ports["linear"]}"\nstatus_timeout_s = 1.5\ncommand_timeout_s = 2.0\n\n'
        f'{servo_tables}{cameras}')
    return path


def doctor_json(capsys, *args: str) -> tuple[int, dict]:
    code = main(["doctor", "--json", *args])
    return code, json.loads(capsys.readouterr().out)


def rows_by_check(report: dict) -> dict[str, dict]:
    return {row["check"]: row for row in report["rows"]}


# -- (a) the default simulation config: a fresh clone is ready -------------------------------------------

def test_default_sim_config_exits_0_with_every_device_answering(tmp_path):
    result = subprocess.run([sys.executable, "-m", "server.cli", "doctor", "--json", "--data-dir", str(tmp_path / "data")],
                            capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["mode"] == "sim" and report["ready_for_apply"] is True
    rows = rows_by_check(report)
    for key in ("robot", "linear", *SERVOS):
        row = rows[f"devices.{key}"]
        assert row["status"] == "ok", row
        assert row["facts"]["twin"] == key and row["facts"]["answered"] is True
        assert row["facts"]["port"].startswith("/dev/pts/")  # the twin's pty, through the real driver
    assert rows["devices.robot"]["facts"]["answer"]["state"] == "IDLE"
    assert rows["devices.servo_1"]["facts"]["answer"]["statusword"].startswith("0x")
    assert rows["devices.cameras"]["status"] == "ok"
    assert rows["calibration.file"]["facts"]["T_robot_camera"] is True
    assert not (tmp_path / "data").exists()  # the doctor creates nothing


# -- (b) a hardware config: one port on a twin's pty, one that does not exist ------------------------------

def test_missing_port_fails_while_the_pty_devices_answer(tmp_path, capsys, twins, replay_folder):
    ports = {**twins, "linear": str(tmp_path / "ttyACM9")}
    config = hardware_config(tmp_path / "hw.toml", ports, replay=replay_folder)
    code = main(["doctor", "--config", str(config), "--data-dir", str(tmp_path / "data")])
    text = capsys.readouterr().out
    assert code == 1
    line = next(line for line in text.splitlines() if "devices.linear" in line)
    assert line.startswith("FAIL") and f"{tmp_path / 'ttyACM9'}: does not exist" in line
    assert "fix: plug in and power the linear controller, or set devices.linear.port" in text
    robot = next(line for line in text.splitlines() if "devices.robot" in line)
    assert robot.startswith("ok") and "answered STATUS (IDLE), PING in" in robot
    assert "Ready for Apply: NO" in text

    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    rows = rows_by_check(report)
    assert code == 1 and report["ready_for_apply"] is False
    assert rows["devices.linear"]["facts"]["exists"] is False
    assert rows["devices.robot"]["facts"]["answered"] is True
    assert all(rows[f"devices.{key}"]["status"] == "ok" for key in SERVOS)


# -- (c) a port that exists but never answers ---------------------------------------------------------

def test_silent_port_fails_naming_the_timeout_in_bounded_time(tmp_path, capsys, twins, replay_folder):
    master, slave = os.openpty()  # a real pty; nothing reads or answers its other end
    try:
        silent = os.ttyname(slave)
        config = hardware_config(tmp_path / "hw.toml", {**twins, "robot": silent}, replay=replay_folder,
                                 robot_timeout_s=0.3)
        started = time.monotonic()
        code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
        elapsed = time.monotonic() - started
    finally:
        os.close(master)
        os.close(slave)
    row = rows_by_check(report)["devices.robot"]
    assert code == 1
    assert row["status"] == "fail" and row["facts"]["opened"] is True and row["facts"]["answered"] is False
    assert "no answer to STATUS within its timeout (2 × 0.30 s)" in row["detail"]
    assert elapsed < 30.0  # the driver gives up after 2 × 0.3 s; the generous bound is for a loaded host


def test_a_check_that_hangs_is_cut_off_at_its_deadline():
    release = threading.Event()

    def hangs(progress):
        progress.doing = "opening /dev/ttyHANG"
        release.wait(30)
        return Row("ok", "devices", "devices.robot", "never")

    started = time.monotonic()
    try:
        [row] = run_bounded([BoundedCheck("devices", "devices.robot", hangs, 0.3)])
    finally:
        release.set()
    assert time.monotonic() - started < 5.0
    assert row.status == "fail" and row.facts["timed_out"] is True
    assert row.detail == "did not finish within 0.3 s: stuck while opening /dev/ttyHANG"


def test_pressed_estop_is_a_warning_naming_it(tmp_path, capsys, twins, replay_folder):
    twin = robot_twin.make_standalone_twin(1, RealTimeClock(1.0))
    twin.physics.set_input("estop", True)
    with TwinEndpoint(twin) as endpoint:
        config = hardware_config(tmp_path / "hw.toml", {**twins, "robot": endpoint.url}, replay=replay_folder)
        code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    row = rows_by_check(report)["devices.robot"]
    assert row["status"] == "warn" and "the E-stop input is active" in row["detail"]
    assert row["facts"]["answer"]["inputs"]["estop"] is True
    assert code == 0 and report["ready_for_apply"] is True  # a pressed E-stop is the operator's, not the setup's


# -- (d) the JSON document ------------------------------------------------------------------------------

def test_json_shape_on_a_ready_hardware_config(tmp_path, capsys, twins, replay_folder):
    config = hardware_config(tmp_path / "hw.toml", twins, replay=replay_folder)
    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    assert code == 0, [row for row in report["rows"] if row["status"] != "ok"]
    assert set(report) >= {"config", "mode", "data_dir", "ready_for_apply", "summary", "rows", "serial_ports",
                           "elapsed_s"}
    assert report["ready_for_apply"] is True and report["mode"] == "hardware"
    assert report["summary"]["fail"] == 0
    for row in report["rows"]:
        assert set(row) == {"status", "section", "check", "detail", "fix", "facts"}
        assert row["status"] in ("ok", "warn", "fail") and row["detail"]
    checks = [row["check"] for row in report["rows"]]
    assert checks[:6] == ["devices.robot", "devices.linear", *(f"devices.{key}" for key in SERVOS)]
    assert {"devices.cameras", "calibration.file", "effector.file", "motion.file", "data directory",
            "database"} <= set(checks)
    assert rows_by_check(report)["devices.linear"]["facts"]["answer"]["state"] in ("Idle", "Alarm")
    for port in report["serial_ports"]:
        assert {"device", "description", "vid_pid", "serial_number", "location", "stable_name", "used_by"} <= set(port)


# -- (e) calibration ------------------------------------------------------------------------------------

def test_missing_calibration_file_fails_naming_it(tmp_path, capsys, twins, replay_folder):
    missing = tmp_path / "lab_missing.yaml"
    config = hardware_config(tmp_path / "hw.toml", twins, replay=replay_folder, calibration=str(missing))
    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    row = rows_by_check(report)["calibration.file"]
    assert code == 1
    assert row["status"] == "fail" and str(missing) in row["detail"] and "not found" in row["detail"]
    assert "mothership calibrate stereo" in row["fix"]
    assert rows_by_check(report)["devices.robot"]["status"] == "ok"


def test_calibration_without_T_robot_camera_is_not_ready_for_apply(tmp_path, capsys, twins, replay_folder):
    rig = load_stereo_rig("calibration/sim_lab.yaml")
    path = save_stereo_rig(dataclasses.replace(rig, T_robot_camera=None), tmp_path / "no_transform.yaml")
    config = hardware_config(tmp_path / "hw.toml", twins, replay=replay_folder, calibration=str(path))
    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    row = rows_by_check(report)["calibration.file"]
    assert code == 1 and row["status"] == "fail" and "no T_robot_camera" in row["detail"]


def test_stale_transform_in_the_database_is_not_ready_for_apply(tmp_path, capsys, twins, replay_folder):
    from server.storage.recording import open_database

    data = tmp_path / "data"
    data.mkdir()
    db = open_database(data / "mothership.sqlite")
    with db.transaction() as tx:
        tx.execute("INSERT INTO calibration_state VALUES (1, 'sim_lab', 1, NULL, '2025-01-02T03:04:05Z', 'admin', "
                   "'a new stereo calibration')")
    db.close()
    config = hardware_config(tmp_path / "hw.toml", twins, replay=replay_folder)
    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(data))
    rows = rows_by_check(report)
    assert code == 1
    assert rows["database"]["status"] == "ok" and rows["database"]["facts"]["quick_check"] == ["ok"]
    assert rows["calibration.active"]["status"] == "fail" and "marked stale" in rows["calibration.active"]["detail"]


def test_damaged_database_fails(tmp_path):
    path = tmp_path / "mothership.sqlite"
    path.write_bytes(b"this is not an SQLite file at all" * 200)
    from server.doctor_checks import Progress

    row, state = check_database(path, Progress())
    assert row.status == "fail" and "cannot be read as SQLite" in row.detail and state is None


# -- cameras --------------------------------------------------------------------------------------------

def test_opencv_camera_that_does_not_open_fails(tmp_path, capsys, twins, replay_folder):
    cameras = "".join(f'[devices.camera_{side}]\ntype = "opencv"\nname = "{side}"\nsource = "{tmp_path / "none.avi"}"\n\n'
                      for side in ("left", "right"))
    config = hardware_config(tmp_path / "hw.toml", twins, replay=replay_folder, cameras=cameras)
    code, report = doctor_json(capsys, "--config", str(config), "--data-dir", str(tmp_path / "data"))
    rows = rows_by_check(report)
    assert code == 1
    for side in ("left", "right"):
        assert rows[f"devices.camera_{side}"]["status"] == "fail"
        assert "cannot open capture source" in rows[f"devices.camera_{side}"]["detail"]


# -- (f) a malformed config: one line naming the key, exit 2 ------------------------------------------------

@pytest.mark.parametrize("extra, named", [
    ('baudrate = "fast"\n', "devices.robot.baudrate = 'fast' should be of type int"),
    ("speed_knob = 3\n", "devices.robot: unknown key(s) ['speed_knob']"),
])
def test_malformed_config_exits_2_naming_the_key(tmp_path, capsys, extra, named, replay_folder):
    ports = {key: f"/dev/ttyUSB{index}" for index, key in enumerate(("robot", "linear", *SERVOS))}
    config = hardware_config(tmp_path / "hw.toml", ports, replay=replay_folder, extra=extra)
    assert main(["doctor", "--config", str(config)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"mothership doctor: error: {named}") and captured.err.count("\n") == 1


def test_twin_port_in_hardware_mode_exits_2(tmp_path, capsys, replay_folder):
    ports = {key: f"twin:{key}" for key in ("robot", "linear", *SERVOS)}
    config = hardware_config(tmp_path / "hw.toml", ports, replay=replay_folder)
    assert main(["doctor", "--config", str(config)]) == 2
    assert "devices.robot.port = 'twin:robot': twins exist only in simulation" in capsys.readouterr().err


# -- the dialout advice -----------------------------------------------------------------------------------

def test_access_advice_names_the_group_and_the_fix():
    mode = stat.S_IFCHR | 0o660
    words, fix = access_advice("/dev/ttyUSB0", mode=mode, group="dialout", user="ann", in_session=False,
                               in_group_db=False)
    assert words == "ann is not in group dialout, which owns it"
    assert fix == "sudo usermod -aG dialout $USER, then log out and back in"
    words, fix = access_advice("/dev/ttyUSB0", mode=mode, group="dialout", user="ann", in_session=False,
                               in_group_db=True)
    assert "joined group dialout after this login session started" in words and "newgrp dialout" in fix
    words, fix = access_advice("/dev/ttyUSB0", mode=stat.S_IFCHR | 0o600, group="root", user="ann",
                               in_session=False, in_group_db=False)
    assert "only its owner may open it" in words and "udev rule" in fix
