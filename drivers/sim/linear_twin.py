"""A wire-level twin of a grblHAL controller driving the four linear axes (docs/protocols/linear.md).

`GrblTwin` implements the TwinProtocol of `drivers/sim/transport.py`: it is handed the bytes
a driver wrote and answers as grblHAL would for our subset; motion, switches and errors
come from `LinearAxesPhysics` evaluated on a `SimClock`. Nothing runs in a thread of its own:
every call first advances the state machine to the clock's now, handling in time order the
events that fell due (a move ending, a limit switch reached, a homing cycle done).

Like grbl with homing enabled ($22=1), the machine powers up in Alarm until homed or
unlocked. Hard (ALARM:1) and soft (ALARM:2) limits are critical events: every line is then
refused with error:9 until a soft reset (0x18), after which the machine is in Alarm again.

Faults for tests (`inject_fault`), one-shot or at random (`random_faults`): no answer,
garbage bytes, a dropped connection (the twin goes deaf and mute while motion continues),
a limit switch hit, and dead or stuck optical home sensors.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Sequence

import numpy as np

from drivers.grbl import protocol as P
from drivers.sim.clock import SimClock
from drivers.sim.linear_physics import LinearAxesPhysics, LinearPhysicsConfig

EVENT_POLL_S = 0.005   # clock s between polls while the axes move, hold or home (the in-process link's POLL_S)
IDLE_POLL_S = 0.05     # clock s between polls of an idle controller (only a power cycle speaks unprompted)
FAULT_KINDS = ("no_answer", "garbage", "drop", "limit_hit", "home_sensor_dead", "home_sensor_stuck")

_NUMBER_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")
_SETTING_RE = re.compile(r"^\$(\d+)=(.*)$")


class GrblTwin:
    """The grblHAL subset on top of the linear-axes physics. Thread-safe; time from `clock`."""

    def __init__(self, physics: LinearAxesPhysics, clock: SimClock, *, soft_limits: bool = True,
                 hard_limits: bool = True, homing_lock: bool = True, fault_seed: int = 0) -> None:
        self.physics = physics
        self.clock = clock
        self.settings = {20: int(soft_limits), 21: int(hard_limits), 22: int(homing_lock)}
        self._lock = threading.RLock()
        self._fault_rng = np.random.default_rng(fault_seed)
        self._rx = bytearray()
        self._last_was_cr = False
        self._outbox = bytearray()
        self._last_t = clock.now_s()
        # Faults.
        self._no_answer = 0.0
        self._garbage = 0
        self._dropped = False
        self._latched_limits: set[int] = set()
        self._random_rate = 0.0
        self._random_kinds: tuple[str, ...] = ()
        self.endpoint = None    # set by attach_endpoint so "drop" can close a socket
        self.drop_hook = None   # or any callable that drops the link (`mothership twin` sets it)
        self.lines_received: deque[str] = deque(maxlen=1000)
        self.realtime_received: deque[tuple[float, int]] = deque(maxlen=1000)   # (perf_counter s, byte)
        self._power_up()

    # -- TwinProtocol ----------------------------------------------------------------------

    def data_received(self, data: bytes) -> bytes:
        with self._lock:
            if self._dropped:
                return b""
            now = self.clock.now_s()
            self._advance(now)
            # What happened before these bytes arrived (an alarm, a homing `ok`) is sent first.
            out, self._outbox = bytearray(self._outbox), bytearray()
            for byte in data:
                if byte in P.REALTIME_BYTES:
                    out += self._realtime(byte, now)
                    continue
                if byte in (0x0D, 0x0A):
                    if byte == 0x0A and self._last_was_cr:
                        self._last_was_cr = False
                        continue  # the LF of a CRLF
                    self._last_was_cr = byte == 0x0D
                    line = self._rx.decode("ascii", errors="replace")
                    self._rx.clear()
                    out += self._reply(self._execute_line(line, now))
                    continue
                self._last_was_cr = False
                self._rx.append(byte)
            return bytes(out)

    def poll(self) -> bytes:
        with self._lock:
            if self._dropped:
                return b""
            self._advance(self.clock.now_s())
            out, self._outbox = bytes(self._outbox), bytearray()
            return out

    def next_event_s(self) -> float | None:
        """When poll() may next have something to say: soon while the axes move, hold or home (a limit
        switch, the end of a move, homing done can come at any instant: every EVENT_POLL_S), now if
        output is waiting, else every IDLE_POLL_S (a power cycle's banner is the only unprompted
        output of an idle controller). A link that waits instead of polling sleeps until then."""
        with self._lock:
            now = self.clock.now_s()
            if self._outbox:
                return now
            return now + (EVENT_POLL_S if self._state in ("Run", "Hold", "Home") else IDLE_POLL_S)

    def connection_lost(self) -> None:
        # The controller keeps running (and moving); a new connection starts with a clean line.
        with self._lock:
            self._rx.clear()
            self._last_was_cr = False
            self._dropped = False

    # -- fault injection ---------------------------------------------------------------------

    def attach_endpoint(self, endpoint) -> None:
        """Let a "drop" fault close the endpoint's socket (on a pty the twin just goes silent)."""
        self.endpoint = endpoint
        self.drop_hook = endpoint.drop_requested.set

    def inject_fault(self, kind: str, *, axis: int = 0, count: int | None = 1) -> None:
        """Inject a fault now. count=None makes no_answer/garbage last until clear_faults()."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"kind: expected one of {FAULT_KINDS}, got {kind!r}")
        if not 0 <= axis < P.N_AXES:
            raise ValueError(f"axis: expected 0..3, got {axis}")
        with self._lock:
            now = self.clock.now_s()
            self._advance(now)
            if kind == "no_answer":
                self._no_answer = math.inf if count is None else float(count)
            elif kind == "garbage":
                self._garbage = 10**9 if count is None else int(count)
            elif kind == "drop":
                self._dropped = True
                if self.drop_hook is not None:
                    self.drop_hook()
            elif kind == "limit_hit":
                self._latched_limits.add(axis)
                if self.settings[21]:
                    self._hard_limit(now)
            elif kind == "home_sensor_dead":
                self.physics.set_home_sensor_fault(axis, "dead")
            elif kind == "home_sensor_stuck":
                self.physics.set_home_sensor_fault(axis, "stuck")

    def power_cycle(self) -> None:
        """Power off and on: motion stops, positions are forgotten (MPos 0), the banner is printed again."""
        with self._lock:
            now = self.clock.now_s()
            self._advance(now)
            self.physics.power_cycle(now)
            self._rx.clear()
            self._outbox.clear()
            self._latched_limits.clear()
            self._last_t = now
            self._power_up()

    def external_reset(self) -> None:
        """A reset not asked for over this link (the controller's reset button, a brown-out)."""
        with self._lock:
            now = self.clock.now_s()
            self._advance(now)
            self._outbox += self._soft_reset(now)

    def random_faults(self, rate: float, *, kinds: Sequence[str] = ("no_answer", "garbage"), seed: int | None = None) -> None:
        """With probability `rate`, each reply suffers one of `kinds` (no_answer or garbage)."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate: expected a probability in [0, 1], got {rate}")
        bad = [k for k in kinds if k not in ("no_answer", "garbage")]
        if bad:
            raise ValueError(f"kinds: random faults are no_answer or garbage, got {bad}")
        with self._lock:
            self._random_rate, self._random_kinds = float(rate), tuple(kinds)
            if seed is not None:
                self._fault_rng = np.random.default_rng(seed)

    def clear_faults(self) -> None:
        with self._lock:
            self._no_answer, self._garbage, self._dropped, self._random_rate = 0.0, 0, False, 0.0
            if self.endpoint is not None:
                self.endpoint.drop_requested.clear()
            for i in range(P.N_AXES):
                self.physics.set_home_sensor_fault(i, "ok")

    # -- inspection (tests, the console) -----------------------------------------------------

    @property
    def state(self) -> str:
        with self._lock:
            self._advance(self.clock.now_s())
            return self._state

    @property
    def alarm_code(self) -> int | None:
        return self._alarm

    # -- the state machine -------------------------------------------------------------------

    def _power_up(self) -> None:
        self._state = "Alarm" if self.settings[22] else "Idle"
        self._alarm = 11 if self.settings[22] else None
        self._critical = False
        self._homed = False
        self._reset_parser()
        self._outbox += self._banner_lines()

    def _reset_parser(self) -> None:
        self._queue: deque[tuple[np.ndarray, float]] = deque()
        self._planned = self.physics.machine_positions_mm(self.clock.now_s())
        self._feed: float | None = None
        self._motion = 0          # modal G0
        self._relative = False    # G90
        self._move_end_s = self.clock.now_s()
        self._hold_end_s = 0.0
        self._hold_done = False
        self._resume_pending = False
        self._homing_axes: list[int] = []
        self._homing_end_s = 0.0
        self._homing_fail: tuple[float, int, int] | None = None

    def _banner_lines(self) -> bytes:
        lines = "\r\n" + P.BANNER + "\r\n"
        if self._state == "Alarm":
            lines += "[MSG:'$H'|'$X' to unlock]\r\n"
        return lines.encode()

    def _advance(self, now: float) -> None:
        """Handle, in time order, every event due by `now`."""
        while True:
            events: list[tuple[float, str]] = []
            if self._state in ("Run", "Hold", "Home"):
                hit = self.physics.first_limit_entry(self._last_t, now)
                if hit is not None:
                    events.append((hit[0], "limit"))
            if self._state == "Run" and self._move_end_s <= now:
                events.append((self._move_end_s, "move_done"))
            if self._state == "Hold" and not self._hold_done and self._hold_end_s <= now:
                events.append((self._hold_end_s, "hold_done"))
            if self._state == "Home":
                if self._homing_fail is not None and self._homing_fail[0] <= now:
                    events.append((self._homing_fail[0], "home_fail"))
                elif self._homing_fail is None and self._homing_end_s <= now:
                    events.append((self._homing_end_s, "home_done"))
            if not events:
                break
            t, kind = min(events)
            self._last_t = max(self._last_t, min(t, now))
            if kind == "limit":
                if self._state == "Home":
                    self._homing_failed(t, 9, hit[1])   # ran onto a limit switch: the home switch was not found
                elif self.settings[21]:
                    self._hard_limit(t)
                else:
                    self._last_t = now
            elif kind == "move_done":
                if self._queue:
                    target, feed = self._queue.popleft()
                    self._move_end_s = self.physics.start_move(t, target, feed)
                else:
                    self._state = "Idle"
            elif kind == "hold_done":
                self._hold_done = True
                if self._resume_pending:
                    self._resume_pending = False
                    self._resume(t)
            elif kind == "home_fail":
                self._homing_failed(t, self._homing_fail[1], self._homing_fail[2])
            elif kind == "home_done":
                self._state, self._alarm = "Idle", None
                self._homed = True
                self._planned = self.physics.machine_positions_mm(t)
                self._outbox += self._reply(["ok"])
        self._last_t = max(self._last_t, now)

    def _hard_limit(self, t: float) -> None:
        self.physics.hard_stop(t)
        self._queue.clear()
        self._set_alarm(1, critical=True)
        self._homed = False
        self._planned = self.physics.machine_positions_mm(t)
        self._outbox += b"ALARM:1\r\n[MSG:Reset to continue]\r\n"

    def _homing_failed(self, t: float, code: int, axis: int) -> None:
        self.physics.hard_stop(t, self._homing_axes)
        self._set_alarm(code, critical=False)
        self._homed = False
        self._planned = self.physics.machine_positions_mm(t)
        self._outbox += f"ALARM:{code}\r\n[MSG:Homing failed, axis {P.AXIS_LETTERS[axis]}]\r\n".encode()

    def _set_alarm(self, code: int, *, critical: bool) -> None:
        self._state, self._alarm, self._critical = "Alarm", code, critical

    def _resume(self, t: float) -> None:
        self._move_end_s = self.physics.resume(t)
        self._state = "Run"

    # -- realtime commands -------------------------------------------------------------------

    def _realtime(self, byte: int, now: float) -> bytes:
        self.realtime_received.append((time.perf_counter(), byte))  # wall time: a log for latency tests
        if byte == P.STATUS_QUERY[0]:
            return self._reply([self._status_line(now)])
        if byte == P.FEED_HOLD[0]:
            if self._state == "Run":
                self._hold_end_s = self.physics.hold(now)
                self._state, self._hold_done, self._resume_pending = "Hold", False, False
                self._advance(now)
            return b""
        if byte == P.CYCLE_START[0]:
            if self._state == "Hold":
                if self._hold_done:
                    self._resume(now)
                else:
                    self._resume_pending = True
            return b""
        return self._soft_reset(now)

    def _soft_reset(self, now: float) -> bytes:
        was = self._state
        moving = was in ("Run", "Home") or (was == "Hold" and not self._hold_done)
        self.physics.hard_stop(now)
        self._rx.clear()
        out = bytearray()
        if was == "Home":
            self._set_alarm(6, critical=False)
            out += b"ALARM:6\r\n"
        elif moving:
            self._set_alarm(3, critical=False)
            out += b"ALARM:3\r\n"
        if self._state == "Alarm" and self._alarm in (1, 3, 6):
            self._homed = False
        self._critical = False
        self._latched_limits.clear()
        if self._state != "Alarm":
            self._state, self._alarm = "Idle", None
        self._reset_parser()
        self._last_t = now
        return bytes(out) + self._banner_lines()

    def _status_line(self, now: float) -> str:
        state, sub = self._state, None
        if state == "Hold":
            sub = 0 if self._hold_done else 1
        limits = tuple(a or (i in self._latched_limits) for i, a in enumerate(self.physics.limit_pins(now)))
        report = P.StatusReport(state, sub, self.physics.machine_positions_mm(now),
                                self.physics.machine_speed_mm_min(now), limits, self.physics.home_pins(now))
        return P.format_status(report)

    # -- lines -----------------------------------------------------------------------------

    def _execute_line(self, raw: str, now: float) -> list[str]:
        line = re.sub(r"\([^)]*\)", "", raw).split(";", 1)[0]
        line = "".join(line.split()).upper()
        self.lines_received.append(line)
        if len(raw) > P.MAX_LINE_LENGTH:
            return ["error:11"]
        if not line:
            return ["ok"]
        if self._critical:
            return ["error:9"]
        if self._state == "Home":
            return ["error:8"]
        if line.startswith("$"):
            return self._system_command(line, now)
        return self._gcode(line, now)

    def _system_command(self, line: str, now: float) -> list[str]:
        if line == "$H" or (len(line) == 3 and line.startswith("$H") and line[2] in P.AXIS_LETTERS):
            if self._state not in ("Idle", "Alarm"):
                return ["error:8"]
            axes = list(range(P.N_AXES)) if line == "$H" else [P.AXIS_LETTERS.index(line[2])]
            plan = self.physics.start_homing(now, axes)
            self._state, self._homing_axes = "Home", axes
            self._homing_end_s = plan.end_s
            self._homing_fail = (None if plan.failure_s is None
                                 else (plan.failure_s, plan.failure_alarm, plan.failed_axis))
            self._last_t = now
            return []   # `ok` (or ALARM:8/9) when the cycle ends
        if line == "$X":
            if self._state == "Alarm":
                self._state, self._alarm = "Idle", None
                self._planned = self.physics.machine_positions_mm(now)
                return ["[MSG:Caution: Unlocked]", "ok"]
            return ["ok"]
        if line == "$$":
            c = self.physics.config
            lines = [f"$20={self.settings[20]}", f"$21={self.settings[21]}", f"$22={self.settings[22]}"]
            for base, value in ((110, c.max_rate_mm_min), (120, c.acceleration_mm_s2), (130, c.max_travel_mm)):
                lines += [f"${base + i}={value:.3f}" for i in range(P.N_AXES)]
            return lines + ["ok"]
        if line == "$I":
            return ["[VER:1.1f.20240101:Mothership linear twin]", "[OPT:VHL,35,1024,4]", "ok"]
        if line == "$":
            return ["[HLP:$$ $I $H $HX $HY $HZ $HA $X $20 $21 $22 ? ! ~ ctrl-x]", "ok"]
        if match := _SETTING_RE.match(line):
            number, value = int(match.group(1)), match.group(2)
            if number not in (20, 21, 22):
                return ["error:3"]
            if value not in ("0", "1"):
                return ["error:2"]
            self.settings[number] = int(value)
            return ["ok"]
        return ["error:3"]

    def _gcode(self, line: str, now: float) -> list[str]:
        words = _split_words(line)
        if isinstance(words, str):
            return [words]
        if self._state == "Alarm":
            return ["error:9"]
        motion, relative, feed = None, self._relative, self._feed
        axes: dict[int, float] = {}
        for letter, text in words:
            value = float(text)
            if letter == "G":
                if value in (0.0, 1.0):
                    if motion is not None:
                        return ["error:21"]
                    motion = int(value)
                elif value == 90.0:
                    relative = False
                elif value == 91.0:
                    relative = True
                elif value in (21.0, 94.0):
                    pass
                else:
                    return ["error:20"]
            elif letter == "F":
                if value <= 0:
                    return ["error:4"]
                feed = value
            elif letter in P.AXIS_LETTERS:
                axis = P.AXIS_LETTERS.index(letter)
                if axis in axes:
                    return ["error:25"]
                axes[axis] = value
            elif letter == "N":
                pass
            else:
                return ["error:20"]
        mode = self._motion if motion is None else motion
        if axes and mode == 1 and feed is None:
            return ["error:22"]
        self._relative, self._feed = relative, feed
        if motion is not None:
            self._motion = motion
        if not axes:
            return ["ok"]
        target = self._planned.copy()
        for axis, value in axes.items():
            target[axis] = target[axis] + value if relative else value
        if not np.all(np.isfinite(target)):
            return ["error:33"]
        if self.settings[20]:
            outside = (target < -1e-6) | (target > self.physics.config.max_travel_mm + 1e-6)
            if np.any(outside):
                return self._soft_limit(now)
        rate = self.physics.config.max_rate_mm_min if mode == 0 else feed
        self._planned = target
        if self._state == "Idle":
            self._move_end_s = self.physics.start_move(now, target, rate)
            self._state = "Run"
            self._last_t = now
        else:
            self._queue.append((target, rate))
        return ["ok"]

    def _soft_limit(self, now: float) -> list[str]:
        # grbl: feed hold to keep position, then the critical alarm; the line gets no `ok`.
        if self._state in ("Run", "Hold"):
            self.physics.hold(now)
        self._queue.clear()
        self._set_alarm(2, critical=True)
        return ["ALARM:2", "[MSG:Reset to continue]"]

    # -- replies and their faults --------------------------------------------------------

    def _reply(self, lines: list[str]) -> bytes:
        if not lines:
            return b""
        if self._random_rate and self._fault_rng.random() < self._random_rate:
            kind = self._random_kinds[int(self._fault_rng.integers(len(self._random_kinds)))]
            if kind == "no_answer":
                return b""
            return self._garbage_bytes()
        if self._no_answer > 0:
            self._no_answer -= 1
            return b""
        if self._garbage > 0:
            self._garbage -= 1
            return self._garbage_bytes()
        return "".join(line + "\r\n" for line in lines).encode()

    def _garbage_bytes(self) -> bytes:
        noise = self._fault_rng.integers(0, 256, size=int(self._fault_rng.integers(3, 12)), dtype=np.uint8)
        # Never a realtime byte or a line end inside the noise, then one line end: one bad line.
        cleaned = bytes(b for b in noise.tobytes() if b not in (0x0A, 0x0D))
        return (cleaned or b"\xff") + b"\r\n"


def _split_words(line: str) -> list[tuple[str, str]] | str:
    """G-code words (letter, number text), or the grbl error for a malformed line."""
    words, pos = [], 0
    while pos < len(line):
        letter = line[pos]
        if not letter.isalpha():
            return "error:1"   # expected a command letter
        number = _NUMBER_RE.match(line, pos + 1)
        if number is None:
            return "error:2"   # bad number format
        words.append((letter, number.group(0)))
        pos = number.end()
    return words


def make_standalone_twin(seed: int, clock: SimClock) -> GrblTwin:
    """A twin with the default physics (Table 5.1 errors seeded by `seed`), for `mothership twin linear`."""
    physics = LinearAxesPhysics(LinearPhysicsConfig(), seed=seed)
    return GrblTwin(physics, clock, fault_seed=seed + 1)
