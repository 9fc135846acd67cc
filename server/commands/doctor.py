"""`mothership doctor`: is everything Apply needs there? A table of findings, each with its fix.

    mothership doctor [--config FILE] [--data-dir DIR] [--json]

Checks every configured device (the port exists, this user may open it — the `dialout` group —,
it opens with the config's baud rate and timeouts, and the device answers its protocol's hello
within its driver's timeout), the cameras (open, one frame), the calibration files (exist, parse,
carry T_robot_camera), the other files the config names, and the data directory with its SQLite
database; then lists the serial ports present with their USB ids, to help fill in the config.
Nothing moves: the hellos are read-only queries (server/doctor_checks.py).

In simulation (config/default.toml) the twins are built as the console builds them
(`drivers.lab.build_lab`) and checked through the same real drivers over their ptys.

Exit 0 when everything Apply needs is there (no check failed), 1 otherwise, 2 for a malformed config
(one line naming the key, server/cli_errors.py's convention).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SECTIONS = ("devices", "cameras", "calibration", "config", "data")
LAB_BUILD_BUDGET_S = 60.0  # wall s for building the simulated lab (world, twins, ptys)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("doctor", help="check devices, cameras, calibration and data directory; "
                                                  "exit 0 when everything Apply needs is there")
    parser.add_argument("--config", type=Path, default=None, help="lab config TOML (default: config/default.toml)")
    parser.add_argument("--data-dir", type=Path, default=Path("data"),
                        help="the console's data directory (default: ./data, as `mothership serve`)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    parser.set_defaults(handler=run)


# -- what the config asks for ---------------------------------------------------------------------------

@dataclass
class Plan:
    """The config, validated as build_lab would, without opening anything."""

    mode: str
    serial: list[Any]                                     # doctor_checks.SerialDevice
    tables: dict[str, dict[str, Any]]                     # devices.<key> tables, as written
    cameras: list[tuple[str, str, Any]]                   # (check, type, config dataclass)
    files: dict[str, str] = field(default_factory=dict)   # calibration/effector/motion (+ sim.world_file)


def validate_config(config: Mapping[str, Any]) -> Plan:
    """Every structural rule build_lab enforces, as a ConfigError naming the key (exit 2)."""
    from drivers.errors import ConfigError
    from drivers.lab import CAMERA_KEYS, SERVO_KEYS, twin_of_port
    from drivers.registry import config_from_table
    from server.doctor_checks import SerialDevice

    mode = str(config.get("mode", "sim"))
    devices = _table(config, "devices", "devices")
    files = {}
    for section, default in (("calibration", "calibration/sim_lab.yaml"), ("effector", "effector.toml"),
                             ("motion", "motion.toml")):
        value = _table(config, section, section).get("file", default)
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"{section}.file = {value!r}: expected a file name")
        files[f"{section}.file"] = value
    if mode == "sim":
        sim = _table(config, "sim", "sim")
        unknown = sorted(set(sim) - {"clock_speed", "seed", "world_file"})
        if unknown:
            raise ConfigError(f"sim: unknown key(s) {unknown}; allowed: clock_speed, seed, world_file")
        speed = sim.get("clock_speed", 1.0)
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0:
            raise ConfigError(f"sim.clock_speed = {speed!r}: expected a number > 0")
        if not isinstance(sim.get("seed", 0), int) or isinstance(sim.get("seed", 0), bool):
            raise ConfigError(f"sim.seed = {sim.get('seed')!r}: expected an integer")
        world_file = sim.get("world_file", "world.toml")
        if not isinstance(world_file, str) or not world_file.strip():
            raise ConfigError(f"sim.world_file = {world_file!r}: expected a file name")
        files["sim.world_file"] = world_file

    twin_names = ("robot", "linear", *SERVO_KEYS)
    serial, tables = [], {}
    for key, kind in (("robot", "robot"), ("linear", "linear"), *((key, "servo") for key in SERVO_KEYS)):
        table = _table(devices, key, f"devices.{key}")
        twin = twin_of_port(key, table.get("port", ""), mode, twin_names)
        device_config = config_from_table(kind, table, where=f"devices.{key}")
        serial.append(SerialDevice(key, kind, str(table["type"]), device_config, twin))
        tables[key] = table

    if "cameras" in devices:
        if any(key in devices for key in CAMERA_KEYS):
            raise ConfigError("devices: give either [devices.cameras] (a stereo pair) or "
                              "[devices.camera_left] and [devices.camera_right], not both")
        table = _table(devices, "cameras", "devices.cameras")
        camera_config = config_from_table("camera", table, where="devices.cameras")
        if table["type"] == "sim" and mode != "sim":
            raise ConfigError("devices.cameras.type = 'sim' needs mode = 'sim' (there is no simulated world)")
        if table["type"] == "opencv":
            raise ConfigError("devices.cameras.type = 'opencv' is a single camera; use [devices.camera_left] and "
                              "[devices.camera_right] for two of those")
        cameras = [("devices.cameras", str(table["type"]), camera_config)]
    else:
        missing = [key for key in CAMERA_KEYS if key not in devices]
        if missing:
            raise ConfigError(f"devices: missing {missing}; give [devices.cameras] or both camera tables")
        cameras = []
        for key in CAMERA_KEYS:
            table = _table(devices, key, f"devices.{key}")
            cameras.append((f"devices.{key}", str(table.get("type")),
                            config_from_table("camera", table, where=f"devices.{key}")))
    unknown_devices = sorted(set(devices) - {"cameras", *tables, *CAMERA_KEYS})
    if unknown_devices:
        raise ConfigError(f"devices: unknown device(s) {unknown_devices}")
    return Plan(mode, serial, tables, cameras, files)


def _table(parent: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    from drivers.errors import ConfigError

    value = parent.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a table, got {value!r:.60}")
    return dict(value)


# -- running the checks ----------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    report = diagnose(args.config, args.data_dir)
    print(json.dumps(report, indent=2) if args.json else render_table(report), flush=True)
    return 0 if report["ready_for_apply"] else 1


def diagnose(config_file: Path | None, data_dir: Path) -> dict[str, Any]:
    """Every check, as one JSON-ready document: rows, serial ports, ready_for_apply."""
    from drivers.clock import HOST_CLOCK
    from drivers.config_files import resolve_config_path
    from drivers.lab import DEFAULT_CONFIG, load_lab_config
    from server import doctor_checks as checks

    started = HOST_CLOCK.now_s()
    config_path = resolve_config_path(config_file or DEFAULT_CONFIG)  # ConfigError naming the file: exit 2
    config = load_lab_config(config_path)
    plan = validate_config(config)
    ports = checks.serial_ports_present()

    rows: list[checks.Row] = [checks.check_data_dir(data_dir)]
    stored: dict[str, Any] = {}

    def database(progress: checks.Progress) -> checks.Row:
        row, stored["calibration_state"] = checks.check_database(data_dir / "mothership.sqlite", progress)
        return row

    database_row = checks.run_bounded([checks.BoundedCheck("data", "database", database, checks.DATABASE_BUDGET_S,
                                                           "the database may be locked by a stuck process")])[0]
    state = stored.get("calibration_state")  # the console's active calibration, if it stored one
    rows.append(database_row)

    calibration_row, rig = checks.check_calibration(plan.files["calibration.file"], needs_transform=state is None)
    rows.append(calibration_row)
    if state is not None:
        calibration_dir = Path(os.environ.get("MOTHERSHIP_CALIBRATION_DIR") or data_dir / "calibrations")
        rows.append(checks.check_active_calibration(state, calibration_dir))
    image_sizes = None if rig is None else {"left": (rig.left.width_px, rig.left.height_px),
                                            "right": (rig.right.width_px, rig.right.height_px)}
    file_rows = _file_rows(plan)
    rows += file_rows

    lab, lab_problem = None, None
    if any(device.twin for device in plan.serial):
        lab, lab_problem = _build_sim_lab(config, plan, calibration_ok=rig is not None, file_rows=file_rows)
    try:
        bounded = _device_checks(plan, lab, lab_problem, ports, rows)
        for check, type_name, camera_config in plan.cameras:
            bounded.append(checks.BoundedCheck(
                "cameras", check,
                lambda progress, c=check, t=type_name, k=camera_config: checks.check_camera(
                    c, t, k, progress, image_sizes=image_sizes, world_file=plan.files.get("sim.world_file")),
                checks.CAMERA_BUDGET_S + float(getattr(camera_config, "timeout_s", 0.0)) * 4,
                "check the camera's cable and power; a network camera URL may be unreachable"))
        rows += checks.run_bounded(bounded)
    finally:
        if lab is not None:
            lab.close()

    rows.sort(key=lambda row: SECTIONS.index(row.section))
    used = {os.path.realpath(device.url): device.check for device in plan.serial if "://" not in device.url}
    for port in ports:
        port["used_by"] = used.get(os.path.realpath(port["device"]))
    counts = {status: sum(row.status == status for row in rows) for status in (checks.OK, checks.WARN, checks.FAIL)}
    return {
        "config": str(config_path),
        "mode": plan.mode,
        "data_dir": str(data_dir),
        "ready_for_apply": counts[checks.FAIL] == 0,
        "summary": counts,
        "rows": [row.as_json() for row in rows],
        "serial_ports": ports,
        "elapsed_s": round(HOST_CLOCK.now_s() - started, 3),
    }


def _file_rows(plan: Plan) -> list[Any]:
    from core.effector import EffectorConstants
    from drivers.config_files import load_toml
    from server import doctor_checks as checks

    def effector(path: Path) -> str:
        constants = EffectorConstants.from_mapping(load_toml(path))
        return f"effector constants, {len(constants.arms)} arms"

    def motion(path: Path) -> str:
        return f"parsed ({len(load_toml(path))} sections)"

    def world(path: Path) -> str:
        from drivers.sim.world_config import check_world_table, load_world_table

        table = load_world_table(str(path))
        check_world_table(table)
        return f"parsed, a {table.get('mode', 'lab')} world"

    rows = [checks.check_config_file("effector.file", plan.files["effector.file"], effector),
            checks.check_config_file("motion.file", plan.files["motion.file"], motion)]
    if "sim.world_file" in plan.files:
        rows.append(checks.check_config_file("sim.world_file", plan.files["sim.world_file"], world))
    return rows


def _build_sim_lab(config: Mapping[str, Any], plan: Plan, *, calibration_ok: bool,
                   file_rows: list[Any]) -> tuple[Any, str | None]:
    """The simulated lab as the console builds it (its twins on ptys), or why it cannot be built.

    Only its twins and their drivers are used: a device the config points at a real port is checked
    on its own (its lab copy gets `loop://`, never opened by a check), the cameras are checked on their
    own (the lab gets the sim pair), and a broken calibration file (its own fail row) is replaced by
    the shipped one, since the twins do not need it."""
    from drivers.lab import build_lab, replace_config

    broken = [row.check for row in file_rows if row.status == "fail"]
    if broken:
        return None, f"the simulated lab needs {', '.join(broken)} (see below)"
    devices = {key: dict(value) for key, value in dict(config["devices"]).items()
               if key not in ("cameras", "camera_left", "camera_right")}
    for device in plan.serial:
        if device.twin is None:
            devices[device.key]["port"] = "loop://"
    devices["cameras"] = {"type": "sim"}
    sections: dict[str, Any] = {"devices": devices}
    if not calibration_ok:
        sections["calibration"] = {"file": "calibration/sim_lab.yaml"}
    outcome: dict[str, Any] = {}

    def build() -> None:
        try:
            outcome["lab"] = build_lab(replace_config(config, **sections))
        except Exception as error:  # noqa: BLE001 - reported on every twin's row
            outcome["error"] = f"{type(error).__name__}: {error}"

    thread = threading.Thread(target=build, name="doctor-sim-lab", daemon=True)
    thread.start()
    thread.join(LAB_BUILD_BUDGET_S)
    if "lab" in outcome:
        return outcome["lab"], None
    return None, outcome.get("error", f"building it took longer than {LAB_BUILD_BUDGET_S:.0f} s")


def _device_checks(plan: Plan, lab: Any, lab_problem: str | None, ports: list[dict[str, Any]],
                   rows: list[Any]) -> list[Any]:
    """A bounded check per serial device; twins (simulation) through the lab's own drivers."""
    from drivers.lab import PTY_TWIN_TIMEOUT_FLOOR_S, SERVO_KEYS
    from drivers.registry import config_from_table
    from server import doctor_checks as checks

    bounded = []
    drivers = {}
    urls: dict[str, str] = {}
    if lab is not None:
        drivers = {"robot": lab.robot, "linear": lab.linear, **dict(zip(SERVO_KEYS, lab.servos))}
        urls = {name: endpoint.url for name, twin in lab.twins.items() for endpoint in lab.endpoints
                if getattr(endpoint, "protocol", None) is twin}
    for device in plan.serial:
        if device.twin is None:
            bounded.append(checks.BoundedCheck(
                "devices", device.check,
                lambda progress, d=device: checks.check_serial_device(d, progress, build=d.config.build,
                                                                      ports_present=ports),
                checks.device_deadline_s(device)))
            continue
        if lab is None or device.twin not in urls:
            rows.append(checks.Row("fail", "devices", device.check,
                                   f"twin:{device.twin}: not checked, the simulated lab could not be built: "
                                   f"{lab_problem or 'its twin has no pty'}", "fix the problem named, then run again",
                                   {"type": device.type_name, "twin": device.twin}))
            continue
        # The lab built this driver on the twin's pty, with the read-timeout floors of drivers/lab.py.
        table = {**plan.tables[device.key], "port": urls[device.twin]}
        for name, floor_s in PTY_TWIN_TIMEOUT_FLOOR_S.get(device.type_name, {}).items():
            table[name] = max(float(table.get(name, 0.0)), floor_s)
        effective = dataclasses.replace(device, config=config_from_table(device.kind, table,
                                                                         where=f"devices.{device.key}"))
        driver = drivers[device.key]
        bounded.append(checks.BoundedCheck(
            "devices", device.check,
            lambda progress, d=effective, drv=driver: checks.check_serial_device(
                d, progress, build=lambda: drv, ports_present=ports, opened_by="opened by the simulated lab"),
            checks.device_deadline_s(effective)))
    return bounded


# -- output -------------------------------------------------------------------------------------------------

def render_table(report: Mapping[str, Any]) -> str:
    rows = report["rows"]
    width = max([len(row["check"]) for row in rows] + [5])
    labels = {"ok": "ok  ", "warn": "WARN", "fail": "FAIL"}
    lines = [f"mothership doctor: {report['config']} (mode {report['mode']}), data directory {report['data_dir']}",
             "", f"{'':4}  {'CHECK':<{width}}  DETAIL"]
    for row in rows:
        lines.append(f"{labels[row['status']]}  {row['check']:<{width}}  {row['detail']}")
        if row["fix"]:
            lines.append(f"{'':4}  {'':<{width}}  fix: {row['fix']}")
    lines += ["", "Serial ports present (pyserial list_ports):"]
    for port in report["serial_ports"]:
        parts = [port["description"] or "-"]
        parts += [f"USB {port['vid_pid']}"] if port["vid_pid"] else []
        parts += [f"serial {port['serial_number']}"] if port["serial_number"] else []
        parts += [f"location {port['location']}"] if port["location"] else []
        parts += [f"← {port['used_by']}"] if port.get("used_by") else []
        lines.append(f"  {port['device']:<14}  {', '.join(parts)}")
        if port["stable_name"]:
            lines.append(f"  {'':<14}  stable name: {port['stable_name']}")
    if not report["serial_ports"]:
        lines.append("  none")
    summary = report["summary"]
    verdict = "yes" if report["ready_for_apply"] else "NO"
    lines += ["", f"Ready for Apply: {verdict} ({summary['fail']} failed, {summary['warn']} warning(s), "
                  f"{summary['ok']} ok; {report['elapsed_s']:.1f} s)"]
    return "\n".join(lines)
