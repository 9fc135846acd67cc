"""The AX controller program's twin: speaks docs/protocols/robot.md over RobotPhysics.

It is what the controller-side program does on the real AX controller (thesis §2.2.3.3:
wait for a request, read the pose, move, report), served on a pty or a socket by
`drivers.sim.transport.TwinEndpoint`, so the real driver runs unchanged against it.

Behaviour (the contract, as documented):
- one reply per request line, in order; `EVT DONE/ERR <id>` when a move has come to rest;
- one move at a time (ERR BUSY); MOVEL with the id of the last accepted move is answered
  `OK <id>` again without moving (so a driver may retry a MOVEL whose OK it lost);
- the E-stop input trips a hard stop (EVT ERR <id> ESTOP) and latches the ESTOP state
  until the input is released and RESET arrives; a fault (injected) does the same as FAULT;
- TRACK ON/OFF (circular tracking of the platform, RobotPhysics): while tracking, MOVEL
  targets and GETPOSE are in frame C; the tracked pose leaving the workspace (or the encoder
  jumping) faults the controller (WORKSPACE / ENCODER), checked on every request and poll in
  clock time, so it fires with no request arriving; STOP, E-stop and faults end tracking.

Fault injection, on command (tests) or at random (`random_fault_rate`, seeded):
`inject_no_answer(n)` swallows the next n requests (not executed), `inject_garbage(n)`
replaces the next n replies with line noise, `inject_drop()` goes silent (cable pulled
mid-move: the arm keeps moving, replies and events are lost) until `restore_link()`,
`inject_fault(code)` faults the controller, `inject_workspace_violation(n)` refuses the next
n MOVELs with ERR WORKSPACE whatever the target. `inject_drop(at_request="SETIO")` pulls the cable
as the next request with that verb is sent (the request is lost with the rest of the line).

The digital I/O board sits on the controller (thesis §2.1.4): `inject_io_fault(kind, count)` hits
only the I/O requests (GETIO, SETIO): "no_answer" (the board does not answer, the controller program
waits on it and the request gets no reply; count None: until `clear_io_faults()`), "garbage" (the
reply is line noise), "alarm" (the board's alarm: its 24 V field supply tripped; the controller faults
with code IO — hard stop, `EVT ERR <id> IO` — and every I/O request is refused `ERR FAULT` naming the
board until a RESET re-initialises it).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from core.frames import transform_from_xyz_rpy, xyz_rpy_from_transform
from drivers.digital_io import DEFAULT_INPUT_BITS, DEFAULT_OUTPUT_BITS
from drivers.robot_line import protocol as p
from drivers.sim.clock import RealTimeClock, SimClock
from drivers.sim.request_log import RequestLog
from drivers.sim.robot_physics import RobotPhysics, TrackingRefused, WorkspaceViolation

GARBAGE = b"\x15\xfe#@\x00~\x7f%&\xff"


EVENT_POLL_S = 0.005  # clock s: how often the controller program's own checks run while it tracks
IO_FAULT_KINDS = ("no_answer", "garbage", "alarm")
IO_VERBS = (b"GETIO", b"SETIO")
IO_FAULT_CODE = "IO"    # the controller's fault code for an I/O board alarm (a drive-specific code, robot.md)
IO_ALARM_TEXT = "I/O board alarm: the 24 V field supply of the I/O board tripped; check its fuse and wiring, then RESET"


class RobotTwin:
    """TwinProtocol for the robot line protocol over a RobotPhysics and a SimClock."""

    def __init__(self, physics: RobotPhysics, clock: SimClock, *,
                 output_bits: dict[str, int] | None = None, input_bits: dict[str, int] | None = None,
                 random_fault_rate: float = 0.0, seed: int = 0) -> None:
        self.physics = physics
        self.clock = clock
        self.output_bits = dict(output_bits or DEFAULT_OUTPUT_BITS)
        self.input_bits = dict(input_bits or DEFAULT_INPUT_BITS)
        self.random_fault_rate = float(random_fault_rate)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._buffer = b""
        self._active_id: int | None = None   # the move in progress (or braking), if any
        self._abort_code: str | None = None  # why the active move is ending early
        self._last_id = 0                    # the last accepted move id
        self._fault: str | None = None       # FAULT code or "ESTOP" while latched
        self._estop_was_active = False
        self._track_centre: tuple[float, float] | None = None
        # fault injection
        self._no_answer = 0
        self._garbage = 0
        self._workspace_refusals = 0
        self._silent = False
        self._drop_at: bytes | None = None   # go silent when a request with this verb is sent
        self._io_no_answer = 0.0
        self._io_garbage = 0
        self._io_alarm = False
        # for benchmarks and tests: (perf_counter, line) of each request line received (the newest 20000;
        # len() counts all of them: request_log.py)
        self.received: RequestLog[tuple[float, bytes]] = RequestLog()

    # -- fault injection ------------------------------------------------------------------

    def inject_no_answer(self, count: int | None = 1) -> None:
        """Swallow the next `count` requests (None: every one until `clear_faults()`: the program hung)."""
        with self._lock:
            self._no_answer = math.inf if count is None else self._no_answer + count

    def clear_faults(self) -> None:
        """The link and the program healthy again: no swallowed, garbled or refused requests, the line back
        (a latched controller fault or I/O alarm still needs RESET)."""
        with self._lock:
            self._no_answer, self._garbage, self._workspace_refusals = 0, 0, 0
            self._io_no_answer, self._io_garbage = 0.0, 0
            self._silent, self._drop_at, self._buffer = False, None, b""

    def inject_garbage(self, count: int = 1) -> None:
        with self._lock:
            self._garbage += count

    def inject_workspace_violation(self, count: int = 1) -> None:
        with self._lock:
            self._workspace_refusals += count

    def inject_drop(self, *, at_request: str | None = None) -> None:
        """The cable pulled now, or (`at_request`, a verb such as "SETIO") as the next such request is sent:
        that request and everything after it are lost; the arm finishes the move it has."""
        with self._lock:
            if at_request is None:
                self._silent = True
            else:
                self._drop_at = at_request.strip().upper().encode()

    def restore_link(self) -> None:
        with self._lock:
            self._silent = False
            self._drop_at = None
            self._buffer = b""

    def inject_io_fault(self, kind: str, count: int | None = 1) -> None:
        """A fault of the I/O board, on the I/O requests only (module docstring)."""
        if kind not in IO_FAULT_KINDS:
            raise ValueError(f"kind: expected one of {IO_FAULT_KINDS}, got {kind!r}")
        if count is not None and count < 1:
            raise ValueError(f"count: expected at least 1 request (or None: until cleared), got {count!r}")
        with self._lock:
            if kind == "no_answer":
                self._io_no_answer = math.inf if count is None else float(count)
            elif kind == "garbage":
                self._io_garbage = 10**9 if count is None else int(count)
            else:
                self._io_alarm = True
                self._enter_fault(IO_FAULT_CODE, self.physics.params.estop_deceleration_mm_s2)

    def clear_io_faults(self) -> None:
        """The board answers again (an alarm stays latched until RESET)."""
        with self._lock:
            self._io_no_answer, self._io_garbage = 0.0, 0

    def inject_fault(self, code: str = p.EVT_FAULT) -> None:
        """A drive fault: hard stop, the move ends EVT ERR <id> <code>, MOVEL refused until RESET."""
        with self._lock:
            self._enter_fault(code, self.physics.params.estop_deceleration_mm_s2)

    # -- TwinProtocol -----------------------------------------------------------------------

    def data_received(self, data: bytes) -> bytes:
        with self._lock:
            self._check_inputs()
            self._check_tracking()
            if self._silent:
                return b""
            self._buffer += data
            out = []
            while True:
                cut = self._buffer.find(b"\n")
                if cut < 0:
                    if len(self._buffer) > p.MAX_LINE:
                        self._buffer = b""
                        out.append(p.format_reply(p.Err(p.ERR_SYNTAX, f"line longer than {p.MAX_LINE} bytes")))
                    break
                line, self._buffer = self._buffer[:cut].rstrip(b"\r"), self._buffer[cut + 1:]
                if not line.strip():
                    continue
                if self._drop_at is not None and line.split(maxsplit=1)[0].upper() == self._drop_at:
                    self._silent, self._drop_at, self._buffer = True, None, b""  # pulled as it was sent
                    break
                self.received.append((time.perf_counter(), line))  # wall time: a log for latency tests
                out.append(self._answer(line))
            return b"".join(out)

    def poll(self) -> bytes:
        with self._lock:
            self._check_inputs()
            self._check_tracking()
            if self._active_id is None or self.physics.is_moving(self.clock.now_s()):
                return b""
            move_id, code = self._active_id, self._abort_code
            self._active_id = self._abort_code = None
            if self._silent:
                return b""  # the event is lost on a dead line
            event = p.EvtDone(move_id) if code is None else p.EvtErr(move_id, code)
            return p.format_reply(event)

    def move_in_progress(self) -> bool:
        """The controller program still counts a move as running (STATUS says MOVING): it clears that at its
        first poll after the arm comes to rest, heard or not (for tests and diagnosis)."""
        with self._lock:
            return self._active_id is not None

    def next_event_s(self) -> float | None:
        """When poll() may next have something to say (for an in-process link that waits instead of polling):
        the active move's end when the arm moves in the robot frame; soon (the pty loop's period) while it
        tracks the platform (a workspace fault can come at any instant); None when no move is active."""
        with self._lock:
            if self._active_id is None:
                return None
            now = self.clock.now_s()
            if self.physics.tracking_state(now) != "OFF":
                return now + EVENT_POLL_S
            end = self.physics.move_end_s()
            return now + EVENT_POLL_S if end is None else max(end, now)

    def connection_lost(self) -> None:
        with self._lock:
            self._buffer = b""  # the program keeps running; the arm finishes its move

    # -- the controller program -------------------------------------------------------------

    def _answer(self, line: bytes) -> bytes:
        if self._no_answer > 0:
            self._no_answer -= 1
            return b""
        if line[:5].upper() in IO_VERBS:
            io_reply = self._io_fault()
            if io_reply is not None:
                return io_reply
        roll = self._rng.random() if self.random_fault_rate > 0 else 1.0
        if roll < self.random_fault_rate / 2:
            return b""
        try:
            reply = p.format_reply(self._execute(p.parse_request(line)))
        except p.ProtocolSyntaxError as error:
            reply = p.format_reply(p.Err(error.code, error.text))
        if self._garbage > 0 or roll < self.random_fault_rate:
            self._garbage = max(0, self._garbage - 1)
            return GARBAGE + bytes(self._rng.integers(33, 126, 6).astype(np.uint8)) + p.EOL
        return reply

    def _io_fault(self) -> bytes | None:
        """What an I/O request gets from a faulty board instead of its answer (None: no fault)."""
        if self._io_no_answer > 0:
            self._io_no_answer -= 1
            return b""
        if self._io_alarm:
            return p.format_reply(p.Err(p.ERR_FAULT, IO_ALARM_TEXT))
        if self._io_garbage > 0:
            self._io_garbage -= 1
            return GARBAGE + bytes(self._rng.integers(33, 126, 6).astype(np.uint8)) + p.EOL
        return None

    def _execute(self, request: p.Request) -> p.Reply:
        now = self.clock.now_s()
        if isinstance(request, p.Ping):
            return p.Pong()
        if isinstance(request, p.GetPose):
            xyz, rpy = xyz_rpy_from_transform(self.physics.commanded_pose(now))
            return p.PoseReply(tuple(xyz), tuple(np.degrees(rpy)))  # type: ignore[arg-type]
        if isinstance(request, p.GetIO):
            return p.IOReply(self._mask(self.physics.outputs, self.output_bits),
                             self._mask(self.physics.inputs, self.input_bits))
        if isinstance(request, p.SetIO):
            names = [name for name, bit in self.output_bits.items() if bit == request.bit]
            if not names:
                return p.Err(p.ERR_RANGE, f"output bit {request.bit} is not wired")
            self.physics.set_output(names[0], request.value)
            return p.Ok()
        if isinstance(request, p.Stop):
            if self._active_id is not None and self.physics.is_moving(now):
                self._abort_code = self._abort_code or p.EVT_STOPPED
            # while tracking the arm keeps following the platform (holds still relative to the cow);
            # the E-stop input and faults end tracking (_enter_fault)
            self.physics.stop(now, end_tracking=False)
            return p.Ok()
        if isinstance(request, p.Reset):
            if self.physics.inputs.get("estop"):
                return p.Err(p.ERR_ESTOP, "E-stop input is active; release it before RESET")
            if self._active_id is not None:
                return p.Err(p.ERR_BUSY, f"move {self._active_id} is still decelerating")
            if self.physics.is_moving(now):
                return p.Err(p.ERR_BUSY, "the arm is still decelerating from the platform")
            self._fault = None
            self._io_alarm = False  # RESET re-initialises the I/O board
            return p.Ok()
        if isinstance(request, p.Status):
            if self._fault is not None:
                state = "ESTOP" if self._fault == p.EVT_ESTOP else "FAULT"
            else:
                state = "MOVING" if self._active_id is not None or self.physics.is_moving(now) else "IDLE"
            tracking = self.physics.tracking_state(now)
            if tracking == "OFF":
                return p.StateReply(state, self._last_id, self._fault)
            encoder = self.physics.encoder_angle_rad(now) or 0.0
            return p.StateReply(state, self._last_id, self._fault, tracking,
                                float(np.degrees(self.physics.platform_angle_rad(now))), float(np.degrees(encoder)))
        if isinstance(request, p.Encoder):
            reading = self.physics.encoder_reading(now)
            if reading is None:
                return p.Err(p.ERR_RANGE, "no platform encoder")
            return p.EncoderReply(float(np.degrees(reading[0])), float(np.degrees(reading[1])))
        if isinstance(request, p.MoveL):
            return self._move(request, now)
        if isinstance(request, p.TrackOn):
            return self._track_on(request, now)
        if isinstance(request, p.TrackOff):
            if self._active_id is not None:
                return p.Err(p.ERR_BUSY, f"move {self._active_id} in progress; wait for it or STOP")
            self.physics.stop_tracking(now)
            return p.Ok()
        raise AssertionError(f"unhandled request {request!r}")  # pragma: no cover

    def _not_ready(self) -> p.Err | None:
        """Why a MOVEL / TRACK ON cannot start now (E-stop, fault, a move in progress), or None."""
        if self._fault == p.EVT_ESTOP or self.physics.inputs.get("estop"):
            return p.Err(p.ERR_ESTOP, "E-stop active or latched; release it and RESET")
        if self._fault is not None:
            return p.Err(p.ERR_FAULT, f"controller fault {self._fault}; RESET")
        if self._active_id is not None:
            return p.Err(p.ERR_BUSY, f"move {self._active_id} in progress")
        return None

    def _move(self, request: p.MoveL, now: float) -> p.Reply:
        if request.move_id == self._last_id:
            return p.Ok(request.move_id)  # a retried MOVEL: already accepted, do not move again
        refusal = self._not_ready()
        if refusal is not None:
            return refusal
        tracking = self.physics.tracking_state(now)
        if tracking == "SYNC":
            return p.Err(p.ERR_BUSY, "tracking is synchronising with the platform; wait for STATUS ... ON")
        if self.physics.is_moving(now):
            return p.Err(p.ERR_BUSY, "the arm is decelerating from the platform")
        if self._workspace_refusals > 0:
            self._workspace_refusals -= 1
            return p.Err(p.ERR_WORKSPACE, "target outside the controller's workspace (injected)")
        T = transform_from_xyz_rpy(request.xyz_mm, np.radians(request.rpy_deg))
        try:
            self.physics.start_move(now, T, request.speed)
        except WorkspaceViolation as error:
            return p.Err(p.ERR_WORKSPACE, f"target outside the controller's workspace: {error}")
        self._last_id = request.move_id
        self._active_id = request.move_id
        self._abort_code = None
        return p.Ok(request.move_id)

    def _track_on(self, request: p.TrackOn, now: float) -> p.Reply:
        centre = request.centre_xy_mm
        tracking = self.physics.tracking_state(now)
        if tracking in ("SYNC", "ON"):
            if self._track_centre is not None and max(abs(a - b) for a, b in zip(centre, self._track_centre)) < 5e-4:
                return p.Ok()  # a resent TRACK ON (its OK was lost): already tracking about this centre
            return p.Err(p.ERR_BUSY, "already tracking about another centre; TRACK OFF first")
        refusal = self._not_ready()
        if refusal is not None:
            return refusal
        if self.physics.is_moving(now):
            return p.Err(p.ERR_BUSY, "the arm is still decelerating")
        if not self.physics.has_platform_encoder:
            return p.Err(p.ERR_RANGE, "no platform encoder")
        try:
            self.physics.start_tracking(now, centre)
        except TrackingRefused as error:
            return p.Err(p.ERR_RANGE, f"tracking refused: {error}")
        self._track_centre = (float(centre[0]), float(centre[1]))
        return p.Ok()

    def _check_tracking(self) -> None:
        """The tracked pose is checked in clock time (RobotPhysics); a violation faults the controller."""
        fault = self.physics.take_tracking_fault(self.clock.now_s())
        if fault is None:
            return
        _, code, _ = fault
        if self._fault is None:
            self._fault = code
        if self._active_id is not None:
            self._abort_code = self._abort_code or code

    def _check_inputs(self) -> None:
        """The program watches the E-stop input: a rising edge trips a hard stop and latches."""
        active = bool(self.physics.inputs.get("estop"))
        if active and not self._estop_was_active:
            self._enter_fault(p.EVT_ESTOP, self.physics.params.estop_deceleration_mm_s2)
        self._estop_was_active = active

    def _enter_fault(self, code: str, deceleration_mm_s2: float) -> None:
        now = self.clock.now_s()
        self._fault = code
        if self._active_id is not None and self.physics.is_moving(now):
            self._abort_code = code
        # Also ends tracking: the controller can only stop the arm (the parlour's E-stop stops the platform).
        self.physics.stop(now, deceleration_mm_s2=deceleration_mm_s2)

    @staticmethod
    def _mask(state: dict[str, bool], bits: dict[str, int]) -> int:
        return sum(1 << bits[name] for name, on in state.items() if on and name in bits)


def make_standalone_twin(seed: int, clock: SimClock | None = None) -> RobotTwin:
    """A twin with the default physics at the default home pose (for `mothership twin robot`)."""
    return RobotTwin(RobotPhysics(seed=seed), clock if clock is not None else RealTimeClock(1.0), seed=seed)


