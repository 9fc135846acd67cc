"""The checks behind `mothership doctor` (server/commands/doctor.py).

Every check returns a `Row`: ok / warn / fail, what was checked, the finding in words and, when
something is wrong, the fix. A device is checked through its real driver with that driver's own
lightweight query, so the bytes on the wire are the device's protocol: the robot answers STATUS and
PING, the linear controller a `?` status report, an EPOS a ReadObject of its statusword. Nothing is
moved, homed, enabled or switched: no motion, no output, no state change on any device.

`run_bounded` runs checks in threads, each with a deadline, so a port or a camera that hangs costs
its deadline and is reported as such; the doctor still finishes.
"""

from __future__ import annotations

import datetime as dt
import glob
import grp
import importlib.util
import os
import pwd
import shutil
import sqlite3
import stat
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.clock import HOST_CLOCK
from drivers.errors import ConfigError, DeviceError, DeviceProtocolError, DeviceTimeoutError

OK, WARN, FAIL = "ok", "warn", "fail"
OPEN_BUDGET_S = 5.0       # wall s a port's open (and a driver's build) may take before it counts as hung
CAMERA_BUDGET_S = 15.0    # wall s to open a camera and read one frame
DATABASE_BUDGET_S = 30.0  # wall s for PRAGMA quick_check
LOW_DISK_BYTES = 1 << 30  # under 1 GiB free in the data directory: recordings will not fit for long
DIALOUT_FIX = "sudo usermod -aG {group} $USER, then log out and back in"


@dataclass
class Row:
    """One line of the doctor's table. `facts` are the machine-readable findings (for --json)."""

    status: str
    section: str
    check: str
    detail: str
    fix: str | None = None
    facts: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {"status": self.status, "section": self.section, "check": self.check, "detail": self.detail,
                "fix": self.fix, "facts": self.facts}


# -- running checks with deadlines -----------------------------------------------------------------

class Progress:
    """What a running check is doing now, so a check that overruns its deadline says where it hung."""

    def __init__(self) -> None:
        self.doing = "starting"


@dataclass
class BoundedCheck:
    section: str
    check: str
    run: Callable[[Progress], Row]
    deadline_s: float
    fix_on_timeout: str = "check the device and its cable; a port that blocks on open is often a stuck USB adapter"


def run_bounded(checks: Sequence[BoundedCheck]) -> list[Row]:
    """Run every check in its own daemon thread at once; a check still running at its deadline is a
    fail row naming the deadline and the step it was in (its thread is left behind, never joined)."""
    results: list[Row | None] = [None] * len(checks)
    progress = [Progress() for _ in checks]
    threads = []
    started = HOST_CLOCK.now_s()

    def work(index: int) -> None:
        check = checks[index]
        try:
            results[index] = check.run(progress[index])
        except Exception as error:  # noqa: BLE001 - a doctor reports a broken check, it does not crash
            results[index] = Row(FAIL, check.section, check.check,
                                 f"the check itself failed while {progress[index].doing}: "
                                 f"{type(error).__name__}: {error}", fix="report this as a bug of mothership doctor")

    for index, check in enumerate(checks):
        thread = threading.Thread(target=work, args=(index,), name=f"doctor-{check.check}", daemon=True)
        thread.start()
        threads.append(thread)
    for index, (check, thread) in enumerate(zip(checks, threads)):
        thread.join(max(0.0, started + check.deadline_s - HOST_CLOCK.now_s()))
        if results[index] is None:
            results[index] = Row(FAIL, check.section, check.check,
                                 f"did not finish within {check.deadline_s:.1f} s: stuck while {progress[index].doing}",
                                 fix=check.fix_on_timeout, facts={"timed_out": True, "deadline_s": check.deadline_s})
    return [row for row in results if row is not None]


# -- device files and the user's right to open them ---------------------------------------------------

@dataclass
class PathFinding:
    ok: bool
    words: str
    fix: str | None = None
    facts: dict[str, Any] = field(default_factory=dict)


def device_path_finding(path: str, *, what: str, fix_missing: str, default_group: str = "dialout") -> PathFinding:
    """Does `path` exist, is it a character device, and may this user read and write it?"""
    if not os.path.exists(path):
        if os.path.islink(path):
            return PathFinding(False, f"is a link to {os.readlink(path)}, which does not exist", fix_missing,
                               {"exists": False})
        return PathFinding(False, "does not exist", fix_missing, {"exists": False})
    info = os.stat(path)
    owner, group = _user_name(info.st_uid), _group_name(info.st_gid)
    shown = f"{stat.filemode(info.st_mode)} {owner}:{group}"
    facts: dict[str, Any] = {"exists": True, "mode": stat.filemode(info.st_mode), "owner": owner, "group": group}
    if not stat.S_ISCHR(info.st_mode):
        return PathFinding(False, f"exists but is not a {what} (a character device): {shown}",
                           f"point the config at the {what}, not at a regular file", {**facts, "char_device": False})
    if os.access(path, os.R_OK | os.W_OK):
        return PathFinding(True, f"exists, read/write for you ({shown})", None, {**facts, "access": True})
    user = _user_name(os.geteuid())
    words, fix = access_advice(path, mode=info.st_mode, group=group, user=user,
                               in_session=info.st_gid in (os.getegid(), *os.getgroups()),
                               in_group_db=_in_group_db(user, info.st_gid), default_group=default_group)
    return PathFinding(False, f"exists ({shown}) but {words}", fix, {**facts, "access": False})


def access_advice(path: str, *, mode: int, group: str, user: str, in_session: bool, in_group_db: bool,
                  default_group: str = "dialout") -> tuple[str, str]:
    """Why `user` may not open `path`, and the fix: (words, fix)."""
    group_rw = mode & (stat.S_IRGRP | stat.S_IWGRP) == (stat.S_IRGRP | stat.S_IWGRP)
    if not group_rw:
        return (f"only its owner may open it, and {user} is not root",
                f"add a udev rule giving group {default_group} read/write (SUBSYSTEM==\"tty\", GROUP=\"{default_group}\", "
                f"MODE=\"0660\"), then replug the device; and {DIALOUT_FIX.format(group=default_group)}")
    if in_group_db and not in_session:
        return (f"{user} joined group {group} after this login session started",
                f"log out and back in (or run `newgrp {group}`) so the session has group {group}")
    if in_session:
        return (f"{user} is in group {group} and still may not open it (ACLs? SELinux?)",
                f"check `getfacl {path}` and the security policy")
    return (f"{user} is not in group {group}, which owns it", DIALOUT_FIX.format(group=group))


def _user_name(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def _group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _in_group_db(user: str, gid: int) -> bool:
    try:
        return user in grp.getgrgid(gid).gr_mem or pwd.getpwnam(user).pw_gid == gid
    except KeyError:
        return False


# -- serial devices through their real drivers ---------------------------------------------------------

@dataclass(frozen=True)
class SerialDevice:
    """A configured serial device: `config` is its registered config dataclass (port resolved)."""

    key: str                 # "robot", "linear", "servo_1"
    kind: str                # the registry's device kind: robot, linear, servo
    type_name: str           # line, grbl, epos
    config: Any
    twin: str | None = None  # the twin's name when the config says port = "twin:NAME"

    @property
    def check(self) -> str:
        return f"devices.{self.key}"

    @property
    def url(self) -> str:
        return str(self.config.port)


def hello_budget(device: SerialDevice) -> tuple[int, float, str]:
    """(attempts, seconds per attempt, what the hello is) of the device's driver, from its config."""
    config = device.config
    attempts = 1 + int(getattr(config, "retries", 0))
    if device.type_name == "line":
        return attempts, float(config.timeout_s), "STATUS"
    if device.type_name == "grbl":
        return attempts, float(config.status_timeout_s), "a '?' status report"
    if device.type_name == "epos":
        return attempts, float(config.timeout_s), "a statusword read (ReadObject 0x6041)"
    return attempts, float(getattr(config, "timeout_s", 1.0)), "its connect()"


def device_deadline_s(device: SerialDevice) -> float:
    """The watchdog of one device check: the open, then a few hellos at the driver's worst case."""
    attempts, per_attempt_s, _ = hello_budget(device)
    reads_per_attempt = 5 if device.type_name == "epos" else 1  # an EPOS exchange is several reads
    return min(120.0, OPEN_BUDGET_S + 4 * attempts * per_attempt_s * reads_per_attempt + 2.0)


def check_serial_device(device: SerialDevice, progress: Progress, *, build: Callable[[], Any],
                        ports_present: Sequence[dict[str, Any]], opened_by: str | None = None) -> Row:
    """Port exists → the user may open it → it opens → the device answers its hello. Then disconnect.

    `build()` returns the driver with its port opened (the config's `build()` on hardware, the lab's
    driver in simulation, where `opened_by` says who opened it)."""
    where = f"{device.type_name} on {device.url}" + (f" (twin:{device.twin})" if device.twin else "")
    facts: dict[str, Any] = {"type": device.type_name, "port": device.url, "twin": device.twin}
    steps: list[str] = []

    progress.doing = f"looking at {device.url}"
    if "://" in device.url:
        steps.append("a pyserial URL (no device file to check)")
        facts["url"] = True
    else:
        finding = device_path_finding(device.url, what="serial port",
                                      fix_missing=_fix_missing_port(device, ports_present))
        facts.update(finding.facts)
        steps.append(finding.words)
        if not finding.ok:
            return Row(FAIL, "devices", device.check, f"{where}: {'; '.join(steps)}", finding.fix,
                       {**facts, "opened": False, "answered": False})

    progress.doing = f"opening {device.url}"
    try:
        driver = build()
    except Exception as error:  # noqa: BLE001 - SerialException, OSError, DeviceError: all mean "does not open"
        return Row(FAIL, "devices", device.check, f"{where}: {'; '.join(steps)}; cannot open it: {error}",
                   _fix_open(error, device), {**facts, "opened": False, "answered": False})
    facts["opened"] = True
    baud = getattr(device.config, "baudrate", None)
    steps.append(opened_by or (f"opened at {baud} baud" if baud else "opened"))

    attempts, per_attempt_s, what = hello_budget(device)
    facts["hello"] = {"query": what, "attempts": attempts, "timeout_s": per_attempt_s}
    try:
        status, words, fix, answer = _hello(driver, progress, what)
    except DeviceTimeoutError as error:
        return Row(FAIL, "devices", device.check,
                   f"{where}: {'; '.join(steps)}; no answer to {what} within its timeout "
                   f"({attempts} × {per_attempt_s:.2f} s): {error}",
                   f"check that the device is powered and cabled to {device.url}, and its baud rate ({baud}); "
                   f"is devices.{device.key}.port the right port?", {**facts, "answered": False})
    except DeviceProtocolError as error:
        return Row(FAIL, "devices", device.check,
                   f"{where}: {'; '.join(steps)}; something answered, but not in the {device.type_name} protocol: "
                   f"{error}", f"check the baud rate ({baud}) and that devices.{device.key}.port is this device's "
                   "port (two swapped ports answer in each other's protocol)", {**facts, "answered": False})
    except DeviceError as error:
        return Row(FAIL, "devices", device.check, f"{where}: {'; '.join(steps)}; {error}",
                   "see the message; fix the device, then run the doctor again", {**facts, "answered": False})
    finally:
        progress.doing = "disconnecting"
        _release(driver)
    steps.append(words)
    return Row(status, "devices", device.check, f"{where}: {'; '.join(steps)}", fix,
               {**facts, "answered": True, "answer": answer})


def _hello(driver: Any, progress: Progress, what: str) -> tuple[str, str, str | None, dict[str, Any]]:
    """The driver's lightweight query: (status, words, fix, answer). Reads only; moves nothing."""
    from drivers.epos.driver import EposServo
    from drivers.grbl.driver import GrblLinearAxes
    from drivers.grbl.protocol import describe_alarm
    from drivers.robot_line.driver import RobotLineDriver
    from drivers.servo import ServoState

    progress.doing = f"waiting for the answer to {what}"
    driver.connect()  # each driver's connect() is its hello: STATUS, '?', a statusword read
    if isinstance(driver, RobotLineDriver):
        state = driver.refresh_status()
        progress.doing = "waiting for the answer to PING"
        round_trip_s = driver.ping()
        progress.doing = "waiting for the answer to GETIO"
        _, inputs = driver.io_state()  # a read of the I/O board; outputs are left as they are
        words = f"answered STATUS ({state}), PING in {round_trip_s * 1e3:.1f} ms and GETIO"
        answer = {"state": state, "ping_ms": round(round_trip_s * 1e3, 3), "inputs": inputs}
        if inputs.get("estop"):
            return (WARN, words + "; the E-stop input is active", "release the E-stop: the console's bring-up "
                    "refuses to start while it is active", answer)
        if state in ("FAULT", "ESTOP"):
            return (WARN, words, f"the controller is in {state}: clear the cause; the console's bring-up resets "
                    "it (RESET) before moving", answer)
        return OK, words, None, answer
    if isinstance(driver, GrblLinearAxes):
        report = driver.status()
        answer = {"state": report.state, "alarm": report.alarm_code, "positions_mm": list(map(float, report.positions_mm))}
        words = f"answered a status report: {report.state}"
        if report.state == "Alarm" and report.alarm_code is not None:
            text, check = describe_alarm(report.alarm_code)
            words += f" (ALARM:{report.alarm_code}, {text})"
            if report.alarm_code == 11:  # every grbl with homing enabled starts here; bring-up homes it
                return OK, words + "; the console homes the axes at bring-up", None, answer
            return WARN, words, check, answer
        if report.needs_reset:
            return WARN, words, "the controller waits for a soft reset; the console sends one at bring-up", answer
        return OK, words, None, answer
    if isinstance(driver, EposServo):
        word = driver.read_object(0x6041)
        state = driver.state
        answer = {"statusword": f"0x{word:04X}", "state": state.value}
        words = f"answered: statusword 0x{word:04X} ({state.value})"
        if state in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
            code = driver.drive_fault_code()
            answer["fault_code"] = f"0x{code:04X}"
            return (WARN, words + f", fault 0x{code:04X}", "fix the drive's fault cause; the console clears it "
                    "(fault reset) and homes at bring-up", answer)
        return OK, words, None, answer
    return OK, "connected (no lightweight query known for this driver type)", None, {}


def _release(driver: Any) -> None:
    """Disconnect and close the driver's port, connected or not: the doctor built it, so it closes it."""
    try:
        driver.close()
    except Exception:  # noqa: BLE001 - releasing must always finish
        pass


def _fix_missing_port(device: SerialDevice, ports_present: Sequence[dict[str, Any]]) -> str:
    present = ", ".join(_port_label(port) for port in ports_present) or "none"
    return (f"plug in and power the {device.kind} controller, or set devices.{device.key}.port to its port "
            f"(serial ports present: {present})")


def _port_label(port: dict[str, Any]) -> str:
    extras = [text for text in (port.get("description"), port.get("vid_pid")) if text]
    return port["device"] + (f" ({', '.join(extras)})" if extras else "")


def _fix_open(error: Exception, device: SerialDevice) -> str:
    text = str(error)
    if "Permission denied" in text or "Errno 13" in text:
        return DIALOUT_FIX.format(group="dialout")
    if "busy" in text.lower() or "lock" in text.lower():
        return (f"another program holds {device.url}: find it with `fuser -v {device.url}` and stop it "
                "(ModemManager probes new USB serial adapters: disable it or blacklist the adapter)")
    return f"check devices.{device.key}.port and the cable"


# -- the serial ports present -------------------------------------------------------------------------

def serial_ports_present() -> list[dict[str, Any]]:
    """pyserial's list_ports, with USB ids and the stable /dev/serial/by-id name of each when there is one."""
    from serial.tools import list_ports

    stable: dict[str, str] = {}
    for folder in ("/dev/serial/by-path", "/dev/serial/by-id"):  # by-id last: it wins
        for link in sorted(glob.glob(f"{folder}/*")):
            stable[os.path.realpath(link)] = link
    ports = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        vid_pid = f"{port.vid:04X}:{port.pid:04X}" if port.vid is not None and port.pid is not None else None
        ports.append({
            "device": port.device,
            "description": None if port.description in (None, "", "n/a") else port.description,
            "vid_pid": vid_pid,
            "serial_number": port.serial_number,
            "location": port.location,
            "manufacturer": port.manufacturer,
            "product": port.product,
            "hwid": None if port.hwid in (None, "n/a") else port.hwid,
            "stable_name": stable.get(os.path.realpath(port.device)),
        })
    return ports


# -- cameras ------------------------------------------------------------------------------------------

def check_camera(check: str, type_name: str, config: Any, progress: Progress, *,
                 image_sizes: dict[str, tuple[int, int]] | None, world_file: str | None = None) -> Row:
    """One camera table: [devices.cameras] (a pair) or [devices.camera_left|right] (one camera)."""
    if type_name == "sim":
        return Row(OK, "cameras", check, f"sim: a stereo pair rendered from the simulated world ({world_file})",
                   facts={"type": "sim"})
    if type_name == "genicam":
        return _check_genicam(check, config, progress, image_sizes)
    if type_name == "opencv":
        return _check_opencv(check, config, progress, image_sizes)
    progress.doing = f"building the {type_name} camera(s)"
    try:
        built = config.build()
    except ConfigError as error:
        return Row(FAIL, "cameras", check, f"{type_name}: {error}", "fix the path in the config, or record pairs there",
                   facts={"type": type_name})
    cameras = [built.left, built.right] if hasattr(built, "left") else [built]
    return _read_one_frame(check, type_name, cameras, progress, image_sizes,
                           where=f"{len(built)} pair(s) in {config.folder}" if type_name == "replay" else "")


def _check_opencv(check: str, config: Any, progress: Progress, image_sizes: dict[str, tuple[int, int]] | None) -> Row:
    source = str(config.source).strip()
    facts: dict[str, Any] = {"type": "opencv", "source": source}
    if source.isdigit() and sys.platform.startswith("linux"):
        node = f"/dev/video{int(source)}"
        finding = device_path_finding(node, what="video device", default_group="video",
                                      fix_missing=f"plug the camera in, or set {check}.source to the index of a "
                                                  f"/dev/video* device that exists ({_video_devices()})")
        facts.update(finding.facts)
        if not finding.ok:
            return Row(FAIL, "cameras", check, f"opencv source {source!r}: {node} {finding.words}", finding.fix, facts)
    return _read_one_frame(check, "opencv", [config.build()], progress, image_sizes,
                           where=f"source {source!r}", facts=facts)


def _video_devices() -> str:
    return ", ".join(sorted(glob.glob("/dev/video*"))) or "there are none"


def _check_genicam(check: str, config: Any, progress: Progress,
                   image_sizes: dict[str, tuple[int, int]] | None) -> Row:
    from drivers.cameras import genicam_features
    from drivers.cameras.genicam_camera import INSTALL_HINT

    facts: dict[str, Any] = {"type": "genicam", "left_serial": config.left_serial, "right_serial": config.right_serial}
    if importlib.util.find_spec("harvesters") is None:
        return Row(FAIL, "cameras", check, "genicam: the harvesters package is not installed (cameras not opened)",
                   INSTALL_HINT, {**facts, "harvesters": False})
    facts["harvesters"] = True
    try:
        facts["cti_files"] = genicam_features.resolve_cti_files(config.cti_file)
    except ConfigError as error:
        return Row(FAIL, "cameras", check, f"genicam: {error} (cameras not opened)",
                   "install your cameras' GenTL producer (Vimba X for Allied Vision) and set cti_file", facts)
    progress.doing = "loading harvesters and the GenTL producer"
    try:
        pair = config.build()
    except (ConfigError, DeviceError, OSError, ImportError) as error:
        return Row(FAIL, "cameras", check, f"genicam: {error}", INSTALL_HINT, facts)
    return _read_one_frame(check, "genicam", [pair.left, pair.right], progress, image_sizes,
                           where=f"serials {config.left_serial}/{config.right_serial}", facts=facts)


def _read_one_frame(check: str, type_name: str, cameras: list[Any], progress: Progress,
                    image_sizes: dict[str, tuple[int, int]] | None, *, where: str = "",
                    facts: dict[str, Any] | None = None) -> Row:
    """Connect every camera, read one frame from each, disconnect; compare with the calibration's size."""
    facts = {"type": type_name, **(facts or {})}
    label = f"{type_name} {where}".strip()
    sizes: dict[str, tuple[int, int]] = {}
    try:
        for camera in cameras:
            progress.doing = f"opening camera {camera.name}"
            camera.connect()
        for camera in cameras:
            progress.doing = f"reading a frame from camera {camera.name}"
            sizes[camera.name] = tuple(int(v) for v in camera.read().resolution)  # type: ignore[assignment]
    except (DeviceError, ConfigError) as error:
        return Row(FAIL, "cameras", check, f"{label}: {error}",
                   "check that the camera is plugged in, powered and not used by another program", facts)
    finally:
        for camera in cameras:
            try:
                camera.disconnect()
            except Exception:  # noqa: BLE001 - releasing must always finish
                pass
    facts["resolution"] = {name: list(size) for name, size in sizes.items()}
    shown = ", ".join(f"{name} {w}×{h}" for name, (w, h) in sizes.items())
    words = f"{label}: opened, read one frame ({shown})"
    mismatch = _size_mismatch(check, sizes, image_sizes)
    if mismatch:
        return Row(WARN, "cameras", check, f"{words}; {mismatch}", "set the cameras' resolution to the "
                   "calibration's (width_px/height_px), or calibrate at this resolution", facts)
    return Row(OK, "cameras", check, words, facts=facts)


def _size_mismatch(check: str, sizes: dict[str, tuple[int, int]],
                   image_sizes: dict[str, tuple[int, int]] | None) -> str | None:
    if not image_sizes:
        return None
    for name, size in sizes.items():
        side = "right" if name == "right" or check.endswith("right") else "left"
        wanted = image_sizes.get(side)
        if wanted is not None and tuple(size) != tuple(wanted):
            return f"the calibration is for {wanted[0]}×{wanted[1]} images but camera {name} delivers {size[0]}×{size[1]}"
    return None


# -- calibration and config files ------------------------------------------------------------------------

def check_calibration(file: str, *, needs_transform: bool) -> tuple[Row, Any]:
    """The stereo calibration the config names: exists, parses, has T_robot_camera (Apply needs it)."""
    from drivers.calibration_files import load_stereo_rig

    try:
        rig = load_stereo_rig(file)
    except ConfigError as error:
        return Row(FAIL, "calibration", "calibration.file", str(error),
                   "write it with `mothership calibrate stereo ... --out FILE`, or set calibration.file to an existing "
                   "calibration", {"file": file, "exists": "not found" not in str(error)}), None
    path = _resolved(file)
    facts: dict[str, Any] = {"file": file, "path": str(path), "exists": True, "parsed": True,
                             "image_size": [rig.left.width_px, rig.left.height_px],
                             "baseline_mm": round(float(sum(v * v for v in rig.T)) ** 0.5, 3),
                             "T_robot_camera": rig.T_robot_camera is not None, **_file_age(path)}
    words = (f"{file}: a {rig.left.width_px}×{rig.left.height_px} stereo pair, baseline {facts['baseline_mm']:.1f} mm, "
             f"written {facts['written']} ({facts['age']} ago)")
    if rig.T_robot_camera is None:
        status = FAIL if needs_transform else WARN
        return Row(status, "calibration", "calibration.file",
                   f"{words}; it has no T_robot_camera (the camera→robot transform), so Apply cannot place cups",
                   "run the camera→robot procedure (the console's calibration page, or `mothership calibrate "
                   "camera-robot`) and save the result into this file", facts), rig
    x, y, z = (float(v) for v in rig.T_robot_camera[:3, 3])
    return Row(OK, "calibration", "calibration.file",
               f"{words}; T_robot_camera present (left camera at [{x:.0f}, {y:.0f}, {z:.0f}] mm in the robot frame)",
               facts=facts), rig


def _resolved(file: str) -> Path:
    from drivers.config_files import config_dir

    path = Path(file)
    return path if path.exists() else config_dir() / path


def _file_age(path: Path) -> dict[str, Any]:
    try:
        written = dt.datetime.fromtimestamp(path.stat().st_mtime, tz=dt.UTC)
    except OSError:
        return {"written": "?", "age": "?"}
    age_s = max(0.0, (dt.datetime.now(tz=dt.UTC) - written).total_seconds())
    return {"written": written.astimezone().strftime("%Y-%m-%d %H:%M"), "age": _duration(age_s),
            "age_days": round(age_s / 86400, 2)}


def _duration(seconds: float) -> str:
    for unit, size in (("days", 86400), ("hours", 3600), ("minutes", 60)):
        if seconds >= 2 * size:
            return f"{seconds / size:.0f} {unit}"
    return f"{seconds:.0f} s"


def check_config_file(check: str, file: str, parse: Callable[[Path], str]) -> Row:
    """A file the config names (effector, motion, world): found and parsed by its own loader."""
    from drivers.config_files import resolve_config_path

    try:
        path = resolve_config_path(file)
        words = parse(path)
    except (ConfigError, ValueError, OSError) as error:
        return Row(FAIL, "config", check, f"{file}: {error}",
                   f"fix the file, or set {check} to a valid one (config/ has the shipped ones)", {"file": file})
    return Row(OK, "config", check, f"{file}: {words}", facts={"file": file, "path": str(path)})


# -- the data directory ------------------------------------------------------------------------------------

def check_data_dir(data_dir: Path) -> Row:
    """--data-dir: exists (or can be made) and is writable, with some disk space free. Creates nothing."""
    shown = str(data_dir)
    facts: dict[str, Any] = {"path": str(data_dir.resolve())}
    if data_dir.exists() and not data_dir.is_dir():
        return Row(FAIL, "data", "data directory", f"{shown} exists but is not a directory",
                   "give --data-dir a directory", facts)
    existing = data_dir.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent  # the folder `serve` would create it in
    facts["exists"] = existing == data_dir.absolute()
    writable = os.access(existing, os.W_OK | os.X_OK)
    facts["writable"] = writable
    if not writable:
        where = shown if facts["exists"] else f"{existing} (where it would be created)"
        return Row(FAIL, "data", "data directory", f"{where} is not writable by you",
                   f"choose a --data-dir you may write, or `sudo chown $USER {existing}`", facts)
    free = shutil.disk_usage(existing).free
    facts["free_bytes"] = free
    words = (f"{shown}: exists, writable" if facts["exists"]
             else f"{shown}: does not exist yet; `mothership serve` creates it ({existing} is writable)")
    words += f"; {free / (1 << 30):.1f} GiB free"
    if free < LOW_DISK_BYTES:
        return Row(WARN, "data", "data directory", words, "free some disk space: recordings fill it", facts)
    return Row(OK, "data", "data directory", words, facts=facts)


def check_database(path: Path, progress: Progress) -> tuple[Row, dict[str, Any] | None]:
    """The console's SQLite file, opened read-only: PRAGMA quick_check, schema versions known to this
    software; returns the stored calibration state (or None) for the calibration check."""
    if not path.exists():
        return Row(OK, "data", "database", f"{path}: not created yet (`mothership serve` creates it)",
                   facts={"path": str(path), "exists": False}), None
    from server.storage.recording import SERVER_MIGRATIONS

    facts: dict[str, Any] = {"path": str(path), "exists": True}
    progress.doing = "running PRAGMA quick_check"
    try:
        connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=2.0)
        try:
            verdict = [row[0] for row in connection.execute("PRAGMA quick_check").fetchall()]
            tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            versions = ({int(row[0]) for row in connection.execute("SELECT version FROM schema_version")}
                        if "schema_version" in tables else set())
            state = None
            if "calibration_state" in tables:
                found = connection.execute("SELECT active_name, t_robot_camera_stale, kept_t_robot_camera_json, "
                                           "updated_at, actor, reason FROM calibration_state WHERE id = 1").fetchone()
                if found is not None:
                    state = dict(zip(("name", "stale", "kept_json", "updated_at", "actor", "reason"), found))
        finally:
            connection.close()
    except sqlite3.Error as error:
        return Row(FAIL, "data", "database", f"{path}: cannot be read as SQLite: {error}",
                   "restore it from a backup, or move it away to start a new one", facts), None
    facts["quick_check"] = verdict
    if verdict != ["ok"]:
        return Row(FAIL, "data", "database", f"{path}: PRAGMA quick_check reports damage: {'; '.join(verdict[:3])}",
                   "restore it from a backup, or move it away to start a new one", facts), None
    unknown = sorted(versions - {migration.version for migration in SERVER_MIGRATIONS})
    facts["schema_versions"] = sorted(versions)
    if unknown:
        return Row(FAIL, "data", "database", f"{path}: schema version(s) {unknown} are newer than this software",
                   "upgrade Mothership (or use the database with the version that wrote it)", facts), state
    return Row(OK, "data", "database", f"{path}: quick_check ok, {len(versions)} schema version(s) applied",
               facts=facts), state


def check_active_calibration(state: dict[str, Any], calibration_dir: Path) -> Row:
    """The calibration the console restores at start (stored in the database), and its stale flag."""
    import json

    import numpy as np

    from drivers.calibration_files import load_stereo_rig
    from drivers.config_files import config_dir

    name = str(state["name"])
    facts: dict[str, Any] = {"name": name, "stale": bool(state["stale"]), "updated_at": state["updated_at"],
                             "actor": state["actor"], "reason": state["reason"]}
    candidates = [folder / f"{name}{suffix}" for folder in (calibration_dir, config_dir() / "calibration")
                  for suffix in (".yaml", ".yml")]
    path = next((candidate for candidate in candidates if candidate.is_file()), None)
    set_by = f"set {state['updated_at']}" + (f" by {state['actor']}" if state["actor"] else "")
    if path is None:
        return Row(FAIL, "calibration", "calibration.active",
                   f"the console's active calibration {name!r} ({set_by}) is in neither {calibration_dir} nor "
                   f"{config_dir() / 'calibration'}", "activate an existing calibration in the console", facts)
    facts["path"] = str(path)
    try:
        rig = load_stereo_rig(path)
    except ConfigError as error:
        return Row(FAIL, "calibration", "calibration.active", f"active calibration {name!r}: {error}",
                   "activate another calibration in the console", facts)
    transform = rig.T_robot_camera if state["kept_json"] is None else np.array(json.loads(state["kept_json"]))
    facts["T_robot_camera"] = transform is not None
    if transform is None:
        return Row(FAIL, "calibration", "calibration.active",
                   f"active calibration {name!r} ({path}, {set_by}) has no T_robot_camera",
                   "run the camera→robot procedure in the console", facts)
    if state["stale"]:
        return Row(FAIL, "calibration", "calibration.active",
                   f"active calibration {name!r} ({set_by}): T_robot_camera is marked stale"
                   + (f" ({state['reason']})" if state["reason"] else "") + "; the console refuses Apply until it "
                   "is re-fitted or kept", "re-fit the camera→robot transform, or keep it, in the console", facts)
    return Row(OK, "calibration", "calibration.active",
               f"the console restores calibration {name!r} ({path}, {set_by}); T_robot_camera present, not stale",
               facts=facts)
