"""`RobotLineDriver`: the Nachi arm and its I/O board over the line protocol (docs/protocols/robot.md).

Threading design: one reader thread owns the port's input. It splits lines, routes
`EVT DONE/ERR` events to the move table (waking `wait_done`), and hands every other line
to the oldest pending request that accepts it. Requests are pipelined, not serialised:
a caller appends its pending slot to a FIFO and writes its line under a short write lock,
then waits on its own slot. So `stop()` (the executor's E-stop path, from any thread) is
never queued behind a pending request or a blocked `wait_done`: its bytes go out at once.

Matching replies to requests: the controller answers in order, one reply per request. A
reply goes to the first pending request whose reply kind it fits (PONG ↔ PING, POSE ↔
GETPOSE, `OK <id>` ↔ that MOVEL, bare OK ↔ SETIO/STOP/RESET, ERR ↔ the oldest); requests
before it were evidently skipped (lost on the line) and fail at once. A garbled line fails
the oldest request. Failed or timed-out requests are retried up to `retries` times (every
request is idempotent; a retried MOVEL reuses its id and the controller acknowledges it
without moving twice), then raise a DeviceTimeoutError / DeviceProtocolError naming the
device and what to check. Lines no request wants (late replies after a timeout) are
counted in `stray_lines` and dropped.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable
from typing import Any
from dataclasses import dataclass, field

import numpy as np
import serial
from numpy.typing import NDArray

from core.frames import transform_from_xyz_rpy, xyz_rpy_from_transform
from core.workspace import Workspace
from drivers.clock import HOST_CLOCK, Clock
from drivers.digital_io import DEFAULT_INPUT_BITS, DEFAULT_OUTPUT_BITS, DigitalIO, IOChannels
from drivers.errors import ConfigError, DeviceNotConnectedError, DeviceProtocolError, DeviceTimeoutError
from drivers.registry import register_device
from drivers.robot import (
    PlatformEncoderReading,
    RobotArm,
    RobotBusyError,
    RobotFaultError,
    RobotMoveError,
    RobotTrackingError,
    RobotWorkspaceError,
    SpeedLimits,
    TrackingStatus,
)
from drivers.robot_line import protocol as p

READ_POLL_S = 0.02
# The reader's read returns at the port's timeout to look at its stop flag. An in-process twin's
# port (drivers/sim/inproc.py) wakes a blocked read the moment it is closed, so there the timeout
# can be long: on a virtual clock every empty return is a hand-over of the clock's token.
INPROC_READ_POLL_S = 0.5
MOVE_HISTORY = 256


@dataclass
class _Slot:
    """A request waiting for its reply."""

    accepts: Callable[[object], bool]
    done: Any  # the clock's event: set when the reply (or a failure) is in
    reply: object | None = None
    failure: str | None = None  # "garbled", "skipped" or "link"
    line: bytes = b""
    arrived_s: float = 0.0  # the driver's time source when the reply arrived


@dataclass
class _MoveRecord:
    status: str = "sent"  # sent → moving → done | error; "unknown" if its acceptance is unknown
    code: str | None = None


class RobotLineDriver(RobotArm, DigitalIO):
    """The arm (RobotArm) and the controller's I/O board (DigitalIO) on one opened port."""

    def __init__(self, port: serial.SerialBase, *, name: str = "robot",
                 workspace: Workspace | None = None, speeds: SpeedLimits | None = None,
                 channels: IOChannels | None = None, timeout_s: float = 0.5, retries: int = 2,
                 heartbeat_s: float = 0.5, clock: Clock | None = None) -> None:
        RobotArm.__init__(self, name, workspace=workspace or DEFAULT_WORKSPACE, speeds=speeds or SpeedLimits())
        DigitalIO.__init__(self, name, channels=channels or IOChannels())
        if not (timeout_s > 0 and heartbeat_s > 0 and retries >= 0):
            raise ValueError("timeout_s and heartbeat_s must be > 0, retries >= 0")
        self.port = port
        self.clock = clock or HOST_CLOCK  # every wait and deadline below is in this clock's seconds
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.heartbeat_s = float(heartbeat_s)
        self._write_lock = self.clock.lock()
        self._fifo_lock = threading.Lock()
        self._fifo: collections.deque[_Slot] = collections.deque()
        self._moves: collections.OrderedDict[int, _MoveRecord] = collections.OrderedDict()
        self._moves_cond = self.clock.condition()
        self._active_move: int | None = None
        self._next_id = 1
        self._id_lock = threading.Lock()
        self._reader: Any = None
        self._reader_stop = threading.Event()
        self._link_error: str | None = None
        self._last_rx = 0.0
        self.stray_lines = 0
        self.last_stop_written_perf_s = 0.0  # perf_counter() right after STOP's bytes were written
        # Stamps reply arrivals (start_tracking's return value), in the clock's time.
        self.time_source: Callable[[], float] = self.clock.now_s
        self.tracking_poll_s = 0.005

    # -- lifecycle ------------------------------------------------------------------------

    def _connect(self) -> None:
        if not self.port.is_open:
            self.port.open()
        try:
            in_process = str(getattr(self.port, "portstr", "") or "").startswith("inproc://")
            self.port.timeout = INPROC_READ_POLL_S if in_process else READ_POLL_S
            self.port.reset_input_buffer()
            self._link_error = None
            self._reader_stop.clear()
            self._reader = self.clock.start_thread(self._read_loop, name=f"{self.name}-reader")
            self._connected = True  # requests below need it; Device.connect sets it again
            self.refresh_status()
        except BaseException:
            self._connected = False
            self._stop_reader()
            with contextlib.suppress(serial.SerialException, OSError):
                self.port.close()  # a failed hello leaves no open port behind; connect() opens it again
            raise

    def _disconnect(self) -> None:
        self._stop_reader()
        self.port.close()

    def close(self) -> None:
        """Disconnect, and close the port even if connect() never succeeded (the port comes opened, e.g.
        from RobotLineConfig.build). connect() opens it again."""
        try:
            self.disconnect()
        finally:
            self.port.close()

    def _stop_reader(self) -> None:
        self._reader_stop.set()
        if self._reader is not None:
            self._reader.join(1.0)
            self._reader = None
        self._fail_all("link")

    # -- RobotArm -------------------------------------------------------------------------

    def ping(self) -> float:
        self._require_connection("ping")
        started = self.clock.now_s()
        self._request(p.Ping(), lambda r: isinstance(r, p.Pong), what="PING")
        return self.clock.now_s() - started

    def pose(self) -> NDArray[np.float64]:
        self._require_connection("pose")
        reply = self._request(p.GetPose(), lambda r: isinstance(r, p.PoseReply), what="GETPOSE")
        assert isinstance(reply, p.PoseReply)
        return transform_from_xyz_rpy(reply.xyz_mm, np.radians(reply.rpy_deg))

    def stop(self) -> None:
        """Decelerate and hold. Safe from any thread; never waits behind other requests."""
        self._require_connection("stop")
        self._request(p.Stop(), _bare_ok, what="STOP", is_stop=True)

    def reset(self) -> None:
        self._require_connection("reset")
        self._request(p.Reset(), _bare_ok, what="RESET")

    @property
    def is_moving(self) -> bool:
        with self._moves_cond:
            return self._active_move is not None

    def wait_idle(self, timeout_s: float) -> bool:
        # The reader thread clears the active move and notifies on EVT DONE/ERR (and on a lost link).
        deadline = self.clock.now_s() + max(0.0, float(timeout_s))
        with self._moves_cond:
            while self._active_move is not None:
                remaining = deadline - self.clock.now_s()
                if remaining <= 0:
                    return False
                self._moves_cond.wait(remaining)
            return True

    # -- tracking -------------------------------------------------------------------------

    def start_tracking(self, centre_xy_mm, *, wait_synced: bool = True, timeout_s: float = 2.0) -> float:
        """TRACK ON: follow the platform about (cx, cy) mm; returns the host time the OK arrived.

        Raises ValueError (nothing sent) for a centre that is not 2 finite numbers, RobotBusyError
        while a move is in progress, RobotTrackingError if the controller has no platform encoder
        (or tracking ended while synchronising), RobotFaultError in a fault / E-stop state, and
        DeviceTimeoutError if `wait_synced` and the controller is not ON within timeout_s.
        """
        centre = np.asarray(centre_xy_mm, dtype=float).reshape(-1) if _is_numeric(centre_xy_mm) else None
        if centre is None or centre.shape != (2,) or not np.all(np.isfinite(centre)):
            raise ValueError(f"{self.name}: centre_xy_mm must be 2 finite numbers (cx, cy) in mm, robot frame; "
                             f"got {centre_xy_mm!r}")
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"{self.name}: timeout_s must be a finite number > 0, got {timeout_s!r}")
        self._require_connection("start_tracking")
        with self._moves_cond:
            if self._active_move is not None:
                raise RobotBusyError(self.name, f"move {self._active_move} has not finished; tracking starts at rest")
        _, slot = self._request(p.TrackOn((float(centre[0]), float(centre[1]))), _bare_ok, what="TRACK ON",
                                with_slot=True)
        if wait_synced:
            self._wait_tracking(lambda reply: reply.tracking == "ON", "tracking ON (synchronised)", timeout_s,
                                fail_when_off=True)
        return slot.arrived_s

    def stop_tracking(self, *, wait: bool = True, timeout_s: float = 2.0) -> None:
        """TRACK OFF: stop following; with `wait`, return once the arm is at rest in the robot frame."""
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"{self.name}: timeout_s must be a finite number > 0, got {timeout_s!r}")
        self._require_connection("stop_tracking")
        with self._moves_cond:
            if self._active_move is not None:
                raise RobotBusyError(self.name, f"move {self._active_move} is in progress; wait_done() or stop() it "
                                                "before stop_tracking()")
        self._request(p.TrackOff(), _bare_ok, what="TRACK OFF")
        if wait:
            self._wait_tracking(lambda reply: reply.tracking == "OFF" and reply.state != "MOVING",
                                "tracking OFF with the arm at rest", timeout_s)

    def tracking_state(self) -> tuple[str, float]:
        status = self.tracking_status()
        return status.state, status.angle_rad

    def tracking_status(self) -> TrackingStatus:
        """One STATUS round trip: tracking state, θ − θ0, the encoder's θ and the reply's host time."""
        reply, arrived = self._status_with_time()
        return TrackingStatus(reply.tracking, math.radians(reply.track_angle_deg), math.radians(reply.encoder_deg),
                              arrived)

    def platform_encoder(self) -> PlatformEncoderReading:
        """One ENCODER round trip: the platform encoder's angle θ (rad), its rate dθ/dt (rad/s) and the
        reply's host time; RobotTrackingError when the controller has no platform encoder."""
        self._require_connection("platform_encoder")
        reply, slot = self._request(p.Encoder(), lambda r: isinstance(r, p.EncoderReply), what="ENCODER",
                                    with_slot=True)
        return PlatformEncoderReading(math.radians(reply.angle_deg), math.radians(reply.rate_deg_s), slot.arrived_s)

    def _wait_tracking(self, done: Callable[[p.StateReply], bool], what: str, timeout_s: float, *,
                       fail_when_off: bool = False) -> None:
        """Poll STATUS every tracking_poll_s until `done(reply)`; fail_when_off: tracking ending is an error."""
        deadline = self.clock.now_s() + timeout_s
        while True:
            reply = self._sync_status()
            if done(reply):
                return
            if fail_when_off and reply.tracking in ("OFF", "STOP"):
                if reply.state in ("FAULT", "ESTOP"):
                    raise RobotFaultError(self.name, f"tracking ended while synchronising: controller {reply.state} "
                                                     f"{reply.code or ''}; clear the cause, then reset()")
                raise RobotTrackingError(self.name, "tracking ended while synchronising (a STOP?); start it again")
            if self.clock.now_s() > deadline:
                raise DeviceTimeoutError(self.name, f"no {what} within {timeout_s:.2f} s (controller: {reply.state}, "
                                                    f"tracking {reply.tracking})")
            self.clock.sleep_s(self.tracking_poll_s)

    def _status_with_time(self) -> tuple[p.StateReply, float]:
        reply, slot = self._sync_status(with_slot=True)
        return reply, slot.arrived_s

    def refresh_status(self) -> str:
        """Ask the controller its state (STATUS) and make the driver's idea of it true again.

        Returns IDLE, MOVING, FAULT or ESTOP. New move ids continue after the controller's last.
        """
        return self._sync_status().state

    def _sync_status(self, *, with_slot: bool = False):
        self._require_connection("refresh_status")
        reply, slot = self._request(p.Status(), lambda r: isinstance(r, p.StateReply), what="STATUS", with_slot=True)
        assert isinstance(reply, p.StateReply)
        with self._id_lock:
            self._next_id = max(self._next_id, reply.last_move_id + 1)
        with self._moves_cond:
            last = reply.last_move_id
            pending = self._moves.get(self._active_move) if self._active_move is not None else None
            if self._active_move is not None and self._active_move > last and pending is not None \
                    and pending.status == "sent":
                pass  # a MOVEL still in flight, sent after the controller answered this STATUS: it says nothing of it
            elif reply.state == "MOVING":
                record = self._moves.get(last)
                # MOVING with no move (id 0), the last move finished, or (tracking STOP) a move this
                # driver never sent is the arm decelerating from the platform after tracking ended,
                # not a move: do not revive one.
                coasting = last == 0 or (record is not None and record.status in ("done", "error")) \
                    or (record is None and reply.tracking == "STOP")
                if not coasting:
                    record = self._moves.setdefault(last, _MoveRecord())
                    record.status = "moving"
                    self._active_move = last
            else:
                if self._active_move is not None:
                    record = self._moves.setdefault(self._active_move, _MoveRecord())
                    if record.status not in ("done", "error"):
                        # It ended while we could not hear the event: say so rather than guess DONE.
                        record.status, record.code = "error", "UNKNOWN"
                self._active_move = None
            self._moves_cond.notify_all()
        return (reply, slot) if with_slot else reply

    def _send_move(self, T_robot_flange: NDArray[np.float64], speed_mm_s: float) -> int:
        xyz, rpy_rad = xyz_rpy_from_transform(T_robot_flange)
        with self._moves_cond:  # check-and-claim atomically: two callers cannot both start a move
            if self._active_move is not None:
                raise RobotBusyError(self.name, f"move {self._active_move} has not finished; wait_done() or stop() "
                                                "it, or refresh_status() if the link was lost")
            with self._id_lock:
                move_id = self._next_id
                self._next_id += 1
            request = p.MoveL(move_id, tuple(xyz), tuple(np.degrees(rpy_rad)), float(speed_mm_s))  # type: ignore[arg-type]
            line = p.format_request(request)  # raises on anything non-finite: NaN never reaches the wire
            self._moves[move_id] = _MoveRecord()
            self._active_move = move_id
            while len(self._moves) > MOVE_HISTORY:
                self._moves.popitem(last=False)
        try:
            self._request(request, lambda r: isinstance(r, p.Ok) and r.move_id == move_id,
                          what=f"MOVEL {move_id}", line=line)
        except (DeviceTimeoutError, DeviceProtocolError) as error:
            self._settle_unknown_move(move_id, error)
            return move_id
        except BaseException:
            with self._moves_cond:
                self._moves.pop(move_id, None)
                if self._active_move == move_id:
                    self._active_move = None
            raise
        with self._moves_cond:
            record = self._moves.get(move_id)
            if record is not None and record.status == "sent":
                record.status = "moving"
        return move_id

    def _settle_unknown_move(self, move_id: int, error: Exception) -> None:
        """MOVEL's acknowledgement was lost: ask whether the controller took it; raise if not."""
        try:
            accepted = self._sync_status().last_move_id == move_id
        except (DeviceTimeoutError, DeviceProtocolError, DeviceNotConnectedError):
            with self._moves_cond:
                self._moves.setdefault(move_id, _MoveRecord()).status = "unknown"
            raise type(error)(self.name, f"{error.args[0].split(': ', 1)[-1]}; whether move {move_id} started is "
                                         "unknown — the arm may be moving: call stop(), then refresh_status()") from error
        if accepted:
            return
        with self._moves_cond:
            self._moves.pop(move_id, None)
            if self._active_move == move_id:
                self._active_move = None
        raise error

    def wait_done(self, move_id: int, timeout_s: float) -> None:
        """Block until move `move_id` ends. Returns on EVT DONE; RobotMoveError on EVT ERR.

        While waiting, a silent line is probed with PING every `heartbeat_s`, so a dead
        controller raises DeviceTimeoutError within about heartbeat_s + (retries+1)·timeout_s.
        """
        deadline = self.clock.now_s() + float(timeout_s)
        while True:
            with self._moves_cond:
                record = self._moves.get(move_id)
                if record is None:
                    raise ValueError(f"{self.name}: move id {move_id} is unknown to this driver")
                if record.status == "done":
                    return
                if record.status == "error":
                    raise RobotMoveError(self.name, move_id, record.code or "UNKNOWN", _move_error_text(move_id, record.code))
                if self._link_error is not None:
                    raise DeviceNotConnectedError(self.name, f"connection lost while move {move_id} was in progress "
                                                             f"({self._link_error}); the arm may still be moving")
                remaining = deadline - self.clock.now_s()
                if remaining <= 0:
                    raise DeviceTimeoutError(self.name, f"move {move_id} did not finish within {timeout_s:.1f} s; "
                                                        "the arm may still be moving: call stop()")
                self._moves_cond.wait(min(remaining, self.heartbeat_s))
            if self.clock.now_s() - self._last_rx > self.heartbeat_s:
                try:
                    self.ping()
                except DeviceTimeoutError as error:
                    raise DeviceTimeoutError(self.name, f"the controller stopped answering while move {move_id} was in "
                                                        "progress; the arm may still be moving — check the serial cable "
                                                        "and the AX controller, use the E-stop if needed") from error

    # -- DigitalIO ------------------------------------------------------------------------

    def set_output(self, name_or_index: str | int, value: bool) -> None:
        self._require_connection("set_output")
        bit = self.channels.output_bit(name_or_index)
        self._request(p.SetIO(bit, bool(value)), _bare_ok, what=f"SETIO {bit}")

    def io_state(self) -> tuple[dict[str, bool], dict[str, bool]]:
        """(outputs, inputs) in one GETIO round trip."""
        self._require_connection("io_state")
        reply = self._request(p.GetIO(), lambda r: isinstance(r, p.IOReply), what="GETIO")
        assert isinstance(reply, p.IOReply)
        return (self.channels.decode(self.channels.outputs, reply.outputs),
                self.channels.decode(self.channels.inputs, reply.inputs))

    def outputs(self) -> dict[str, bool]:
        return self.io_state()[0]

    def inputs(self) -> dict[str, bool]:
        return self.io_state()[1]

    # -- requests -------------------------------------------------------------------------

    def _require_connection(self, what: str) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(self.name, f"{what}() needs a connection; call connect() first")
        if self._link_error is not None:
            raise DeviceNotConnectedError(self.name, f"connection lost ({self._link_error}); check the cable and the "
                                                     "controller, then disconnect() and connect() again")

    def _request(self, request: p.Request, accepts: Callable[[object], bool], *, what: str,
                 line: bytes | None = None, is_stop: bool = False, with_slot: bool = False) -> object:
        line = line if line is not None else p.format_request(request)
        attempts = 1 + self.retries
        last_failure, last_line = "timeout", b""
        for _ in range(attempts):
            slot = _Slot(lambda r: isinstance(r, p.Err) or accepts(r), self.clock.event())
            self._write(line, slot, is_stop=is_stop)
            if not slot.done.wait(self.timeout_s):
                with self._fifo_lock:
                    if slot in self._fifo:
                        self._fifo.remove(slot)
                if not slot.done.is_set():
                    last_failure = "timeout"
                    continue
            if slot.reply is not None:
                if isinstance(slot.reply, p.Err):
                    raise self._refusal(what, slot.reply)
                return (slot.reply, slot) if with_slot else slot.reply
            if slot.failure == "link":
                raise DeviceNotConnectedError(self.name, f"connection lost during {what} ({self._link_error}); "
                                                         "check the cable and the controller")
            last_failure, last_line = slot.failure or "timeout", slot.line or last_line
        if last_failure == "garbled":
            raise DeviceProtocolError(self.name, f"garbled answer to {what} after {attempts} attempts (last "
                                                 f"{last_line[:40]!r}); check the baud rate, the cable and that the "
                                                 "controller runs the line-protocol program")
        raise DeviceTimeoutError(self.name, f"no answer to {what} after {attempts} attempts of {self.timeout_s:.2f} s; "
                                            f"check the serial cable, the port ({getattr(self.port, 'name', '?')}) and "
                                            "that the AX controller program is running")

    def _write(self, line: bytes, slot: _Slot, *, is_stop: bool) -> None:
        with self._write_lock:
            with self._fifo_lock:
                self._fifo.append(slot)
            try:
                self.port.write(line)
            except (serial.SerialException, OSError) as error:
                self._lose_link(f"write failed: {error}")
            if is_stop:
                self.last_stop_written_perf_s = time.perf_counter()  # wall time: the E-stop latency figure

    def _refusal(self, what: str, err: p.Err) -> Exception:
        text = f"controller refused {what}: {err.code} {err.text}"
        if err.code == p.ERR_WORKSPACE:
            return RobotWorkspaceError(self.name, f"{text} (the controller's limits are tighter than config's workspace)")
        if err.code == p.ERR_BUSY:
            return RobotBusyError(self.name, f"{text}; wait for the move or stop() it")
        if err.code in (p.ERR_FAULT, p.ERR_ESTOP):
            return RobotFaultError(self.name, f"{text}; clear the cause (release the E-stop), then reset()")
        if err.code == p.ERR_RANGE and (what.startswith("TRACK") or what == "ENCODER"):
            return RobotTrackingError(self.name, f"{text} (tracking needs the controller's platform encoder input)")
        return DeviceProtocolError(self.name, f"{text}; the driver and the controller program disagree on the protocol")

    # -- the reader thread ------------------------------------------------------------------

    def _read_loop(self) -> None:
        buffer = b""
        while not self._reader_stop.is_set():
            try:
                chunk = self.port.read(max(1, self.port.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as error:
                if not self._reader_stop.is_set():
                    self._lose_link(f"read failed: {error}")
                return
            if not chunk:
                continue
            self._last_rx = self.clock.now_s()
            buffer += chunk
            while True:
                cut = buffer.find(b"\n")
                if cut < 0:
                    break
                line, buffer = buffer[:cut].rstrip(b"\r"), buffer[cut + 1:]
                if line.strip():
                    self._on_line(line)
            if len(buffer) > p.MAX_LINE:  # noise without line ends
                self._on_line(buffer)
                buffer = b""

    def _on_line(self, line: bytes) -> None:
        try:
            message = p.parse_reply(line)
        except p.ProtocolSyntaxError:
            with self._fifo_lock:
                if not self._fifo:
                    self.stray_lines += 1
                    return
                slot = self._fifo.popleft()
            slot.failure, slot.line = "garbled", line
            slot.done.set()
            return
        if isinstance(message, (p.EvtDone, p.EvtErr)):
            self._on_event(message)
            return
        with self._fifo_lock:
            index = next((i for i, slot in enumerate(self._fifo) if slot.accepts(message)), None)
            if index is None:
                self.stray_lines += 1
                return
            skipped = [self._fifo.popleft() for _ in range(index)]
            slot = self._fifo.popleft()
        for lost in skipped:
            lost.failure = "skipped"
            lost.done.set()
        slot.reply = message
        slot.arrived_s = self.time_source()
        slot.done.set()

    def _on_event(self, event: p.EvtDone | p.EvtErr) -> None:
        with self._moves_cond:
            record = self._moves.setdefault(event.move_id, _MoveRecord())
            if isinstance(event, p.EvtDone):
                record.status, record.code = "done", None
            else:
                record.status, record.code = "error", event.code
            if self._active_move == event.move_id:
                self._active_move = None
            self._moves_cond.notify_all()

    def _lose_link(self, why: str) -> None:
        self._link_error = why
        self._fail_all("link")

    def _fail_all(self, failure: str) -> None:
        with self._fifo_lock:
            pending = list(self._fifo)
            self._fifo.clear()
        for slot in pending:
            slot.failure = failure
            slot.done.set()
        with self._moves_cond:
            self._moves_cond.notify_all()


def _is_numeric(value: object) -> bool:
    try:
        np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, (str, bytes))


def _bare_ok(reply: object) -> bool:
    return isinstance(reply, p.Ok) and reply.move_id is None


def _move_error_text(move_id: int, code: str | None) -> str:
    hints = {
        p.EVT_STOPPED: "stopped on request (stop())",
        p.EVT_ESTOP: "the E-stop tripped; release it, then reset()",
        p.EVT_FAULT: "the controller faulted; check the arm and its alarms, then reset()",
        "UNKNOWN": "it ended while the link was down; its end state is unknown — check the pose",
        p.EVT_WORKSPACE: "while tracking, the platform carried the arm out of the controller's workspace; reset()",
        p.EVT_ENCODER: "while tracking, the platform encoder jumped; check it, then reset()",
        "IO": "I/O board alarm: its field supply tripped (the pads and sensors are unpowered); check its fuse "
              "and wiring, then reset()",
        "LIMIT": "an axis ran onto its soft limit; check the path to the target, then reset()",
    }
    return f"move {move_id} aborted ({code}): {hints.get(code or '', 'controller fault; check its alarms, then reset()')}"


# The robot base stands on the floor (z = 0): keep the flange 100 mm above it; x ≥ 200 mm keeps it off the
# base column; 1900 mm is inside the SC35F's ~2000 mm reach (§2.1.2). Set these from the lab layout.
DEFAULT_WORKSPACE = Workspace(200.0, 1900.0, -1200.0, 1200.0, 100.0, 1500.0)


@register_device("robot", "line")
@dataclass(frozen=True)
class RobotLineConfig:
    """`[devices.robot] type = "line"`: the arm and its I/O board on one serial port."""

    port: str
    name: str = "robot"
    baudrate: int = 115200
    timeout_s: float = 0.5
    retries: int = 2
    heartbeat_s: float = 0.5
    x_min_mm: float = DEFAULT_WORKSPACE.x_min_mm
    x_max_mm: float = DEFAULT_WORKSPACE.x_max_mm
    y_min_mm: float = DEFAULT_WORKSPACE.y_min_mm
    y_max_mm: float = DEFAULT_WORKSPACE.y_max_mm
    z_min_mm: float = DEFAULT_WORKSPACE.z_min_mm
    z_max_mm: float = DEFAULT_WORKSPACE.z_max_mm
    fast_speed_mm_s: float = 500.0
    slow_speed_mm_s: float = 100.0
    max_speed_mm_s: float = 1000.0
    outputs: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_OUTPUT_BITS))
    inputs: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_INPUT_BITS))

    def __post_init__(self) -> None:
        for key in ("timeout_s", "heartbeat_s"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{key} = {value!r} must be a number > 0")
        if self.retries < 0 or self.baudrate <= 0:
            raise ConfigError(f"retries = {self.retries} must be >= 0 and baudrate = {self.baudrate} > 0")
        for key, build in (("workspace (x/y/z_min/max_mm)", self.workspace), ("speeds (*_speed_mm_s)", self.speed_limits),
                           ("outputs / inputs", self.channels)):
            try:
                build()
            except (ValueError, TypeError, AttributeError) as error:
                raise ConfigError(f"{key}: {error}") from error

    def workspace(self) -> Workspace:
        return Workspace(float(self.x_min_mm), float(self.x_max_mm), float(self.y_min_mm), float(self.y_max_mm),
                         float(self.z_min_mm), float(self.z_max_mm))

    def speed_limits(self) -> SpeedLimits:
        return SpeedLimits(float(self.fast_speed_mm_s), float(self.slow_speed_mm_s), float(self.max_speed_mm_s))

    def channels(self) -> IOChannels:
        return IOChannels(outputs=dict(self.outputs), inputs=dict(self.inputs))

    def build(self, *, clock: Clock | None = None, open_port: bool = True) -> RobotLineDriver:
        """open_port=False: the port is opened by connect() (the console starts with a device unplugged)."""
        port = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=READ_POLL_S, do_not_open=not open_port)
        return RobotLineDriver(port, name=self.name, workspace=self.workspace(), speeds=self.speed_limits(),
                               channels=self.channels(), timeout_s=self.timeout_s, retries=self.retries,
                               heartbeat_s=self.heartbeat_s, clock=clock)
