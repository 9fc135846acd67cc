"""The robot line protocol's grammar: formatting and parsing of requests and replies.

Shared by the driver (formats requests, parses replies) and the twin (parses requests,
formats replies), so both sides speak exactly the grammar of docs/protocols/robot.md.
Lines are ASCII, end in CR LF (a bare LF is accepted on input), at most MAX_LINE bytes.
Lengths and speeds are mm and mm/s with 3 decimals; angles are degrees with 4 decimals (roll, pitch, yaw about
the fixed x, y, z axes: R = Rz(rz)·Ry(ry)·Rx(rx)).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

EOL = b"\r\n"
MAX_LINE = 160
MAX_MOVE_ID = 2**31 - 1

# ERR codes (a request was refused; the request had no effect).
ERR_SYNTAX = "SYNTAX"        # unknown command or wrong number of fields
ERR_RANGE = "RANGE"          # a field is not a finite number / out of range
ERR_BUSY = "BUSY"            # a move is in progress
ERR_WORKSPACE = "WORKSPACE"  # the target is outside the controller's workspace
ERR_FAULT = "FAULT"          # the controller is in a fault state: RESET
ERR_ESTOP = "ESTOP"          # the E-stop input is (or was) active: release it, RESET
ERR_CODES = (ERR_SYNTAX, ERR_RANGE, ERR_BUSY, ERR_WORKSPACE, ERR_FAULT, ERR_ESTOP)

# EVT ERR codes (a move ended before its target, the arm is at rest).
EVT_STOPPED = "STOPPED"
EVT_ESTOP = "ESTOP"
EVT_FAULT = "FAULT"

# EVT ERR / STATE codes of a tracking fault (the platform carried the arm out, or its encoder jumped).
EVT_WORKSPACE = "WORKSPACE"
EVT_ENCODER = "ENCODER"

STATES = ("IDLE", "MOVING", "FAULT", "ESTOP")
# STATUS's tracking field: OFF, SYNC (catching up with the platform), ON (following it),
# STOP (tracking ended; the arm decelerates from the platform's velocity to rest).
TRACK_STATES = ("OFF", "SYNC", "ON", "STOP")
SPEED_NAMES = ("FAST", "SLOW")

_CODE = re.compile(r"^[A-Z][A-Z0-9_]{0,23}$")


class ProtocolSyntaxError(ValueError):
    """A line that does not follow the grammar; `code` is the ERR code to answer with."""

    def __init__(self, code: str, text: str) -> None:
        super().__init__(text)
        self.code = code
        self.text = text


# -- requests ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ping:
    pass


@dataclass(frozen=True)
class MoveL:
    move_id: int
    xyz_mm: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]
    speed: float | str  # mm/s, or "FAST"/"SLOW" (the controller's own presets)


@dataclass(frozen=True)
class GetPose:
    pass


@dataclass(frozen=True)
class GetIO:
    pass


@dataclass(frozen=True)
class SetIO:
    bit: int
    value: bool


@dataclass(frozen=True)
class Stop:
    pass


@dataclass(frozen=True)
class Reset:
    pass


@dataclass(frozen=True)
class Status:
    pass


@dataclass(frozen=True)
class Encoder:
    """`ENCODER`: the platform encoder's reading and rate, tracking or not (a rotary installation)."""


@dataclass(frozen=True)
class TrackOn:
    """`TRACK ON cx cy`: follow the platform about the vertical axis through (cx, cy) mm, robot frame."""

    centre_xy_mm: tuple[float, float]


@dataclass(frozen=True)
class TrackOff:
    pass


Request = Ping | MoveL | GetPose | GetIO | SetIO | Stop | Reset | Status | Encoder | TrackOn | TrackOff

_NO_ARGS = {"PING": Ping, "GETPOSE": GetPose, "GETIO": GetIO, "STOP": Stop, "RESET": Reset, "STATUS": Status,
            "ENCODER": Encoder}
_NO_ARGS_VERB = {v: k for k, v in _NO_ARGS.items()}


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ProtocolSyntaxError(ERR_RANGE, f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ProtocolSyntaxError(ERR_RANGE, f"{what} {text!r} is not finite")
    return value


def _integer(text: str, what: str, low: int, high: int) -> int:
    if not re.fullmatch(r"[0-9]{1,10}", text):
        raise ProtocolSyntaxError(ERR_RANGE, f"{what} {text!r} is not an unsigned integer")
    value = int(text)
    if not low <= value <= high:
        raise ProtocolSyntaxError(ERR_RANGE, f"{what} {value} is outside {low}..{high}")
    return value


def _ascii(line: bytes | str) -> str:
    if isinstance(line, bytes):
        if len(line) > MAX_LINE:
            raise ProtocolSyntaxError(ERR_SYNTAX, f"line longer than {MAX_LINE} bytes")
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolSyntaxError(ERR_SYNTAX, "line is not ASCII") from None
    if not (line.isascii() and line.isprintable()):  # every character in 32..126
        raise ProtocolSyntaxError(ERR_SYNTAX, "line holds control characters")
    return line.strip()


def parse_request(line: bytes | str) -> Request:
    """One request line (without its CR LF) → a request, or ProtocolSyntaxError."""
    fields = _ascii(line).split()
    if not fields:
        raise ProtocolSyntaxError(ERR_SYNTAX, "empty line")
    verb, args = fields[0].upper(), fields[1:]
    if verb in _NO_ARGS:
        if args:
            raise ProtocolSyntaxError(ERR_SYNTAX, f"{verb} takes no arguments")
        return _NO_ARGS[verb]()
    if verb == "MOVEL":
        if len(args) != 8:
            raise ProtocolSyntaxError(ERR_SYNTAX, "MOVEL needs 8 fields: id x y z rx ry rz v")
        move_id = _integer(args[0], "move id", 1, MAX_MOVE_ID)
        numbers = [_number(text, name) for text, name in zip(args[1:7], ("x", "y", "z", "rx", "ry", "rz"))]
        speed: float | str
        if args[7].upper() in SPEED_NAMES:
            speed = args[7].upper()
        else:
            speed = _number(args[7], "speed")
            if speed <= 0:
                raise ProtocolSyntaxError(ERR_RANGE, f"speed {args[7]!r} must be > 0 mm/s")
        return MoveL(move_id, tuple(numbers[:3]), tuple(numbers[3:]), speed)  # type: ignore[arg-type]
    if verb == "SETIO":
        if len(args) != 2:
            raise ProtocolSyntaxError(ERR_SYNTAX, "SETIO needs 2 fields: bit 0|1")
        bit = _integer(args[0], "bit", 0, 31)
        if args[1] not in ("0", "1"):
            raise ProtocolSyntaxError(ERR_RANGE, f"SETIO value {args[1]!r} must be 0 or 1")
        return SetIO(bit, args[1] == "1")
    if verb == "TRACK":
        mode = args[0].upper() if args else ""
        if mode == "OFF" and len(args) == 1:
            return TrackOff()
        if mode == "ON" and len(args) == 3:
            cx, cy = (_number(text, name) for text, name in zip(args[1:], ("cx", "cy")))
            return TrackOn((cx, cy))
        raise ProtocolSyntaxError(ERR_SYNTAX, "TRACK needs 'ON cx cy' or 'OFF'")
    raise ProtocolSyntaxError(ERR_SYNTAX, f"unknown command {verb[:20]!r}")


def _fmt(value: float, decimals: int, what: str) -> str:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what}: {value} is not finite; refusing to send it")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if text == "-0." + "0" * decimals else text


def format_request(request: Request) -> bytes:
    """A request → its line, CR LF included. Non-finite numbers raise ValueError."""
    if isinstance(request, MoveL):
        if not 1 <= request.move_id <= MAX_MOVE_ID:
            raise ValueError(f"move id {request.move_id} outside 1..{MAX_MOVE_ID}")
        xyz = [_fmt(v, 3, name) for v, name in zip(request.xyz_mm, ("x", "y", "z"))]
        rpy = [_fmt(v, 4, name) for v, name in zip(request.rpy_deg, ("rx", "ry", "rz"))]
        if isinstance(request.speed, str):
            if request.speed not in SPEED_NAMES:
                raise ValueError(f"speed name {request.speed!r} is not one of {SPEED_NAMES}")
            speed = request.speed
        else:
            if not request.speed > 0:
                raise ValueError(f"speed {request.speed} must be > 0 mm/s")
            speed = _fmt(request.speed, 3, "speed")
        text = " ".join(["MOVEL", str(request.move_id), *xyz, *rpy, speed])
    elif isinstance(request, SetIO):
        text = f"SETIO {int(request.bit)} {1 if request.value else 0}"
    elif isinstance(request, TrackOn):
        if len(request.centre_xy_mm) != 2:
            raise ValueError(f"centre_xy_mm: need 2 numbers (cx, cy) mm, got {request.centre_xy_mm!r}")
        text = " ".join(["TRACK ON", *(_fmt(v, 3, name) for v, name in zip(request.centre_xy_mm, ("cx", "cy")))])
    elif isinstance(request, TrackOff):
        text = "TRACK OFF"
    else:
        text = _NO_ARGS_VERB[type(request)]
    return text.encode("ascii") + EOL


# -- replies and events ----------------------------------------------------------------------


@dataclass(frozen=True)
class Pong:
    pass


@dataclass(frozen=True)
class Ok:
    move_id: int | None = None


@dataclass(frozen=True)
class PoseReply:
    xyz_mm: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]


@dataclass(frozen=True)
class IOReply:
    outputs: int
    inputs: int


@dataclass(frozen=True)
class StateReply:
    """`STATE <state> <last_id> <code|->`, with `<tracking> <angle_deg> <encoder_deg>` appended while
    tracking is not OFF: the platform's angle since TRACK ON (θ − θ0) and the encoder's reading θ,
    degrees. With tracking OFF the line is the 3-field form older drivers parse."""

    state: str
    last_move_id: int
    code: str | None
    tracking: str = "OFF"
    track_angle_deg: float = 0.0
    encoder_deg: float = 0.0


@dataclass(frozen=True)
class EncoderReply:
    """`ENC <angle_deg> <rate_deg_s>`: the platform encoder's reading θ and its rate dθ/dt (the
    controller differentiates it over its servo interval), degrees and degrees per second."""

    angle_deg: float
    rate_deg_s: float


@dataclass(frozen=True)
class Err:
    code: str
    text: str


@dataclass(frozen=True)
class EvtDone:
    move_id: int


@dataclass(frozen=True)
class EvtErr:
    move_id: int
    code: str


Reply = Pong | Ok | PoseReply | IOReply | StateReply | EncoderReply | Err
Event = EvtDone | EvtErr


def _code(text: str) -> str:
    if not _CODE.match(text):
        raise ProtocolSyntaxError(ERR_SYNTAX, f"{text[:30]!r} is not a code")
    return text


def parse_reply(line: bytes | str) -> Reply | Event:
    """One line from the controller → a reply or an event, or ProtocolSyntaxError (garbled)."""
    text = _ascii(line)
    fields = text.split()
    if not fields:
        raise ProtocolSyntaxError(ERR_SYNTAX, "empty line")
    verb, args = fields[0], fields[1:]
    if verb == "PONG" and not args:
        return Pong()
    if verb == "OK" and len(args) <= 1:
        return Ok(_integer(args[0], "move id", 1, MAX_MOVE_ID) if args else None)
    if verb == "POSE" and len(args) == 6:
        numbers = [_number(t, "pose") for t in args]
        return PoseReply(tuple(numbers[:3]), tuple(numbers[3:]))  # type: ignore[arg-type]
    if verb == "IO" and len(args) == 2:
        return IOReply(_integer(args[0], "outputs", 0, 2**32 - 1), _integer(args[1], "inputs", 0, 2**32 - 1))
    if verb == "STATE" and len(args) in (3, 6) and args[0] in STATES:
        last, code = _integer(args[1], "move id", 0, MAX_MOVE_ID), None if args[2] == "-" else _code(args[2])
        if len(args) == 3:
            return StateReply(args[0], last, code)
        if args[3] not in TRACK_STATES:
            raise ProtocolSyntaxError(ERR_SYNTAX, f"tracking state {args[3][:10]!r} is not one of {TRACK_STATES}")
        return StateReply(args[0], last, code, args[3], _number(args[4], "track angle"), _number(args[5], "encoder"))
    if verb == "ENC" and len(args) == 2:
        return EncoderReply(_number(args[0], "encoder angle"), _number(args[1], "encoder rate"))
    if verb == "ERR" and args:
        return Err(_code(args[0]), text.split(None, 2)[2] if len(args) > 1 else "")
    if verb == "EVT" and len(args) == 2 and args[0] == "DONE":
        return EvtDone(_integer(args[1], "move id", 1, MAX_MOVE_ID))
    if verb == "EVT" and len(args) == 3 and args[0] == "ERR":
        return EvtErr(_integer(args[1], "move id", 1, MAX_MOVE_ID), _code(args[2]))
    raise ProtocolSyntaxError(ERR_SYNTAX, f"not a reply: {text[:40]!r}")


def format_reply(reply: Reply | Event) -> bytes:
    if isinstance(reply, Pong):
        text = "PONG"
    elif isinstance(reply, Ok):
        text = "OK" if reply.move_id is None else f"OK {reply.move_id}"
    elif isinstance(reply, PoseReply):
        text = " ".join(["POSE", *(_fmt(v, 3, "pose") for v in reply.xyz_mm), *(_fmt(v, 4, "pose") for v in reply.rpy_deg)])
    elif isinstance(reply, IOReply):
        text = f"IO {reply.outputs} {reply.inputs}"
    elif isinstance(reply, StateReply):
        text = f"STATE {reply.state} {reply.last_move_id} {reply.code or '-'}"
        if reply.tracking != "OFF":
            if reply.tracking not in TRACK_STATES:
                raise ValueError(f"tracking: {reply.tracking!r} is not one of {TRACK_STATES}")
            text += (f" {reply.tracking} {_fmt(reply.track_angle_deg, 4, 'track angle')}"
                     f" {_fmt(reply.encoder_deg, 4, 'encoder')}")
    elif isinstance(reply, EncoderReply):
        text = f"ENC {_fmt(reply.angle_deg, 6, 'encoder angle')} {_fmt(reply.rate_deg_s, 6, 'encoder rate')}"
    elif isinstance(reply, Err):
        clean = "".join(c if 32 <= ord(c) < 127 else "?" for c in reply.text)
        text = f"ERR {reply.code} {clean}".strip()[: MAX_LINE - 2]
    elif isinstance(reply, EvtDone):
        text = f"EVT DONE {reply.move_id}"
    elif isinstance(reply, EvtErr):
        text = f"EVT ERR {reply.move_id} {reply.code}"
    else:  # pragma: no cover - exhaustive
        raise TypeError(f"not a reply: {reply!r}")
    return text.encode("ascii") + EOL

