"""`EposServo`: one revolute axis on a Maxon EPOS 24/1 over RS-232 (MAXON_RS232, protocol v1).

The driver is handed an already-opened port (`serial.serial_for_url(...)`, done by
`EposServoConfig.build()`), so a test can hand it a pty or a socket to the twin. Every
request is one ReadObject/WriteObject exchange with its handshakes (`frames.py`); link
failures ('F', a bad CRC, garbage, silence) are retried a bounded number of times, and then
raise an error naming the axis and what to check. An EPOS error code in an answer is not
retried: the drive understood and refused (`EposCommandError`).

The driver keeps no private belief about the drive's state: `state`, `is_homed()` and every
command read the statusword, so after a fault or a lost link it reports what the drive says
(or UNKNOWN when it cannot be asked).
"""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass

import serial

from drivers.epos import objects as od
from drivers.epos.frames import (
    NOT_READY,
    OPCODE_ANSWER,
    READY,
    Answer,
    Frame,
    FrameError,
    as_signed32,
    body_length,
    decode_frame,
    parse_answer,
    read_object_request,
    write_object_request,
)
from drivers.clock import HOST_CLOCK, Clock
from drivers.errors import (
    ConfigError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceProtocolError,
    DeviceTimeoutError,
)
from drivers.registry import register_device
from drivers.servo import ServoAxis, ServoConnectionLostError, ServoNotReadyError, ServoState


class EposCommandError(DeviceError):
    """The EPOS answered a request with a communication error code (it understood and refused)."""

    def __init__(self, device: str, message: str, code: int) -> None:
        super().__init__(device, message)
        self.code = code


class _LinkFailure(Exception):
    """One failed exchange (retryable). `timeout` tells silence from bad bytes."""

    def __init__(self, reason: str, *, timeout: bool = False) -> None:
        super().__init__(reason)
        self.timeout = timeout


_HINTS = {
    od.ERR_DEVICE_STATE: "the drive's state does not allow it (enable it first, or clear its fault)",
    od.ERR_VALUE_RANGE: "the value is outside the drive's configured range (check the position limits 0x607D "
    "and max profile velocity 0x607F)",
    od.ERR_OBJECT_DOES_NOT_EXIST: "this EPOS firmware does not have that object",
    od.ERR_NODE_ID: "check node_id in the config against the EPOS DIP switches",
}


class EposServo(ServoAxis):
    """One revolute axis on an EPOS node. Angles are of the output shaft, radians."""

    def __init__(
        self,
        port: serial.SerialBase,
        *,
        name: str = "servo1",
        node_id: int = 1,
        encoder_cpt: int = 500,
        gear_ratio: float = 84.0,
        min_angle_rad: float = -math.pi,
        max_angle_rad: float = math.pi,
        speed_rad_s: float = math.pi,
        accel_rad_s2: float = 4 * math.pi,
        homing_method: int = od.HOMING_HOME_SWITCH_POSITIVE,
        homing_speed_rad_s: float = math.pi / 2,
        retries: int = 3,
        resync_s: float = 0.04,
        poll_interval_s: float = 0.01,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(name, min_angle_rad=min_angle_rad, max_angle_rad=max_angle_rad)
        if not 1 <= node_id <= 127:
            raise ValueError(f"{name}: node_id must be 1..127, got {node_id!r}")
        if encoder_cpt < 1 or not gear_ratio > 0:
            raise ValueError(f"{name}: encoder_cpt and gear_ratio must be positive, got {encoder_cpt}, {gear_ratio}")
        if homing_method not in od.HOMING_METHODS:
            raise ValueError(f"{name}: homing_method must be one of {sorted(od.HOMING_METHODS)}, got {homing_method}")
        if retries < 0:
            raise ValueError(f"{name}: retries must be >= 0, got {retries}")
        for label, value in (("speed_rad_s", speed_rad_s), ("accel_rad_s2", accel_rad_s2),
                             ("homing_speed_rad_s", homing_speed_rad_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: {label} must be finite and > 0, got {value}")
        self._port = port
        self.clock = clock or HOST_CLOCK  # waits and deadlines in this clock's seconds
        self.node_id = node_id
        self.encoder_cpt = encoder_cpt
        self.gear_ratio = float(gear_ratio)
        self.counts_per_rev = encoder_cpt * 4 * self.gear_ratio  # quadcounts per output-shaft turn
        self.counts_per_rad = self.counts_per_rev / (2 * math.pi)
        if max(abs(min_angle_rad), abs(max_angle_rad)) * self.counts_per_rad >= 2**31:
            raise ValueError(f"{name}: angle limits overflow the drive's 32-bit position")
        self.speed_rad_s = speed_rad_s
        self.accel_rad_s2 = accel_rad_s2
        self.homing_method = homing_method
        self.homing_speed_rad_s = homing_speed_rad_s
        self.retries = retries
        self.resync_s = resync_s
        self.poll_interval_s = poll_interval_s
        self._lock = self.clock.rlock()  # held across a whole exchange, which waits on the port
        self._mode: int | None = None
        self._target_rad: float | None = None
        self.last_known_state = ServoState.UNKNOWN
        self.link_failures = 0  # failed exchanges that a retry recovered from (or not)

    # -- lifecycle -----------------------------------------------------------------------

    @property
    def port_name(self) -> str:
        return str(getattr(self._port, "portstr", None) or getattr(self._port, "port", "?"))

    def _connect(self) -> None:
        if not self._port.is_open:
            self._port.open()
        _disable_nagle(self._port)
        try:
            self._read_statusword()
            self._mode = None
        except DeviceError:
            self._port.close()
            raise

    def _disconnect(self) -> None:
        # Leave the drive as it is: an enabled axis keeps holding the arm where it is.
        self._port.close()

    def close(self) -> None:
        """Disconnect, and close the port even if connect() never succeeded (the port comes opened, e.g.
        from EposServoConfig.build). connect() opens it again."""
        try:
            self.disconnect()
        finally:
            self._port.close()

    # -- commands --------------------------------------------------------------------------

    @property
    def state(self) -> ServoState:
        if not self.is_connected:
            return ServoState.UNKNOWN
        return od.state_from_statusword(self._read_statusword())

    def enable(self) -> None:
        self._require_connected("enable")
        with self._lock:
            state = od.state_from_statusword(self._read_statusword())
            self._raise_if_fault(state, "enable")
            self._configure_profile()
            steps = {
                ServoState.SWITCH_ON_DISABLED: (od.CMD_SHUTDOWN, ServoState.READY_TO_SWITCH_ON),
                ServoState.READY_TO_SWITCH_ON: (od.CMD_SWITCH_ON, ServoState.SWITCHED_ON),
                ServoState.SWITCHED_ON: (od.CMD_ENABLE_OPERATION, ServoState.OPERATION_ENABLED),
                ServoState.QUICK_STOP_ACTIVE: (od.CMD_ENABLE_OPERATION, ServoState.OPERATION_ENABLED),
            }
            for _ in range(4):
                if state is ServoState.OPERATION_ENABLED:
                    return
                if state not in steps:
                    break
                command, expected = steps[state]
                self._write(od.CONTROLWORD, command, f"controlword 0x{command:04X}")
                state = od.state_from_statusword(self._read_statusword())
                self._raise_if_fault(state, "enable")
                if state is not expected:
                    break
            raise ServoNotReadyError(
                self.name, f"could not enable the drive: it stays in '{state.value}'; check the power stage supply "
                "and the EPOS enable input")

    def disable(self) -> None:
        self._require_connected("disable")
        with self._lock:
            self._write(od.CONTROLWORD, od.CMD_SHUTDOWN, "shutdown (controlword 0x0006)")
            state = od.state_from_statusword(self._read_statusword())
            if state not in (ServoState.READY_TO_SWITCH_ON, ServoState.FAULT, ServoState.SWITCH_ON_DISABLED):
                raise ServoNotReadyError(self.name, f"the drive did not switch off: it is in '{state.value}'")

    def home(self, timeout_s: float = 30.0) -> None:
        self._require_connected("home")
        with self._lock:
            self._require_enabled("home")
            speed_rpm = self._rpm(self.homing_speed_rad_s)
            self._write(od.MODES_OF_OPERATION, od.MODE_HOMING, "homing mode")
            self._mode = od.MODE_HOMING
            self._write(od.HOMING_METHOD, self.homing_method, "homing method")
            self._write(od.HOMING_SPEED_SWITCH_SEARCH, speed_rpm, "homing speed")
            self._write(od.HOMING_SPEED_ZERO_SEARCH, max(1, speed_rpm // 10), "homing zero-search speed")
            self._write(od.HOMING_ACCELERATION, self._rpm(self.accel_rad_s2), "homing acceleration")
            self._write(od.CONTROLWORD, od.CMD_ENABLE_OPERATION, "controlword 0x000F")
            self._write(od.CONTROLWORD, od.CMD_START_HOMING, "start homing (controlword 0x001F)")
            self._target_rad = 0.0
        deadline = self.clock.now_s() + timeout_s
        while True:
            word = self._read_statusword()
            state = od.state_from_statusword(word)
            self._raise_if_fault(state, "homing")
            if state is not ServoState.OPERATION_ENABLED:
                raise ServoNotReadyError(self.name, f"homing was interrupted: the drive is now '{state.value}'")
            if word & od.SW_HOMING_ERROR:
                raise DeviceFaultError(self.name, "homing error reported by the drive; check the home sensor "
                                       "(photoreflective, sees the shaft's grub screw) and its cable to the EPOS")
            if word & od.SW_HOMING_ATTAINED and word & od.SW_TARGET_REACHED:
                break
            if self.clock.now_s() > deadline:
                self._write(od.CONTROLWORD, od.CMD_ENABLE_OPERATION | od.CW_HALT, "halt homing")
                raise DeviceTimeoutError(self.name, f"homing did not find the home sensor within {timeout_s} s; "
                                         "check the sensor and the homing speed, or raise the timeout")
            self.clock.sleep_s(self.poll_interval_s)
        with self._lock:
            self._write(od.CONTROLWORD, od.CMD_ENABLE_OPERATION, "controlword 0x000F")
            self._write(od.MODES_OF_OPERATION, od.MODE_PROFILE_POSITION, "profile position mode")
            self._mode = od.MODE_PROFILE_POSITION

    def _start_move(self, angle_rad: float) -> None:
        with self._lock:
            word = self._require_enabled("move")
            if not word & od.SW_HOMED:
                raise ServoNotReadyError(self.name, "not homed: call home() first (angle 0 is the home sensor)")
            if self._mode != od.MODE_PROFILE_POSITION:
                self._write(od.MODES_OF_OPERATION, od.MODE_PROFILE_POSITION, "profile position mode")
                self._mode = od.MODE_PROFILE_POSITION
            counts = round(angle_rad * self.counts_per_rad)
            self._write(od.TARGET_POSITION, counts, f"target position {counts} qc")
            self._write(od.CONTROLWORD, od.CMD_ENABLE_OPERATION, "controlword 0x000F")
            self._write(od.CONTROLWORD, od.CMD_START_MOVE, "start move (controlword 0x003F)")
            self._target_rad = angle_rad

    def wait_target_reached(self, timeout_s: float) -> None:
        self._require_connected("wait_target_reached")
        deadline = self.clock.now_s() + timeout_s
        target = "the target" if self._target_rad is None else f"{math.degrees(self._target_rad):.2f}°"
        while True:
            word = self._read_statusword()
            state = od.state_from_statusword(word)
            self._raise_if_fault(state, f"the move to {target}")
            if state is not ServoState.OPERATION_ENABLED:
                raise ServoNotReadyError(self.name, f"the move to {target} was interrupted: "
                                         f"the drive is now '{state.value}'")
            if word & od.SW_TARGET_REACHED:
                return
            if self.clock.now_s() > deadline:
                at = math.degrees(self.angle_rad())
                raise DeviceTimeoutError(self.name, f"{target} not reached within {timeout_s} s (at {at:.2f}°); "
                                         "check for an obstruction, or raise the timeout")
            self.clock.sleep_s(self.poll_interval_s)

    def angle_rad(self) -> float:
        self._require_connected("angle_rad")
        return as_signed32(self._read(od.POSITION_ACTUAL, "position actual")) / self.counts_per_rad

    def is_target_reached(self) -> bool:
        self._require_connected("is_target_reached")
        return bool(self._read_statusword() & od.SW_TARGET_REACHED)

    def is_homed(self) -> bool:
        self._require_connected("is_homed")
        return bool(self._read_statusword() & od.SW_HOMED)

    def quick_stop(self) -> None:
        self._require_connected("quick_stop")
        with self._lock:
            self._write(od.CONTROLWORD, od.CMD_QUICK_STOP, "quick stop (controlword 0x0002)")

    def fault_reset(self) -> None:
        self._require_connected("fault_reset")
        with self._lock:
            state = od.state_from_statusword(self._read_statusword())
            if state not in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
                return  # nothing to clear; do not touch a healthy drive
            self._write(od.CONTROLWORD, od.CMD_DISABLE_VOLTAGE, "controlword 0x0000")
            self._write(od.CONTROLWORD, od.CMD_FAULT_RESET, "fault reset (controlword 0x0080)")
            state = od.state_from_statusword(self._read_statusword())
            self._raise_if_fault(state, "fault reset", persists=True)

    def drive_fault_code(self) -> int:
        """The drive's current fault (0x603F), 0 when there is none."""
        self._require_connected("drive_fault_code")
        return self._read(od.ERROR_CODE, "error code")

    # -- object access (public for diagnostics and tests) ------------------------------------

    def read_object(self, index: int, subindex: int = 0) -> int:
        """Read an object's 4 data bytes as an unsigned integer."""
        self._require_connected("read_object")
        return self._read((index, subindex), f"object 0x{index:04X}:{subindex:02X}")

    def write_object(self, index: int, subindex: int, value: int) -> None:
        self._require_connected("write_object")
        self._write((index, subindex), value, f"object 0x{index:04X}:{subindex:02X}")

    # -- internals -------------------------------------------------------------------------------

    def _require_connected(self, what: str) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(self.name, f"{what}() needs a connection; call connect() first")

    def _require_enabled(self, what: str) -> int:
        word = self._read_statusword()
        state = od.state_from_statusword(word)
        self._raise_if_fault(state, what)
        if state is not ServoState.OPERATION_ENABLED:
            raise ServoNotReadyError(self.name, f"cannot {what}: the drive is in '{state.value}', "
                                     "not 'operation enabled'; call enable() first")
        return word

    def _raise_if_fault(self, state: ServoState, what: str, *, persists: bool = False) -> None:
        if state not in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
            return
        code = self._read(od.ERROR_CODE, "error code")
        lead = "the fault persists after a reset" if persists else f"{what}: the drive is in fault"
        raise DeviceFaultError(self.name, f"{lead}: 0x{code:04X} {od.fault_message(code)}; "
                               "fix the cause, then call fault_reset() and home() again")

    def _configure_profile(self) -> None:
        self._write(od.MODES_OF_OPERATION, od.MODE_PROFILE_POSITION, "profile position mode")
        self._mode = od.MODE_PROFILE_POSITION
        self._write(od.PROFILE_VELOCITY, self._rpm(self.speed_rad_s), "profile velocity")
        self._write(od.PROFILE_ACCELERATION, self._rpm(self.accel_rad_s2), "profile acceleration")
        self._write(od.PROFILE_DECELERATION, self._rpm(self.accel_rad_s2), "profile deceleration")

    def _rpm(self, rad_s: float) -> int:
        """Output-shaft rad/s (or rad/s²) to the drive's motor rpm (or rpm/s)."""
        return max(1, round(rad_s * 60.0 / (2 * math.pi) * self.gear_ratio))

    def _read_statusword(self) -> int:
        word = self._read(od.STATUSWORD, "statusword")
        self.last_known_state = od.state_from_statusword(word)
        return word

    def _read(self, key: tuple[int, int], what: str) -> int:
        answer = self._transact(read_object_request(self.node_id, *key), f"reading {what}")
        assert answer.value is not None
        return answer.value

    def _write(self, key: tuple[int, int], value: int, what: str) -> None:
        self._transact(write_object_request(self.node_id, key[0], key[1], value), f"writing {what}")

    def _transact(self, request: Frame, what: str) -> Answer:
        raw = request.encode()
        failures: list[_LinkFailure] = []
        with self._lock:
            for attempt in range(self.retries + 1):
                if attempt:
                    self.clock.sleep_s(self.resync_s)  # let the drive drop the broken exchange
                try:
                    self._port.reset_input_buffer()
                    answer = self._exchange(raw)
                    break
                except _LinkFailure as failure:
                    failures.append(failure)
                    self.link_failures += 1
                except (serial.SerialException, OSError) as error:
                    self.last_known_state = ServoState.UNKNOWN
                    raise ServoConnectionLostError(
                        self.name, f"{what}: the link to EPOS node {self.node_id} on {self.port_name} failed "
                        f"({error}); check the cable/connection and reconnect; the drive's state is unknown") from error
            else:
                self.last_known_state = ServoState.UNKNOWN
                reasons = "; ".join(dict.fromkeys(str(f) for f in failures))
                if all(f.timeout for f in failures):
                    raise DeviceTimeoutError(
                        self.name, f"{what}: no answer from EPOS node {self.node_id} on {self.port_name} after "
                        f"{len(failures)} attempts; check the RS-232 cable, that the EPOS is powered, the baud rate "
                        f"({getattr(self._port, 'baudrate', '?')}) and node_id")
                raise DeviceProtocolError(
                    self.name, f"{what}: {len(failures)} attempts failed ({reasons}); check the baud rate, the cable "
                    f"and that no other program uses {self.port_name}")
        if answer.error_code:
            code = answer.error_code
            hint = _HINTS.get(code, "see the EPOS firmware specification")
            raise EposCommandError(self.name, f"{what}: the EPOS refused with 0x{code:08X} "
                                   f"({od.error_message(code)}); {hint}", code)
        return answer

    def _exchange(self, raw: bytes) -> Answer:
        """One request/answer with every handshake; _LinkFailure on anything unexpected."""
        port = self._port
        port.write(raw[:1])
        self._expect_ready("after the opcode", "not ready ('F' to the opcode)")
        port.write(raw[1:])
        self._expect_ready("after the frame", "frame rejected ('F': the EPOS saw a bad CRC)")
        opcode = self._read_exact(1, "the answer opcode")
        if opcode[0] != OPCODE_ANSWER:
            raise _LinkFailure(f"answer opcode 0x{opcode[0]:02X} instead of 0x00")
        port.write(bytes([READY]))
        length = self._read_exact(1, "the answer length")
        body = self._read_exact(body_length(length[0]), "the answer")
        try:
            frame = decode_frame(opcode + length + body)
            answer = parse_answer(frame)
        except FrameError as error:
            port.write(bytes([NOT_READY]))
            raise _LinkFailure(f"bad answer: {error}") from None
        port.write(bytes([READY]))
        return answer

    def _expect_ready(self, where: str, refused: str) -> None:
        byte = self._read_exact(1, f"'O' {where}")[0]
        if byte == NOT_READY:
            raise _LinkFailure(refused)
        if byte != READY:
            raise _LinkFailure(f"unexpected byte 0x{byte:02X} instead of 'O' {where}")

    def _read_exact(self, count: int, what: str) -> bytes:
        data = self._port.read(count)
        if len(data) < count:
            raise _LinkFailure(f"timed out waiting for {what}", timeout=True)
        return data


def _disable_nagle(port: serial.SerialBase) -> None:
    """On a socket:// port (a twin, or a serial-to-Ethernet converter) send each handshake byte
    at once. Without TCP_NODELAY, Nagle's algorithm holds the next opcode until the peer ACKs
    our last 'O' — which it delays by ~40 ms, since nothing answers that byte."""
    sock = getattr(port, "_socket", None)  # pyserial's protocol_socket keeps it here
    if isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


@register_device("servo", "epos")
@dataclass(frozen=True)
class EposServoConfig:
    """One revolute axis on an EPOS 24/1. Angles in the config are degrees (a human edge)."""

    port: str  # "/dev/ttyS0", "socket://127.0.0.1:PORT", or a pty path from a twin
    name: str = "servo1"
    node_id: int = 1
    baudrate: int = 38400
    timeout_s: float = 0.2  # per read: the EPOS answers within milliseconds
    retries: int = 3
    encoder_cpt: int = 500  # encoder counts per motor turn (× 4 quadcounts)
    gear_ratio: float = 84.0  # planetary gearhead, motor turns per output turn
    min_angle_deg: float = -180.0
    max_angle_deg: float = 180.0
    speed_deg_s: float = 180.0
    accel_deg_s2: float = 720.0
    homing_method: int = 23  # 23: home switch, positive speed; 27: negative speed
    homing_speed_deg_s: float = 90.0

    def __post_init__(self) -> None:
        if not self.port:
            raise ConfigError("port: must name a serial port or URL")
        if self.timeout_s <= 0 or self.retries < 0:
            raise ConfigError(f"timeout_s must be > 0 and retries >= 0, got {self.timeout_s}, {self.retries}")
        if self.homing_method not in od.HOMING_METHODS:
            raise ConfigError(f"homing_method: must be one of {sorted(od.HOMING_METHODS)}, got {self.homing_method}")

    @property
    def counts_per_rev(self) -> float:
        """Quadcounts per output-shaft turn: encoder CPT × 4 × gear ratio."""
        return self.encoder_cpt * 4 * self.gear_ratio

    def build(self, *, clock: Clock | None = None, open_port: bool = True) -> EposServo:
        """open_port=False: the port is opened by connect() (the console starts with a device unplugged)."""
        try:
            port = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.timeout_s,
                                         write_timeout=self.timeout_s, do_not_open=not open_port)
        except (serial.SerialException, ValueError) as error:
            raise DeviceError(self.name, f"cannot open port {self.port!r}: {error}; check the port name and "
                              "that no other program holds it") from error
        return EposServo(
            port, name=self.name, node_id=self.node_id, encoder_cpt=self.encoder_cpt, gear_ratio=self.gear_ratio,
            min_angle_rad=math.radians(self.min_angle_deg), max_angle_rad=math.radians(self.max_angle_deg),
            speed_rad_s=math.radians(self.speed_deg_s), accel_rad_s2=math.radians(self.accel_deg_s2),
            homing_method=self.homing_method, homing_speed_rad_s=math.radians(self.homing_speed_deg_s),
            retries=self.retries, clock=clock,
        )
