"""A wire-level twin of one Maxon EPOS 24/1 on RS-232, for `TwinEndpoint` (pty or socket).

It speaks MAXON_RS232 byte for byte (handshakes, CRC, 'F' on a bad CRC), keeps an object
dictionary, runs the CiA 402 state machine, profile position mode and homing (methods 23/27
against the home sensor), and moves a `ServoAxisPhysics` on a `SimClock`. Faults can be
injected on command (`inject`, `drive_fault`, `hit_limit_switch`) or at random (`random_faults`);
a dropped link comes back with `restore_link()` (the drive kept running meanwhile).

Wire timing (handshakes, the frame timeout that resynchronises after a broken exchange)
runs on the wall clock; motion runs on the simulated clock.
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Callable, Iterable

import numpy as np

from drivers.epos import objects as od
from drivers.epos.frames import (
    NOT_READY,
    OPCODE_READ_OBJECT,
    READY,
    REQUEST_OPCODES,
    Frame,
    FrameError,
    ObjectRequest,
    answer_frame,
    as_signed32,
    body_length,
    decode_frame,
    parse_request,
)
from drivers.servo import ServoState
from drivers.sim.clock import SimClock
from drivers.sim.servo_physics import ServoAxisPhysics


class EposFault(enum.Enum):
    """Faults of the link, injected on the next request(s)."""

    NO_ANSWER = "no answer"  # silent after the opcode: the host times out
    NOT_READY = "not ready"  # 'F' to the opcode
    REJECT_FRAME = "reject frame"  # 'F' after the frame, as if its CRC were bad
    BAD_CRC = "bad crc"  # the answer goes out with a corrupted CRC
    GARBAGE = "garbage"  # random bytes instead of the acknowledgement and answer
    DROP_CONNECTION = "drop connection"  # the link goes away (socket closed / pty silent)


TRANSIENT_FAULTS = (EposFault.NO_ANSWER, EposFault.NOT_READY, EposFault.REJECT_FRAME, EposFault.BAD_CRC,
                    EposFault.GARBAGE)


class _Rx(enum.Enum):
    IDLE = "idle"
    LENGTH = "length"
    BODY = "body"
    AWAIT_READY = "await ready"
    AWAIT_ACK = "await ack"
    MUTE = "mute"


READ_ONLY = {od.DEVICE_TYPE, od.ERROR_REGISTER, od.ERROR_CODE, od.STATUSWORD, od.MODES_OF_OPERATION_DISPLAY,
             od.POSITION_DEMAND, od.POSITION_ACTUAL}


class EposTwin:
    """One EPOS node. `physics` is what the world reads; `clock` is simulated time."""

    # Wall-clock gap after which a half-finished exchange (frame bytes, or a handshake the host owes)
    # is dropped. Long, so a loaded simulation host (a thread descheduled between the opcode's 'O'
    # and the frame body) does not lose frames; a broken exchange still resyncs: a frame filled
    # with the wrong bytes fails its CRC and is answered 'F', which leaves the twin idle.
    FRAME_TIMEOUT_S = 0.3
    # A muted twin (the no-answer / dropped-connection faults) listens again after this gap: the host
    # only retries after its read timeout plus its resync pause (>= 0.09 s), and leaving early is harmless.
    MUTE_TIMEOUT_S = 0.03

    def __init__(self, physics: ServoAxisPhysics, clock: SimClock, *, node_id: int = 1, encoder_cpt: int = 500,
                 gear_ratio: float = 84.0, rng: np.random.Generator | int | None = None) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id: must be 1..127, got {node_id!r}")
        self.physics = physics
        self.clock = clock
        self._link_clock = clock.link_clock()
        self.node_id = node_id
        self.gear_ratio = float(gear_ratio)
        self.counts_per_rad = encoder_cpt * 4 * gear_ratio / (2 * math.pi)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.drop_hook: Callable[[], None] | None = None  # e.g. endpoint.drop_requested.set
        self.endpoint = None  # set by attach_endpoint (restore_link clears its drop)
        self._lock = threading.RLock()
        self._faults: list[EposFault] = []
        self._random_probability = 0.0
        self._random_kinds: tuple[EposFault, ...] = TRANSIENT_FAULTS
        self._random_rng = self.rng
        self.requests_seen = 0
        self.faults_injected: list[EposFault] = []
        # link state
        self._rx = _Rx.IDLE
        self._last_byte_s = 0.0
        self._opcode = 0
        self._buffer = bytearray()
        self._reply_fault: EposFault | None = None
        self._pending_answer = b""
        # drive state
        self._state = ServoState.SWITCH_ON_DISABLED
        self._controlword = 0
        self._setpoint_acknowledged = False
        self._homing_started = False
        self._homing_error = False
        self._fault_code = od.FAULT_NONE
        self._values: dict[tuple[int, int], int] = {
            od.DEVICE_TYPE: 0x00020192,  # CiA 402 servo drive
            od.QUICK_STOP_OPTION: 2,
            od.MODES_OF_OPERATION: od.MODE_PROFILE_POSITION,
            od.TARGET_POSITION: 0,
            od.MIN_POSITION_LIMIT: -(2**31),
            od.MAX_POSITION_LIMIT: 2**31 - 1,
            od.MAX_PROFILE_VELOCITY: 12000,
            od.PROFILE_VELOCITY: 1000,
            od.PROFILE_ACCELERATION: 10000,
            od.PROFILE_DECELERATION: 10000,
            od.QUICK_STOP_DECELERATION: 20000,
            od.HOMING_METHOD: od.HOMING_HOME_SWITCH_POSITIVE,
            od.HOMING_SPEED_SWITCH_SEARCH: 1000,
            od.HOMING_SPEED_ZERO_SEARCH: 100,
            od.HOMING_ACCELERATION: 10000,
        }

    # -- fault injection ---------------------------------------------------------------------

    def inject(self, fault: EposFault, count: int = 1) -> None:
        """Apply `fault` to each of the next `count` requests."""
        if fault is EposFault.DROP_CONNECTION and self.drop_hook is None:
            raise ValueError("inject(DROP_CONNECTION) needs drop_hook (e.g. endpoint.drop_requested.set)")
        with self._lock:
            self._faults.extend([fault] * count)

    def random_faults(self, probability: float, *, kinds: Iterable[EposFault] = TRANSIENT_FAULTS,
                      rng: np.random.Generator | int | None = None) -> None:
        """Hit each request with one of `kinds` with this probability (0 turns it off)."""
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability: must be in [0, 1], got {probability}")
        with self._lock:
            self._random_probability = probability
            self._random_kinds = tuple(kinds)
            if rng is not None:
                self._random_rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)

    def drive_fault(self, code: int = od.FAULT_FOLLOWING_ERROR) -> None:
        """The drive detects a fault: it stops on the quick-stop ramp and enters FAULT."""
        with self._lock:
            self.physics.quick_stop(self.clock.now_s(), self._accel_rad_s2(od.QUICK_STOP_DECELERATION))
            self._state = ServoState.FAULT
            self._fault_code = code

    def clear_faults(self) -> None:
        """No more injected link faults (queued or random); a dropped link needs `restore_link()`."""
        with self._lock:
            self._faults.clear()
            self._random_probability = 0.0
            self._rx = _Rx.IDLE

    def hit_limit_switch(self, positive: bool = True) -> None:
        """The arm runs onto the limit switch wired to the drive's digital input: the drive stops on the
        quick-stop ramp and faults 0xFF07 (positive) / 0xFF06 (negative), as an EPOS does."""
        self.drive_fault(od.FAULT_POSITIVE_LIMIT if positive else od.FAULT_NEGATIVE_LIMIT)

    def attach_endpoint(self, endpoint) -> None:
        """Let DROP_CONNECTION drop the endpoint's link, and `restore_link` bring it back."""
        self.endpoint = endpoint
        self.drop_hook = endpoint.drop_requested.set

    def restore_link(self) -> None:
        """The cable back in after a DROP_CONNECTION: the link carries bytes again (a fresh exchange)."""
        with self._lock:
            self._faults = [f for f in self._faults if f is not EposFault.DROP_CONNECTION]
            self._rx = _Rx.IDLE
        if self.endpoint is None:
            raise ValueError("restore_link() needs attach_endpoint(endpoint) (the link that was dropped)")
        self.endpoint.drop_requested.clear()

    @property
    def state(self) -> ServoState:
        return self._state

    def _next_fault(self) -> EposFault | None:
        if self._faults:
            return self._faults.pop(0)
        if self._random_probability and self._random_rng.random() < self._random_probability:
            return self._random_kinds[int(self._random_rng.integers(len(self._random_kinds)))]
        return None

    # -- TwinProtocol --------------------------------------------------------------------------

    def data_received(self, data: bytes) -> bytes:
        with self._lock:
            now = self._link_clock.now_s()  # the link's time: host time on a pty, clock time in-process
            timeout = self.MUTE_TIMEOUT_S if self._rx is _Rx.MUTE else self.FRAME_TIMEOUT_S
            if self._rx is not _Rx.IDLE and now - self._last_byte_s > timeout:
                self._rx = _Rx.IDLE  # the rest of that exchange is never coming
            out = bytearray()
            for byte in data:
                out += self._on_byte(byte)
            self._last_byte_s = now
            return bytes(out)

    def poll(self) -> bytes:
        return b""

    def next_event_s(self) -> float | None:
        """Never: the drive only answers (EPOS2 RS232 has no unsolicited frames), so a link need not poll."""
        return None

    def connection_lost(self) -> None:
        with self._lock:
            self._rx = _Rx.IDLE

    # -- the byte-level exchange ---------------------------------------------------------------

    def _on_byte(self, byte: int) -> bytes:
        rx = self._rx
        if rx is _Rx.MUTE:
            return b""
        if rx is _Rx.IDLE:
            return self._on_opcode(byte)
        if rx is _Rx.LENGTH:
            self._buffer = bytearray([self._opcode, byte])
            self._rx = _Rx.BODY
            return b""
        if rx is _Rx.BODY:
            self._buffer.append(byte)
            if len(self._buffer) < 2 + body_length(self._buffer[1]):
                return b""
            return self._on_frame(bytes(self._buffer))
        if rx is _Rx.AWAIT_READY:
            if byte == READY:
                self._rx = _Rx.AWAIT_ACK
                return self._pending_answer
            self._rx = _Rx.IDLE
            return self._on_opcode(byte) if byte in REQUEST_OPCODES else b""
        if rx is _Rx.AWAIT_ACK:
            self._rx = _Rx.IDLE  # 'O': done; 'F': the host saw a bad CRC and will ask again
            return self._on_opcode(byte) if byte in REQUEST_OPCODES else b""
        raise AssertionError(rx)

    def _on_opcode(self, byte: int) -> bytes:
        if byte in (READY, NOT_READY):
            return b""  # a stray handshake from a host that gave up on an exchange
        if byte not in REQUEST_OPCODES:
            return bytes([NOT_READY])
        self.requests_seen += 1
        fault = self._next_fault()
        if fault is not None:
            self.faults_injected.append(fault)
        if fault is EposFault.NO_ANSWER:
            self._rx = _Rx.MUTE
            return b""
        if fault is EposFault.DROP_CONNECTION:
            self._rx = _Rx.MUTE
            assert self.drop_hook is not None
            self.drop_hook()
            return b""
        if fault is EposFault.NOT_READY:
            return bytes([NOT_READY])
        self._opcode = byte
        self._reply_fault = fault
        self._rx = _Rx.LENGTH
        return bytes([READY])

    def _on_frame(self, raw: bytes) -> bytes:
        self._rx = _Rx.IDLE
        try:
            frame = decode_frame(raw)
        except FrameError:
            return bytes([NOT_READY])
        fault = self._reply_fault
        if fault is EposFault.REJECT_FRAME:
            return bytes([NOT_READY])
        if fault is EposFault.GARBAGE:
            self._rx = _Rx.MUTE
            noise = [b for b in self.rng.integers(1, 256, size=int(self.rng.integers(1, 12))) if b not in (READY, NOT_READY)]
            return bytes(noise or [0x55])
        answer = self._answer(frame).encode()
        if fault is EposFault.BAD_CRC:
            answer = answer[:-1] + bytes([answer[-1] ^ 0x5A])
        self._pending_answer = answer[1:]
        self._rx = _Rx.AWAIT_READY
        return bytes([READY, answer[0]])

    # -- the object dictionary -----------------------------------------------------------------

    def _answer(self, frame: Frame) -> Frame:
        try:
            request = parse_request(frame)
        except FrameError:
            return answer_frame(od.ERR_LENGTH)
        if request.node_id not in (0, self.node_id):
            return answer_frame(od.ERR_NODE_ID, 0 if request.opcode == OPCODE_READ_OBJECT else None)
        if request.opcode == OPCODE_READ_OBJECT:
            code, value = self._read(request)
            return answer_frame(code, value)
        return answer_frame(self._write(request))

    def _exists(self, key: tuple[int, int]) -> int:
        if key in self._values or key in READ_ONLY or key in (od.CONTROLWORD,):
            return od.ERR_NONE
        if any(index == key[0] for index, _ in [*self._values, *READ_ONLY, od.CONTROLWORD]):
            return od.ERR_SUBINDEX_DOES_NOT_EXIST
        return od.ERR_OBJECT_DOES_NOT_EXIST

    def _read(self, request: ObjectRequest) -> tuple[int, int]:
        key = (request.index, request.subindex)
        code = self._exists(key)
        if code:
            return code, 0
        now = self.clock.now_s()
        if key == od.STATUSWORD:
            return od.ERR_NONE, self._statusword(now)
        if key == od.CONTROLWORD:
            return od.ERR_NONE, self._controlword
        if key == od.POSITION_ACTUAL:
            return od.ERR_NONE, round(self.physics.drive_angle_rad(now) * self.counts_per_rad)
        if key == od.POSITION_DEMAND:
            return od.ERR_NONE, round(self.physics.drive_target_rad() * self.counts_per_rad)
        if key == od.MODES_OF_OPERATION_DISPLAY:
            return od.ERR_NONE, self._values[od.MODES_OF_OPERATION]
        if key == od.ERROR_CODE:
            return od.ERR_NONE, self._fault_code
        if key == od.ERROR_REGISTER:
            return od.ERR_NONE, 0x01 if self._state is ServoState.FAULT else 0x00
        return od.ERR_NONE, self._values[key]

    def _write(self, request: ObjectRequest) -> int:
        key = (request.index, request.subindex)
        code = self._exists(key)
        if code:
            return code
        if key in READ_ONLY:
            return od.ERR_READ_ONLY
        assert request.value is not None
        value = request.value
        if key == od.CONTROLWORD:
            return self._write_controlword(value & 0xFFFF)
        if key == od.MODES_OF_OPERATION:
            if value not in (od.MODE_PROFILE_POSITION, od.MODE_HOMING):
                return od.ERR_VALUE_RANGE
        elif key in (od.TARGET_POSITION, od.MIN_POSITION_LIMIT, od.MAX_POSITION_LIMIT):
            value = as_signed32(value)
            if key == od.TARGET_POSITION and not (
                self._values[od.MIN_POSITION_LIMIT] <= value <= self._values[od.MAX_POSITION_LIMIT]
            ):
                return od.ERR_VALUE_RANGE
        elif key in (od.PROFILE_VELOCITY, od.HOMING_SPEED_SWITCH_SEARCH, od.HOMING_SPEED_ZERO_SEARCH):
            if not 0 < value <= self._values[od.MAX_PROFILE_VELOCITY]:
                return od.ERR_VALUE_RANGE
        elif key in (od.PROFILE_ACCELERATION, od.PROFILE_DECELERATION, od.QUICK_STOP_DECELERATION,
                     od.HOMING_ACCELERATION, od.MAX_PROFILE_VELOCITY):
            if not 0 < value < 2**31:
                return od.ERR_VALUE_RANGE
        elif key == od.HOMING_METHOD:
            value = as_signed32(value)
            if value not in od.HOMING_METHODS:
                return od.ERR_VALUE_RANGE
        self._values[key] = value
        return od.ERR_NONE

    # -- CiA 402 -------------------------------------------------------------------------------

    def _write_controlword(self, word: int) -> int:
        previous, self._controlword = self._controlword, word
        now = self.clock.now_s()
        state = self._state
        S = ServoState
        if state is S.FAULT:
            if word & od.CW_FAULT_RESET and not previous & od.CW_FAULT_RESET:
                self._state = S.SWITCH_ON_DISABLED
                self._fault_code = od.FAULT_NONE
                return od.ERR_NONE
            return od.ERR_DEVICE_STATE if self._move_edge(previous, word) else od.ERR_NONE
        command = word & 0x8F
        if not word & od.CW_ENABLE_VOLTAGE:  # disable voltage
            self._power_off(now)
            self._state = S.SWITCH_ON_DISABLED
        elif not word & od.CW_QUICK_STOP:  # quick stop (x01x)
            if state is S.OPERATION_ENABLED:
                self.physics.quick_stop(now, self._accel_rad_s2(od.QUICK_STOP_DECELERATION))
                self._state = S.QUICK_STOP_ACTIVE
            elif state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
                self._state = S.SWITCH_ON_DISABLED
        elif command & 0x0F == 0x06:  # shutdown
            if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                self._power_off(now)
                self._state = S.READY_TO_SWITCH_ON
        elif command & 0x0F == 0x07:  # switch on / disable operation
            if state is S.READY_TO_SWITCH_ON:
                self._state = S.SWITCHED_ON
            elif state is S.OPERATION_ENABLED:
                self._power_off(now)
                self._state = S.SWITCHED_ON
        elif command & 0x0F == 0x0F:  # enable operation
            if state in (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE):
                self._state = S.OPERATION_ENABLED
        if self._move_edge(previous, word):
            if self._state is not S.OPERATION_ENABLED:
                return od.ERR_DEVICE_STATE  # refuse: a move needs OPERATION_ENABLED
            return self._start(now, word)
        if word & od.CW_HALT and self._state is S.OPERATION_ENABLED and self.physics.is_moving(now):
            self.physics.quick_stop(now, self._accel_rad_s2(od.PROFILE_DECELERATION))
        if not word & od.CW_NEW_SETPOINT:
            self._setpoint_acknowledged = False
        return od.ERR_NONE

    @staticmethod
    def _move_edge(previous: int, word: int) -> bool:
        return bool(word & od.CW_NEW_SETPOINT) and not previous & od.CW_NEW_SETPOINT

    def _start(self, now: float, word: int) -> int:
        mode = self._values[od.MODES_OF_OPERATION]
        if self.physics.is_homing(now):
            return od.ERR_DEVICE_STATE
        if mode == od.MODE_HOMING:
            direction = od.HOMING_METHODS[self._values[od.HOMING_METHOD]]
            self.physics.start_homing(now, direction,
                                      speed_rad_s=self._speed_rad_s(od.HOMING_SPEED_SWITCH_SEARCH),
                                      accel_rad_s2=self._accel_rad_s2(od.HOMING_ACCELERATION))
            self._homing_started, self._homing_error = True, False
            return od.ERR_NONE
        target = self._values[od.TARGET_POSITION]
        if word & od.CW_RELATIVE:
            target += round(self.physics.drive_target_rad() * self.counts_per_rad)
        self.physics.start_move(now, target / self.counts_per_rad,
                                speed_rad_s=self._speed_rad_s(od.PROFILE_VELOCITY),
                                accel_rad_s2=self._accel_rad_s2(od.PROFILE_ACCELERATION),
                                decel_rad_s2=self._accel_rad_s2(od.PROFILE_DECELERATION))
        self._setpoint_acknowledged = True
        return od.ERR_NONE

    def _power_off(self, now: float) -> None:
        if self.physics.is_moving(now):
            self.physics.quick_stop(now, self._accel_rad_s2(od.QUICK_STOP_DECELERATION))

    def _statusword(self, now: float) -> int:
        word = od.STATE_BITS[self._state] | od.SW_VOLTAGE_ENABLED
        moving = self.physics.is_moving(now)
        if not moving:
            word |= od.SW_TARGET_REACHED
        if self._values[od.MODES_OF_OPERATION] == od.MODE_HOMING:
            if self._homing_started and not moving and self.physics.homed:
                word |= od.SW_HOMING_ATTAINED
            if self._homing_error:
                word |= od.SW_HOMING_ERROR
        elif self._setpoint_acknowledged and self._controlword & od.CW_NEW_SETPOINT:
            word |= od.SW_SETPOINT_ACK
        if self.physics.homed:
            word |= od.SW_HOMED
        return word

    # -- units: the drive's rpm and rpm/s are of the MOTOR shaft --------------------------------

    def _speed_rad_s(self, key: tuple[int, int]) -> float:
        return self._values[key] * 2 * math.pi / 60.0 / self.gear_ratio

    def _accel_rad_s2(self, key: tuple[int, int]) -> float:
        return self._values[key] * 2 * math.pi / 60.0 / self.gear_ratio


def make_axis_twin(axis_index: int, seed: int, clock: SimClock, *, node_id: int = 1, encoder_cpt: int = 500,
                   gear_ratio: float = 84.0) -> EposTwin:
    """The twin of revolute axis `axis_index` (0..3 = arms 1..4) with that axis's Table 5.2/5.3
    errors; give the driver the same encoder_cpt and gear_ratio. The world reads `twin.physics`."""
    rng = np.random.default_rng([seed, axis_index])
    return EposTwin(ServoAxisPhysics(axis_index, rng), clock, node_id=node_id, encoder_cpt=encoder_cpt,
                    gear_ratio=gear_ratio, rng=rng)


def make_standalone_twin(seed: int, clock: SimClock) -> EposTwin:
    """The twin `mothership twin epos` serves: node 1, revolute axis 1's error model."""
    return make_axis_twin(0, seed, clock)
