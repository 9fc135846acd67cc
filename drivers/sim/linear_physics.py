"""Ground truth of the four linear axes (thesis §2.1.3–2.1.4, Table 5.1) as a function of clock time.

Each arm's forearm is driven by a stepper through a rack. There are two mechanical limit
switches (one below home, one past the far end of travel) and an optical home switch; the
home switch's edge defines 0 of the true frame, and travel runs 0..max_travel_mm.

Two positions are kept per axis:

* the machine position — what the controller counts from its steps (grbl's `MPos`);
* the true position — where the forearm really is (`positions_mm(t_s)`, read by the world).

They differ by a zero offset (the power-up position until the axis is homed; the homing stop
after) and by the move error of Table 5.1: every move of an axis lands at
`commanded + zero + e`, `e ~ N(mean_n, σ_n)` drawn fresh (seeded) for that move. The thesis
measured this error by moving each axis from home in 15 mm steps (§5.1) and reads it as a
per-move offset (§6.1, "a mean offset of just half a millimetre"), so the error does not
scale with the distance and does not accumulate from move to move. An axis that is not
commanded keeps its error (a stepper holds its step; no backlash, §5.1).

Motion is trapezoidal (`core.motion_profile.TrapezoidalProfile`) along the straight line
of a coordinated move, at the commanded feed limited by each axis's maximum rate and
acceleration (as grbl's planner does, without blending between moves). A feed hold
decelerates along the line and a resume continues to the same target. Positions are pure
functions of time: a move is a list of segments, each a path profile started at t0.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from core.motion_profile import TrapezoidalProfile

N_AXES = 4

#: Table 5.1: mean and standard deviation of the move error of linear axes 1–4 (mm).
TABLE_5_1_MEAN_MM = (-0.083, 0.001, 0.035, 0.513)
TABLE_5_1_SIGMA_MM = (0.126, 0.068, 0.113, 0.239)


@dataclass(frozen=True)
class LinearPhysicsConfig:
    """Geometry and dynamics of the four identical linear axes (mm, mm/min, mm/s²).

    The thesis gives neither the travel nor the speeds; 160 mm covers its ten 15 mm steps
    from home (§5.1). The limit switches sit just outside the travel (tabs on the forearm).
    """

    max_travel_mm: float = 160.0
    min_limit_mm: float = -3.0
    max_limit_mm: float = 163.0
    acceleration_mm_s2: float = 500.0
    max_rate_mm_min: float = 3000.0
    seek_rate_mm_min: float = 1500.0
    locate_rate_mm_min: float = 100.0
    pulloff_mm: float = 2.0
    error_mean_mm: tuple[float, ...] = TABLE_5_1_MEAN_MM
    error_sigma_mm: tuple[float, ...] = TABLE_5_1_SIGMA_MM
    home_repeatability_mm: float = 0.01
    power_up_positions_mm: tuple[float, ...] = (40.0, 40.0, 40.0, 40.0)

    def __post_init__(self) -> None:
        for name in ("error_mean_mm", "error_sigma_mm", "power_up_positions_mm"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != N_AXES or not all(math.isfinite(v) for v in value):
                raise ValueError(f"{name}: expected 4 finite values (arms 1–4), got {value}")
            object.__setattr__(self, name, value)
        if not self.min_limit_mm < 0.0 < self.max_travel_mm < self.max_limit_mm:
            raise ValueError("limits: need min_limit_mm < 0 (home) < max_travel_mm < max_limit_mm")
        for name in ("acceleration_mm_s2", "max_rate_mm_min", "seek_rate_mm_min", "locate_rate_mm_min", "pulloff_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0")


# -- path profiles: distance s along a move's line as a function of τ = t - t0 -------------

class _RestToRest:
    def __init__(self, distance: float, speed: float, acceleration: float) -> None:
        self.acceleration = acceleration
        self._p = TrapezoidalProfile(distance, speed, acceleration) if distance > 0 else None
        self.duration_s = self._p.duration_s if self._p else 0.0

    def s(self, tau: float) -> float:
        return self._p.position_at(tau) if self._p else 0.0

    def speed(self, tau: float) -> float:
        return self._p.speed_at(tau) if self._p else 0.0


class _Stopping:
    """Decelerating from v0 at a constant rate to rest, never past `cap` (a feed hold)."""

    def __init__(self, v0: float, acceleration: float, cap: float) -> None:
        self.v0, self.acceleration = v0, acceleration
        self.stop_distance = min(v0 * v0 / (2.0 * acceleration), cap)
        self.duration_s = v0 / acceleration if v0 > 0 else 0.0

    def s(self, tau: float) -> float:
        t = min(max(tau, 0.0), self.duration_s)
        return min(self.v0 * t - 0.5 * self.acceleration * t * t, self.stop_distance)

    def speed(self, tau: float) -> float:
        return max(0.0, self.v0 - self.acceleration * tau) if 0 <= tau < self.duration_s else 0.0


_AT_REST = _RestToRest(0.0, 1.0, 1.0)


@dataclass
class _Segment:
    """One axis's part of a move: from (cmd0, true0) toward (cmd1, true1) along a shared profile."""

    t0: float
    cmd0: float
    cmd1: float
    true0: float
    true1: float
    profile: object = _AT_REST
    length: float = 0.0           # path length of the whole (group) move this segment belongs to
    kind: str = "rest"            # "rest", "move", "hold", "home"
    feed_mm_min: float = 0.0
    group: int = 0

    def fraction(self, t: float) -> float:
        if self.length <= 0.0:
            return 1.0
        return min(1.0, self.profile.s(t - self.t0) / self.length)

    def cmd(self, t: float) -> float:
        return self.cmd0 + self.fraction(t) * (self.cmd1 - self.cmd0)

    def true(self, t: float) -> float:
        return self.true0 + self.fraction(t) * (self.true1 - self.true0)

    def end_s(self) -> float:
        return self.t0 + self.profile.duration_s

    def cmd_speed(self, t: float) -> float:
        if self.length <= 0.0:
            return 0.0
        return self.profile.speed(t - self.t0) * (self.cmd1 - self.cmd0) / self.length


@dataclass(frozen=True)
class HomingPlan:
    """When a homing cycle ends, and whether (and when, with which grbl alarm) it fails."""

    end_s: float
    failure_s: float | None = None
    failure_alarm: int | None = None
    failed_axis: int | None = None


@dataclass
class _AxisState:
    timeline: list[_Segment] = field(default_factory=list)
    zero_offset_mm: float = 0.0   # true − machine at rest, without the move error
    move_error_mm: float = 0.0    # the Table 5.1 error of the last move
    home_sensor: str = "ok"       # "ok", "dead" (never active), "stuck" (always active)


class LinearAxesPhysics:
    """True and machine positions of the four linear axes as functions of clock time."""

    def __init__(self, config: LinearPhysicsConfig | None = None, *, seed: int = 0,
                 rng: np.random.Generator | None = None) -> None:
        self.config = config or LinearPhysicsConfig()
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._timeline_version = 0  # bumped whenever a command re-plans an axis
        self._last_pins: tuple[float, int, tuple[bool, ...]] = (math.nan, -1, ())
        self._group_counter = 0
        self._axes = []
        for i in range(N_AXES):
            start = self.config.power_up_positions_mm[i]
            axis = _AxisState(zero_offset_mm=start)
            axis.timeline.append(_Segment(-math.inf, 0.0, 0.0, start, start))
            self._axes.append(axis)

    # -- the world's interface (keep exactly) ------------------------------------------------

    def positions_mm(self, t_s: float) -> np.ndarray:
        """(4,) true positions of arms 1–4 in mm from the home switch edge, at clock time t_s."""
        with self._lock:
            return np.array([self._segment(i, t_s).true(t_s) for i in range(N_AXES)])

    def is_moving(self, t_s: float) -> bool:
        with self._lock:
            return any(self._segment(i, t_s).end_s() > t_s for i in range(N_AXES))

    # -- what the controller sees ------------------------------------------------------------

    def machine_positions_mm(self, t_s: float) -> np.ndarray:
        """(4,) step-counted positions (grbl's MPos), in mm."""
        with self._lock:
            return np.array([self._segment(i, t_s).cmd(t_s) for i in range(N_AXES)])

    def machine_speed_mm_min(self, t_s: float) -> float:
        with self._lock:
            return 60.0 * float(np.linalg.norm([self._segment(i, t_s).cmd_speed(t_s) for i in range(N_AXES)]))

    def motion_end_s(self) -> float:
        """Clock time at which every planned motion has finished."""
        with self._lock:
            return max(axis.timeline[-1].end_s() for axis in self._axes)

    def limit_pins(self, t_s: float) -> tuple[bool, ...]:
        x = self.positions_mm(t_s)
        return tuple(bool(v <= self.config.min_limit_mm or v >= self.config.max_limit_mm) for v in x)

    def home_pins(self, t_s: float) -> tuple[bool, ...]:
        x = self.positions_mm(t_s)
        return tuple(self._home_active(i, float(x[i])) for i in range(N_AXES))

    def set_home_sensor_fault(self, axis: int, fault: str) -> None:
        """Break an optical home sensor: "dead" (never active), "stuck" (always active) or "ok"."""
        if fault not in ("ok", "dead", "stuck"):
            raise ValueError(f"fault: expected 'ok', 'dead' or 'stuck', got {fault!r}")
        with self._lock:
            self._axes[axis].home_sensor = fault

    def first_limit_entry(self, t_from_s: float, t_to_s: float) -> tuple[float, int] | None:
        """The first time in (t_from, t_to] an axis enters a limit switch zone, and the axis."""
        with self._lock:
            # The twin asks at every clock instant while an axis moves, each time from the instant it
            # last asked: the pins then are the last answer's, unless a command re-planned since.
            cached_t, cached_version, cached_pins = self._last_pins
            before = (cached_pins if cached_t == t_from_s and cached_version == self._timeline_version
                      else self.limit_pins(t_from_s))
            after = self.limit_pins(t_to_s)
            self._last_pins = (t_to_s, self._timeline_version, after)
            entering = [i for i in range(N_AXES) if after[i] and not before[i]]
            if not entering:
                return None
            best: tuple[float, int] | None = None
            for i in entering:
                lo, hi = t_from_s, t_to_s
                for _ in range(40):  # bisection: the zone is entered once within a poll interval
                    mid = 0.5 * (lo + hi)
                    if self.limit_pins(mid)[i]:
                        hi = mid
                    else:
                        lo = mid
                if best is None or hi < best[0]:
                    best = (hi, i)
            return best

    # -- commands (from the twin) ------------------------------------------------------------

    def start_move(self, t_s: float, targets_mm: np.ndarray, feed_mm_min: float) -> float:
        """Plan a coordinated move of the machine positions to `targets_mm` (4,); returns its end time.

        Axes whose target differs from their position draw a fresh Table 5.1 error.
        """
        with self._lock:
            targets = np.asarray(targets_mm, dtype=np.float64).reshape(N_AXES)
            cmd_now = self.machine_positions_mm(t_s)
            true_targets = {}
            for i in range(N_AXES):
                if abs(targets[i] - cmd_now[i]) > 1e-9:
                    axis = self._axes[i]
                    axis.move_error_mm = float(self.rng.normal(self.config.error_mean_mm[i],
                                                               self.config.error_sigma_mm[i]))
                    true_targets[i] = targets[i] + axis.zero_offset_mm + axis.move_error_mm
            return self._plan_line(t_s, {i: float(targets[i]) for i in true_targets}, true_targets, feed_mm_min)

    def hold(self, t_s: float) -> float:
        """Feed hold: decelerate every moving axis along its line; returns when all are at rest."""
        with self._lock:
            end = t_s
            done_groups: dict[int, _Stopping] = {}
            for i in range(N_AXES):
                seg = self._segment(i, t_s)
                if seg.kind not in ("move", "hold") or seg.end_s() <= t_s:
                    continue
                s_now = seg.profile.s(t_s - seg.t0)
                remaining = max(0.0, seg.length - s_now)
                if seg.group not in done_groups:
                    done_groups[seg.group] = _Stopping(seg.profile.speed(t_s - seg.t0), seg.profile.acceleration, remaining)
                profile = done_groups[seg.group]
                self._replace_from(i, t_s, _Segment(
                    t_s, seg.cmd(t_s), seg.cmd1, seg.true(t_s), seg.true1, profile, remaining,
                    "hold", seg.feed_mm_min, seg.group))
                end = max(end, t_s + profile.duration_s)
            return end

    def resume(self, t_s: float) -> float:
        """Continue held moves to their targets at their feed; returns the new end time."""
        with self._lock:
            cmd_targets, true_targets, feed = {}, {}, 0.0
            for i in range(N_AXES):
                seg = self._segment(i, t_s)
                if seg.kind == "hold" and abs(seg.cmd1 - seg.cmd(t_s)) > 1e-12:
                    cmd_targets[i], true_targets[i] = seg.cmd1, seg.true1
                    feed = seg.feed_mm_min
            if not cmd_targets:
                return t_s
            return self._plan_line(t_s, cmd_targets, true_targets, feed)

    def hard_stop(self, t_s: float, axes: list[int] | None = None) -> None:
        """Stop at once where the axes are (a reset or a limit switch: steps stop, no deceleration)."""
        with self._lock:
            for i in range(N_AXES) if axes is None else axes:
                seg = self._segment(i, t_s)
                cmd, true = seg.cmd(t_s), seg.true(t_s)
                if seg.kind == "home":
                    # An interrupted homing cycle set no new zero: the offset is what the steps say.
                    self._axes[i].zero_offset_mm, self._axes[i].move_error_mm = true - cmd, 0.0
                else:
                    self._axes[i].move_error_mm = true - cmd - self._axes[i].zero_offset_mm
                self._replace_from(i, t_s, _Segment(t_s, cmd, cmd, true, true))

    def power_cycle(self, t_s: float) -> None:
        """The controller loses power: the arms stop where they are and the step count restarts at 0."""
        with self._lock:
            for i in range(N_AXES):
                true = self._segment(i, t_s).true(t_s)
                self._axes[i].zero_offset_mm, self._axes[i].move_error_mm = true, 0.0
                self._replace_from(i, t_s, _Segment(t_s, 0.0, 0.0, true, true))

    def start_homing(self, t_s: float, axes: list[int]) -> HomingPlan:
        """Plan the homing cycle of `axes` (simultaneously), as grbl runs it against the optical switch.

        seek (fast) toward the switch → overshoot → pull off → locate (slow) → machine zero.
        A sensor that never triggers seeks 1.5 × travel (and may meet the min limit switch:
        the twin sees that); one that never clears fails the pull-off (grbl ALARM:8).
        """
        with self._lock:
            c = self.config
            a = c.acceleration_mm_s2
            seek_v, locate_v = c.seek_rate_mm_min / 60.0, c.locate_rate_mm_min / 60.0
            plan_end, failure = t_s, None
            for i in axes:
                seg = self._segment(i, t_s)
                x, m = seg.true(t_s), seg.cmd(t_s)
                offset = x - m
                sensor = self._axes[i].home_sensor
                legs: list[tuple[float, float]] = []
                fail_code = None
                if sensor == "stuck":
                    legs, fail_code = [(x + c.pulloff_mm, seek_v)], 8
                elif sensor == "dead":
                    legs, fail_code = [(x - 1.5 * c.max_travel_mm, seek_v)], 9
                else:
                    if not self._home_active(i, x):
                        overshoot = min(seek_v * seek_v, a * max(x, 0.0)) / (2.0 * a)
                        legs.append((-overshoot, seek_v))
                    home_stop = -abs(float(self.rng.normal(0.0, c.home_repeatability_mm)))
                    legs += [(c.pulloff_mm, seek_v), (home_stop, locate_v)]
                group = self._new_group()
                t, pos = t_s, x
                new_segments = []
                for target, speed in legs:
                    profile = _RestToRest(abs(target - pos), speed, a)
                    new_segments.append(_Segment(t, pos - offset, target - offset, pos, target, profile,
                                                 abs(target - pos), "home", speed * 60.0, group))
                    t += profile.duration_s
                    pos = target
                if fail_code is None:
                    new_segments.append(_Segment(t, 0.0, 0.0, pos, pos))   # machine zero at the switch
                    self._axes[i].zero_offset_mm = pos
                    self._axes[i].move_error_mm = 0.0
                elif failure is None or t < failure[0]:
                    failure = (t, fail_code, i)
                self._replace_from(i, t_s, new_segments[0])
                self._axes[i].timeline.extend(new_segments[1:])
                plan_end = max(plan_end, t)
            if failure is not None:
                return HomingPlan(plan_end, failure[0], failure[1], failure[2])
            return HomingPlan(plan_end)

    # -- internals -----------------------------------------------------------------------

    def _home_active(self, axis: int, true_mm: float) -> bool:
        # The optical vane covers the sensor on the home side of the edge (x ≤ 0).
        sensor = self._axes[axis].home_sensor
        return sensor == "stuck" or (sensor == "ok" and true_mm <= 0.0)

    def _segment(self, axis: int, t_s: float) -> _Segment:
        timeline = self._axes[axis].timeline
        for seg in reversed(timeline):
            if seg.t0 <= t_s:
                return seg
        return timeline[0]

    def _replace_from(self, axis: int, t_s: float, segment: _Segment) -> None:
        """Drop what was planned after t_s (and history before the segment in force), then append."""
        timeline = self._axes[axis].timeline
        kept = [seg for seg in timeline if seg.t0 <= t_s]
        self._axes[axis].timeline = kept[-1:] + [segment]
        self._timeline_version += 1

    def _new_group(self) -> int:
        self._group_counter += 1
        return self._group_counter

    def _plan_line(self, t_s: float, cmd_targets: dict[int, float], true_targets: dict[int, float],
                   feed_mm_min: float) -> float:
        if not cmd_targets:
            return t_s
        c = self.config
        cmd_now = self.machine_positions_mm(t_s)
        true_now = self.positions_mm(t_s)
        delta = np.array([cmd_targets.get(i, cmd_now[i]) - cmd_now[i] for i in range(N_AXES)])
        length = float(np.linalg.norm(delta))
        if length <= 1e-12:
            # Only the error changed (a zero-length command): settle at once.
            for i, true in true_targets.items():
                self._replace_from(i, t_s, _Segment(t_s, cmd_now[i], cmd_now[i], true, true))
            return t_s
        unit = np.abs(delta) / length
        moving = unit > 0
        # grbl's planner: no axis faster than its max rate or accelerating harder than its limit.
        speed = min(feed_mm_min / 60.0, float(np.min(c.max_rate_mm_min / 60.0 / unit[moving])))
        accel = float(np.min(c.acceleration_mm_s2 / unit[moving]))
        profile = _RestToRest(length, speed, accel)
        group = self._new_group()
        for i in cmd_targets:
            self._replace_from(i, t_s, _Segment(t_s, cmd_now[i], cmd_targets[i], true_now[i], true_targets[i],
                                                profile, length, "move", feed_mm_min, group))
        return t_s + profile.duration_s
