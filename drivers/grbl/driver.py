"""`GrblLinearAxes`: the four linear axes over a grblHAL-compatible serial link (docs/protocols/linear.md).

The driver is handed an opened port (`serial.serial_for_url(...)`, done by
`GrblLinearConfig.build()`), so tests give it a pty served by the twin. One line is in
flight at a time: write it, read until `ok`, `error:N` or `ALARM:N`. Realtime bytes
(`?`, `!`, `~`, 0x18) go out at once. Every line read on the way — an alarm, a reset
banner, a status report, a message — updates what the driver believes about the machine,
so its idea of the state stays true after an alarm or a reset even when nobody asked.
Timeouts are bounded: an idempotent line (absolute moves, unlock) or a status query is
retried a few times, then a domain error names the device and what to check.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import serial

from drivers.base import requires_connection
from drivers.clock import HOST_CLOCK, Clock
from drivers.errors import DeviceProtocolError, DeviceTimeoutError
from drivers.grbl import protocol as P
from drivers.linear import (
    AXIS_NAMES,
    LinearAlarmError,
    LinearAxes,
    LinearCommandError,
    LinearStatus,
    LinkLostError,
)
from drivers.registry import register_device


class GrblLinearAxes(LinearAxes):
    """The LinearAxes device kind spoken as grblHAL over a serial port (the driver owns the port)."""

    def __init__(self, port: serial.SerialBase, *, name: str = "linear", travel_min_mm: float = 0.0,
                 travel_max_mm: float = 160.0, max_feed_mm_min: float = 3000.0,
                 command_timeout_s: float = 1.0, status_timeout_s: float = 0.5, home_timeout_s: float = 60.0,
                 reset_timeout_s: float = 1.0, retries: int = 2, poll_interval_s: float = 0.02,
                 clock: Clock | None = None) -> None:
        super().__init__(name, travel_min_mm=travel_min_mm, travel_max_mm=travel_max_mm,
                         max_feed_mm_min=max_feed_mm_min)
        if retries < 0:
            raise ValueError(f"retries: must be >= 0, got {retries}")
        self._port = port
        self.clock = clock or HOST_CLOCK  # waits and deadlines in this clock's seconds
        self.command_timeout_s = float(command_timeout_s)
        self.status_timeout_s = float(status_timeout_s)
        self.home_timeout_s = float(home_timeout_s)
        self.reset_timeout_s = float(reset_timeout_s)
        self.retries = int(retries)
        self.poll_interval_s = float(poll_interval_s)
        self._lock = self.clock.rlock()         # one line in flight; reading the port (waits while held)
        self._write_lock = self.clock.lock()    # whole writes, so a realtime byte never splits a line
        self._buffer = bytearray()
        self._state = "Unknown"
        self._alarm: int | None = None
        self._needs_reset = False
        self._banners_seen = 0
        self._garbage_seen = 0
        self._last_status: LinearStatus | None = None
        self.messages: deque[str] = deque(maxlen=50)
        self._homing_failed_axis: str | None = None

    # -- what the driver believes ------------------------------------------------------------

    @property
    def state(self) -> str:
        """The last known state: Idle/Run/Hold/Alarm/Home, or Unknown (before an answer, after a timeout)."""
        return self._state

    @property
    def alarm_code(self) -> int | None:
        return self._alarm if self._state == "Alarm" else None

    @property
    def needs_reset(self) -> bool:
        return self._needs_reset

    @property
    def last_status(self) -> LinearStatus | None:
        return self._last_status

    # -- lifecycle ---------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            if not self._port.is_open:
                self._port.open()
        except (serial.SerialException, OSError) as error:
            raise LinkLostError(self.name, f"cannot open port {self._port.name!r}: {error}; check the path and the cable") from error
        try:
            self._buffer.clear()
            self._state = "Unknown"
            self._query_status()   # proves someone grbl-like answers; raises a timeout naming the port
        except BaseException:
            self._disconnect()     # a failed hello leaves no open port behind; connect() opens it again
            raise

    def _disconnect(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass
        self._state = "Unknown"

    def close(self) -> None:
        """Disconnect, and close the port even if connect() never succeeded (the port comes opened, e.g.
        from GrblLinearConfig.build). connect() opens it again."""
        try:
            self.disconnect()
        finally:
            self._disconnect()

    # -- the LinearAxes API ------------------------------------------------------------------

    @requires_connection
    def status(self) -> LinearStatus:
        with self._lock:
            return self._query_status()

    @requires_connection
    def wait_idle(self, timeout_s: float) -> LinearStatus:
        deadline = self.clock.now_s() + float(timeout_s)
        while True:
            status = self.status()
            if status.state == "Idle":
                return status
            if status.state == "Alarm":
                if self._alarm is None:
                    self._settle()   # the ALARM:N line may trail the status report that showed it
                raise self._alarm_error(self._alarm, "while waiting for the move to finish")
            if self.clock.now_s() >= deadline:
                positions = ", ".join(f"{v:.3f}" for v in status.positions_mm)
                raise DeviceTimeoutError(
                    self.name, f"still {status.state} after {timeout_s:g} s (positions {positions} mm); "
                    "check for a feed hold (resume()) or an obstruction")
            self.clock.sleep_s(self.poll_interval_s)

    @requires_connection
    def home(self, timeout_s: float | None = None, *, axes: Sequence[int] | None = None) -> None:
        """Home all axes with `$H` (axes=None) or each listed axis index (0–3) with `$HX`, `$HY`, ..."""
        timeout = self.home_timeout_s if timeout_s is None else float(timeout_s)
        if axes is not None:
            axes = [int(a) for a in axes]
            bad = [a for a in axes if not 0 <= a < P.N_AXES]
            if bad:
                raise ValueError(f"axes: expected indices 0..3 (arms 1–4), got {bad}")
        with self._lock:
            self._refuse_if_reset_needed("home")
            for group in ([None] if axes is None else [[a] for a in axes]):
                self._homing_failed_axis = None
                which = "all axes" if group is None else f"axis {AXIS_NAMES[group[0]]}"
                try:
                    self._command(P.home_line(group), timeout_s=timeout, idempotent=False,
                                  what=f"homing {which}")
                except LinearAlarmError as error:
                    raise self._homing_error(which, error.code) from error
            self._query_status()

    # Realtime bytes go out at once, even while another thread waits for an answer (a homing
    # cycle holds the command lock for its whole length): only the write lock is taken.

    @requires_connection
    def feed_hold(self) -> None:
        self._write(P.FEED_HOLD)

    @requires_connection
    def resume(self) -> None:
        self._write(P.CYCLE_START)

    @requires_connection
    def soft_reset(self) -> LinearStatus:
        """Send 0x18 at once, then wait for the banner; ALARM:3 comes first if the axes were moving."""
        banners = self._banners_seen
        self._write(P.SOFT_RESET)
        with self._lock:
            deadline = self.clock.now_s() + self.reset_timeout_s
            while self._banners_seen == banners:
                if self._read_reply(deadline) is None:
                    self._state = "Unknown"
                    raise DeviceTimeoutError(self.name, f"no banner within {self.reset_timeout_s:g} s after a soft reset; "
                                             "check the cable and that the controller is powered")
            self.clock.sleep_s(0.01)   # the lines after the banner ([MSG:...]) follow at once
            return self._query_status()

    @requires_connection
    def unlock(self) -> None:
        with self._lock:
            self._refuse_if_reset_needed("unlock")
            self._command("$X", timeout_s=self.command_timeout_s, idempotent=True, what="unlock")
            self._query_status()

    def _send_move(self, targets: dict[int, float], feed_mm_min: float) -> None:
        with self._lock:
            self._refuse_if_reset_needed("move")
            line = P.move_line(targets, feed_mm_min)
            self._command(line, timeout_s=self.command_timeout_s, idempotent=True, what="move")
            self._state = "Run"

    # -- lines and replies -------------------------------------------------------------------

    def _refuse_if_reset_needed(self, what: str) -> None:
        if self._needs_reset:
            raise self._alarm_error(self._alarm, f"cannot {what}: the controller waits for soft_reset() after this alarm")

    def _command(self, line: str, *, timeout_s: float, idempotent: bool, what: str) -> list[P.Reply]:
        """Send one line and wait for its `ok`; retried (if idempotent) after a silent or garbled answer."""
        if "\r" in line or "\n" in line or any(ch in line for ch in "?!~\x18"):
            raise ValueError(f"line: must not contain line ends or realtime characters, got {line!r}")
        attempts = 1 + (self.retries if idempotent else 0)
        garbled = False
        for attempt in range(attempts):
            if attempt:
                self.clock.sleep_s(0.05)   # let a late answer arrive, and drain it, before sending again
            self._drain()
            garbage_before = self._garbage_seen
            self._write(line.encode("ascii") + P.LINE_END)
            deadline = self.clock.now_s() + timeout_s
            seen: list[P.Reply] = []
            while (reply := self._read_reply(deadline)) is not None:
                if reply.kind == "ok":
                    return seen
                if reply.kind == "error":
                    raise self._command_error(reply.code, line, what)
                if reply.kind == "alarm":
                    self.clock.sleep_s(0.02)
                    self._drain()   # the [MSG:...] lines that come with an alarm
                    raise self._alarm_error(reply.code, f"{what} ({line!r}) ended in ALARM:{reply.code}")
                seen.append(reply)
            garbled = garbled or self._garbage_seen > garbage_before
        self._state = "Unknown"
        if garbled:
            raise DeviceProtocolError(
                self.name, f"{what} ({line!r}): only unreadable bytes came back after {attempts} attempt(s); "
                "check the baud rate (115200) and the cable's shielding")
        raise DeviceTimeoutError(
            self.name, f"{what} ({line!r}): no answer within {timeout_s:g} s after {attempts} attempt(s); "
            "check the cable, the port and that the controller is powered")

    def _query_status(self) -> LinearStatus:
        garbled = False
        for attempt in range(1 + self.retries):
            self._drain()
            garbage_before = self._garbage_seen
            self._write(P.STATUS_QUERY)
            deadline = self.clock.now_s() + self.status_timeout_s
            while (reply := self._read_reply(deadline)) is not None:
                if reply.kind == "status":
                    assert self._last_status is not None
                    return self._last_status
            garbled = garbled or self._garbage_seen > garbage_before
        self._state = "Unknown"
        port = getattr(self._port, "name", None) or getattr(self._port, "port", "?")
        if garbled:
            raise DeviceProtocolError(self.name, f"status reports from {port} were unreadable {1 + self.retries} times; "
                                      "check the baud rate (115200) and the cable")
        raise DeviceTimeoutError(self.name, f"no status report from {port} within {self.status_timeout_s:g} s "
                                 f"({1 + self.retries} tries); check the port, the cable and that the controller is powered")

    def _note(self, reply: P.Reply) -> None:
        """Update the driver's picture of the machine from any line that arrived."""
        if reply.kind == "alarm":
            self._state, self._alarm = "Alarm", reply.code
            self._needs_reset = reply.code in P.CRITICAL_ALARMS
        elif reply.kind == "banner":
            self._banners_seen += 1
            self._needs_reset = False
            if self._state != "Alarm":
                self._state = "Unknown"   # a reset: the status query that follows says what it is now
        elif reply.kind == "message":
            self.messages.append(reply.text)
            if reply.text.startswith("MSG:Homing failed, axis "):
                self._homing_failed_axis = reply.text[-1]
            if "Reset to continue" in reply.text:
                self._needs_reset = True
            elif "to unlock" in reply.text:
                self._state = "Alarm"
                if self._alarm is None:
                    self._alarm = 11
        elif reply.kind == "status":
            report = reply.status
            assert report is not None
            self._state = report.state if report.state in ("Idle", "Run", "Hold", "Alarm", "Home") else "Unknown"
            if self._state != "Alarm":
                self._alarm, self._needs_reset = None, False
            self._last_status = LinearStatus(
                state=self._state, positions_mm=report.machine_mm, limit_pins=report.limit_pins,  # type: ignore[arg-type]
                home_pins=report.home_pins, feed_mm_min=report.feed_mm_min,  # type: ignore[arg-type]
                substate=report.substate, alarm_code=self.alarm_code, needs_reset=self._needs_reset)
        elif reply.kind == "garbage":
            self._garbage_seen += 1

    def _command_error(self, code: int | None, line: str, what: str) -> Exception:
        text = P.describe_error(code or 0)
        if code == 9:
            self._state = "Alarm"
            return self._alarm_error(self._alarm, f"{what} ({line!r}) refused: error:9, {text}")
        return LinearCommandError(self.name, f"{what} ({line!r}) refused: error:{code}, {text}", code=code or 0)

    def _homing_error(self, which: str, code: int | None) -> LinearAlarmError:
        # Our twin (and a grblHAL plugin may) names the failing axis: "[MSG:Homing failed, axis A]".
        letter = self._homing_failed_axis or ""
        where = f" on axis {AXIS_NAMES[P.AXIS_LETTERS.index(letter)]}" if letter and letter in P.AXIS_LETTERS else ""
        if which != "all axes" and where:
            where = ""   # a single-axis cycle already says which
        return self._alarm_error(code, f"homing {which} failed{where}")

    def _alarm_error(self, code: int | None, context: str) -> LinearAlarmError:
        if code is None:
            return LinearAlarmError(self.name, f"{context}: the controller is in alarm; home() or unlock()", code=None)
        text, check = P.describe_alarm(code)
        return LinearAlarmError(self.name, f"{context}: ALARM:{code}, {text}; {check}", code=code)

    # -- bytes -------------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        try:
            with self._write_lock:
                self._port.write(data)
        except (serial.SerialException, OSError) as error:
            self._state = "Unknown"
            raise LinkLostError(self.name, f"writing to the port failed ({error}); check the cable and reconnect") from error

    def _read_chunk(self, timeout_s: float) -> bytes:
        try:
            self._port.timeout = max(0.0, timeout_s)
            waiting = self._port.in_waiting
            if timeout_s <= 0 and not waiting:
                return b""
            return self._port.read(max(1, waiting))
        except (serial.SerialException, OSError) as error:
            self._state = "Unknown"
            raise LinkLostError(self.name, f"reading from the port failed ({error}); check the cable and reconnect") from error

    def _pop_line(self) -> bytes | None:
        while True:
            ends = [i for i in (self._buffer.find(b"\n"), self._buffer.find(b"\r")) if i >= 0]
            if not ends:
                return None
            end = min(ends)
            line = bytes(self._buffer[:end])
            del self._buffer[:end + 1]
            if line.strip():
                return line

    def _read_reply(self, deadline: float) -> P.Reply | None:
        """The next non-empty line (noted), or None at the deadline."""
        while True:
            line = self._pop_line()
            if line is not None:
                reply = P.classify_reply(line)
                self._note(reply)
                return reply
            remaining = deadline - self.clock.now_s()
            if remaining <= 0:
                return None
            self._buffer += self._read_chunk(remaining)

    def _settle(self, duration_s: float = 0.05) -> None:
        """Note the lines that arrive within a short while (those that trail an event)."""
        deadline = self.clock.now_s() + duration_s
        while self._read_reply(deadline) is not None:
            pass

    def _drain(self) -> None:
        """Note every complete line already received, without waiting."""
        self._buffer += self._read_chunk(0.0)
        while (line := self._pop_line()) is not None:
            self._note(P.classify_reply(line))


@register_device("linear", "grbl")
@dataclass(frozen=True)
class GrblLinearConfig:
    """`[devices.linear] type = "grbl"`: a grblHAL controller (or its twin) at `port`.

    port: anything `serial.serial_for_url` opens: "/dev/ttyUSB0", "socket://127.0.0.1:5002", a pty path.
    """

    port: str
    baudrate: int = 115200
    name: str = "linear"
    travel_min_mm: float = 0.0
    travel_max_mm: float = 160.0
    max_feed_mm_min: float = 3000.0
    command_timeout_s: float = 1.0
    status_timeout_s: float = 0.5
    home_timeout_s: float = 60.0
    retries: int = 2

    def build(self, *, clock: Clock | None = None, open_port: bool = True) -> GrblLinearAxes:
        """open_port=False: the port is opened by connect() (the console starts with a device unplugged)."""
        try:
            port = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.status_timeout_s,
                                         do_not_open=not open_port)
        except (serial.SerialException, OSError, ValueError) as error:
            raise LinkLostError(self.name, f"cannot open port {self.port!r}: {error}; check devices.linear.port") from error
        return GrblLinearAxes(port, name=self.name, travel_min_mm=self.travel_min_mm, travel_max_mm=self.travel_max_mm,
                              max_feed_mm_min=self.max_feed_mm_min, command_timeout_s=self.command_timeout_s,
                              status_timeout_s=self.status_timeout_s, home_timeout_s=self.home_timeout_s,
                              retries=self.retries, clock=clock)

