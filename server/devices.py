"""Device supervision for the console: each device connected, disconnected or faulted, and why (issue 19).

The console must start with whatever is missing — an unplugged robot, a twin that is not listening
yet — because the console is also how the operator finds out and fixes it. So instead of one
`lab.connect()` that fails the start, every device is connected on its own:

- `connect_all()` at start: a device that does not open (the port is missing, nothing listens at a
  socket, it does not answer its hello) is `disconnected`, with its port, the error in words and the
  fix, as `mothership doctor` words them (server/doctor_checks.py);
- in the background, a disconnected device is tried again with backoff: 1 s, doubling to 30 s, in
  the lab's clock (ARCHITECTURE.md, "Time": the decision when to retry is the clock's);
- `reconnect(name)`: the operator's button (POST /api/v1/devices/{name}/reconnect): close, open,
  hello — now, without waiting for the backoff;
- `observe(name, error)`: the state monitor reports every read of a device (server/services.py). A
  connected device whose read fails is `faulted` (the error in words), and `connected` again when a
  read succeeds. After LOST_AFTER_FAILURES failed reads in a row its link is taken for lost (cable
  out, power off, the far end of a socket gone): the supervisor closes it and it becomes
  `disconnected`, so the backoff brings it back when it is back — but never while a job runs
  (the executor handles its own device faults: stop, retract, latch; the console keeps serving).

Device names are the config's keys: robot (the arm with its I/O board), linear, servo_1..servo_4,
cameras (the stereo pair). Nothing here moves a device: connecting is the drivers' hello.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from drivers.errors import DeviceTimeoutError

__all__ = ["CONNECTED", "DISCONNECTED", "FAULTED", "DEVICE_NAMES", "MOTION_DEVICES", "DeviceStatus",
           "DeviceSupervisor", "UnknownDevice", "DeviceBusy"]

log = logging.getLogger(__name__)

CONNECTED, DISCONNECTED, FAULTED = "connected", "disconnected", "faulted"
SERVO_NAMES = ("servo_1", "servo_2", "servo_3", "servo_4")
MOTION_DEVICES = ("robot", "linear", *SERVO_NAMES)   # what bring-up (homing) and a job need
DEVICE_NAMES = (*MOTION_DEVICES, "cameras")
FIRST_RETRY_S = 1.0        # clock seconds before the first retry of a disconnected device...
MAX_RETRY_S = 30.0         # ...doubling up to this
# Failed reads in a row before a connected device's link is taken for lost. One failed read is a
# fault (shown); a few in a row (the state monitor reads ~5 times a second, each read with the
# driver's own timeout and retries) is a device that is gone, and only a new connection brings it back.
LOST_AFTER_FAILURES = 3
KIND_WORDS = {"robot": "robot controller", "linear": "linear controller", "servo": "EPOS servo controller",
              "cameras": "cameras"}


class UnknownDevice(LookupError):
    """No device of that name (404)."""


class DeviceBusy(RuntimeError):
    """A job is running: its devices are not closed and opened under it (409)."""


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass
class DeviceStatus:
    """What the console knows about one device (its JSON is one entry of /state's `devices`)."""

    name: str
    kind: str                        # robot, linear, servo, cameras
    port: str                        # as configured (with the twin's pty in simulation)
    state: str = DISCONNECTED
    error: str | None = None         # in words; None while connected
    fix: str | None = None
    since: str = ""                  # wall time of the last state change (for people, never for a decision)
    attempts: int = 0                # failed connects since it was last connected
    next_retry_s: float | None = None  # clock time of the next background try (disconnected only)
    failures: int = 0                # failed reads in a row while connected
    ever_connected: bool = False

    def as_json(self, now_s: float) -> dict[str, Any]:
        retry = None if self.next_retry_s is None else round(max(0.0, self.next_retry_s - now_s), 1)
        return {"state": self.state, "kind": self.kind, "port": self.port, "error": self.error, "fix": self.fix,
                "since": self.since, "attempts": self.attempts, "retry_in_s": retry}


class DeviceSupervisor:
    """See the module docstring. `busy()`: a job is running (no reconnecting under it).
    `on_change(name, old_state, status)`: told every state change (any thread; must not raise)."""

    def __init__(self, lab: Any, *, busy: Callable[[], bool] = lambda: False,
                 on_change: Callable[[str, str, DeviceStatus], Any] | None = None,
                 first_retry_s: float = FIRST_RETRY_S, max_retry_s: float = MAX_RETRY_S) -> None:
        self.lab = lab
        self.clock = lab.clock
        self.busy = busy
        self.on_change = on_change
        self.first_retry_s, self.max_retry_s = float(first_retry_s), float(max_retry_s)
        self._status = {name: DeviceStatus(name, _kind(name), _port_label(lab, name), since=_now_iso())
                        for name in DEVICE_NAMES}
        self._locks = {name: threading.Lock() for name in DEVICE_NAMES}  # one connect at a time per device
        self._lock = threading.Lock()                                     # the statuses
        self._drop: set[str] = set()
        self._wake = self.clock.event()
        self._stop = False
        self._thread: Any = None

    # -- what the console shows ----------------------------------------------------------------

    def as_json(self) -> dict[str, dict[str, Any]]:
        now_s = self.clock.now_s()
        with self._lock:
            return {name: status.as_json(now_s) for name, status in self._status.items()}

    def status(self, name: str) -> DeviceStatus:
        if name not in self._status:
            raise UnknownDevice(f"no device {name!r}; the devices are {', '.join(DEVICE_NAMES)}")
        return self._status[name]

    def not_connected(self, names: tuple[str, ...] = DEVICE_NAMES) -> list[DeviceStatus]:
        """The devices among `names` that are disconnected (a faulted device is connected: its reads fail)."""
        with self._lock:
            return [self._status[name] for name in names if self._status[name].state == DISCONNECTED]

    # -- connecting ------------------------------------------------------------------------------

    def connect_all(self) -> None:
        """The first connect of every device (at start). Never raises: a device that does not open is
        `disconnected` with the reason, and the background loop tries it again."""
        for name in DEVICE_NAMES:
            self._attempt(name, reopen=False)

    def reconnect(self, name: str) -> DeviceStatus:
        """Close and open `name` now (its hello included). DeviceBusy while a job runs."""
        status = self.status(name)
        if self.busy():
            raise DeviceBusy(f"a job is running: {name} is not reconnected under it; wait for it to end "
                             "(or press E-STOP), then reconnect")
        self._attempt(name, reopen=True)
        return status

    def _attempt(self, name: str, *, reopen: bool) -> None:
        parts = _parts(self.lab, name)
        with self._locks[name]:
            if reopen or any(not getattr(part, "is_connected", True) for part in parts):
                if reopen:
                    _close(parts)
                try:
                    for part in parts:
                        part.connect()
                except Exception as error:  # noqa: BLE001 - every way of not opening is a disconnected device
                    _close(parts)  # half a pair open is no pair
                    words, fix = describe_connect_error(name, self._status[name], error)
                    self._set(name, DISCONNECTED, error=words, fix=fix, failed_attempt=True)
                    return
            self._set(name, CONNECTED)

    def _set(self, name: str, state: str, *, error: str | None = None, fix: str | None = None,
             failed_attempt: bool = False) -> None:
        with self._lock:
            status = self._status[name]
            old = status.state
            changed = old != state or (status.error != error and state != CONNECTED) or not status.since
            if old != state:
                status.since = _now_iso()
            status.state, status.error, status.fix = state, error, fix
            status.failures = 0
            if state == CONNECTED:
                status.attempts, status.next_retry_s, status.ever_connected = 0, None, True
            elif state == DISCONNECTED:
                if failed_attempt:
                    status.attempts += 1
                delay_s = min(self.first_retry_s * 2 ** max(0, status.attempts - 1), self.max_retry_s)
                status.next_retry_s = self.clock.now_s() + delay_s
        if changed:
            if state == DISCONNECTED and old != DISCONNECTED:
                log.warning("device %s disconnected: %s", name, error)
            if self.on_change is not None:
                try:
                    self.on_change(name, old, status)
                except Exception:  # noqa: BLE001 - a listener must not stop supervision
                    log.exception("device state listener failed")
        if state == DISCONNECTED:
            self._wake.set()  # the loop's next wake-up may now be sooner

    # -- what the state monitor sees -------------------------------------------------------------

    def observe(self, name: str, error: BaseException | None) -> None:
        """One read of `name` by the state monitor: None when it answered, else what it raised."""
        if self._locks[name].locked():
            return  # (re)connecting right now: its reads fail by design
        with self._lock:
            status = self._status[name]
            state = status.state
        if state == DISCONNECTED:
            return
        if error is None:
            if state == FAULTED:
                self._set(name, CONNECTED)
            return
        words = f"{type(error).__name__}: {error}" if not str(error) else str(error)
        with self._lock:
            status.failures += 1
            failures = status.failures
            status.error = words
        if state == CONNECTED:
            self._set(name, FAULTED, error=words,
                      fix=f"check that the {KIND_WORDS[status.kind]} is powered and cabled to {status.port}; "
                          "it comes back by itself when it answers again")
            with self._lock:
                status.failures = failures
        if failures >= LOST_AFTER_FAILURES and not self.busy():
            with self._lock:
                self._drop.add(name)
            self._wake.set()

    # -- the background loop ---------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._stop = False
            self._thread = self.clock.start_thread(self._loop, name="device-supervisor")

    def stop(self) -> None:
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _loop(self) -> None:
        while not self._stop:
            self._wake.clear()
            with self._lock:
                drops, self._drop = self._drop, set()
            for name in sorted(drops):
                if self.busy():
                    continue  # the executor is handling it; the monitor's next failed read asks again
                with self._lock:
                    last = self._status[name].error
                self._set(name, DISCONNECTED, error=f"link lost: {last}",
                          fix=f"reconnect the {KIND_WORDS[self._status[name].kind]} (cable, power); "
                              "the console tries it again by itself")
                with self._locks[name]:
                    _close(_parts(self.lab, name))
            now_s = self.clock.now_s()
            with self._lock:
                due = [s.name for s in self._status.values()
                       if s.state == DISCONNECTED and s.next_retry_s is not None and s.next_retry_s <= now_s]
            for name in due:
                if self._stop:
                    return
                if not self.busy():
                    self._attempt(name, reopen=True)
            with self._lock:
                waits = [s.next_retry_s for s in self._status.values() if s.state == DISCONNECTED
                         and s.next_retry_s is not None]
            timeout_s = None if not waits else max(0.05, min(waits) - self.clock.now_s())
            self._wake.wait(timeout_s)


# -- the lab's devices by name ------------------------------------------------------------------------

def _kind(name: str) -> str:
    return "servo" if name.startswith("servo_") else name


def _parts(lab: Any, name: str) -> list[Any]:
    """The driver objects behind a device name (the stereo pair is two cameras)."""
    if name == "robot":
        return [lab.robot]
    if name == "linear":
        return [lab.linear]
    if name in SERVO_NAMES:
        return [lab.servos[SERVO_NAMES.index(name)]]
    if name == "cameras":
        left, right = lab.stereo.left, lab.stereo.right
        return [left] if left is right else [left, right]
    raise UnknownDevice(name)


def _close(parts: list[Any]) -> None:
    for part in parts:
        try:
            close = getattr(part, "close", None) or part.disconnect  # close(): the port too, connected or not
            close()
        except Exception:  # noqa: BLE001 - closing a broken link must always finish
            pass


def _port_label(lab: Any, name: str) -> str:
    """The port as the config gives it; a twin's with the pty it was given (simulation)."""
    devices = (lab.config or {}).get("devices") or {}
    if name == "cameras":
        tables = [devices.get("cameras")] if "cameras" in devices else [devices.get("camera_left"),
                                                                        devices.get("camera_right")]
        labels = []
        for table in tables:
            if isinstance(table, dict):
                where = table.get("folder") or table.get("source") or table.get("cti_file") or ""
                labels.append(f"{table.get('type', '?')}{f' {where}' if where else ''}")
        return " + ".join(labels) or "?"
    configured = str((devices.get(name) or {}).get("port", "?"))
    if configured.startswith("twin:"):
        part = _parts(lab, name)[0]
        port = getattr(part, "port", None) or getattr(part, "_port", None)
        actual = getattr(port, "portstr", None) or getattr(port, "port", None)
        return f"{actual} ({configured})" if actual else configured
    return configured


def describe_connect_error(name: str, status: DeviceStatus, error: BaseException) -> tuple[str, str]:
    """(the error in words, the fix) for a device that did not connect, in the doctor's words."""
    from server.doctor_checks import device_path_finding  # noqa: PLC0415 - the doctor's wording

    kind = KIND_WORDS[status.kind]
    port = status.port
    text = str(error) or type(error).__name__
    set_port = f"or set devices.{name}.port to its port (`mothership doctor` lists the serial ports present)"
    if status.kind == "cameras":
        return (f"the cameras ({port}) did not open: {text}",
                "check the cameras' cable and power and the [devices.cameras] table; `mothership doctor` checks them")
    if "://" not in port and not os.path.exists(port):
        finding = device_path_finding(port, what="serial port", fix_missing=f"plug in and power the {kind}, {set_port}")
        return f"{port} {finding.words}", finding.fix or f"plug in and power the {kind}, {set_port}"
    if "://" not in port:
        finding = device_path_finding(port, what="serial port", fix_missing=f"plug in and power the {kind}, {set_port}")
        if not finding.ok:  # exists, but this user may not open it (the dialout group)
            return f"{port}: {finding.words}", finding.fix or "see `mothership doctor`"
    if "refused" in text.lower():
        return (f"nothing answers at {port} (connection refused)",
                f"start the {kind}'s serial server (or its twin: `mothership twin ... --listen {port}`) at that "
                f"address, {set_port}")
    if isinstance(error, DeviceTimeoutError):
        return (f"{port} opened, but the {kind} did not answer: {text}",
                f"check that the {kind} is powered and cabled to {port}, and its baud rate; is devices.{name}.port "
                "the right port?")
    return f"{port}: {text}", f"check the {kind}, its cable and devices.{name}.port; `mothership doctor` says more"
