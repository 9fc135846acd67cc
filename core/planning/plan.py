"""A plan as data: steps with device targets, phases, start times and durations, and its validator.

The executor (server side) runs a `Plan` step by step: a step starts when all of its
predecessors (`after`) have ended, plus its `delay_s`; `start_s` is that time as planned (from
the plan's `t0_s`), `duration_s` what the step takes on the devices (trapezoidal profiles,
`core.planning.durations`). Phases follow the executor's states (issue 5): retrieving,
waiting_for_teats, approaching, positioning, applying, releasing, retracting.

Device targets (frames and units of core/effector.py):
- `RobotMove`: the flange pose `T_robot_flange` (4, 4) to end at, through `waypoints` (each a
  (4, 4) pose, visited in order, one straight-line move each, rest to rest), at `speed_mm_s`
  of the class `speed` ("fast" | "slow" | "transfer": only wholly outside the cow's zone,
  core/planning/transfer.py).
- `LinearMove`: linear travel x_Ln (4,) mm from home, one coordinated move of all four axes.
- `ServoMove`: revolute angles θ_n (4,) rad of eq. 2.1 (the effector's joint angle, the same as
  `Placement.theta_rad`) for the axes in `axes` (0..3 = arm 1..4); the others keep theirs.
  The executor converts θ to its drive's zero if the home sensor is not at θ = 0.
- `RobotTrack`: follow the moving stall (a rotary platform) — a chain of short straight-line
  segments (`TrackSegment`), each sent as its own MOVEL at `start_offset_s` after the step's start
  with its own `speed_mm_s`, rest to rest, ending at its robot-frame pose `T_robot_flange`; each
  segment also carries `T_stall_flange`, the same pose relative to the stall (the cow's frame at
  the plan's t0), and `stall_time_s`, the clock time at which that stall-relative pose is meant.
  An executor that knows the stall's pose live may re-map `T_stall_flange` at `stall_time_s`;
  one that does not sends `T_robot_flange` (the prediction). See core/planning/mothership.py.
- `SetOutputs`: digital outputs {name: on} (vacuum_pad_1..4), then `duration_s` of settling.
- `CheckAttachment`: read which cups attached; `Wait`: nothing moves for `duration_s`.

`validate(plan, workspace, constants=..., limits=...)` refuses a plan, with the reasons, that
would command the robot outside its workspace box (every waypoint and tracking segment), send a
tracking segment before the previous one ends or faster than the fast limit, track a stall the
plan's legs band does not follow, let a tracking move stray out of the moving legs band (the band
moves with the predicted cow; the segments' rest-to-rest profiles are sampled against it),
raise the cups above the lowest tip + insertion (stroke − clearance) while under the cow, unfold the arms inside the legs band,
drive a joint outside its limits, run two steps on one device at once, or whose durations
are not those of the profiles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from core.effector import EffectorConstants
from core.motion_profile import TrapezoidalProfile
from core.planning.durations import (
    linear_move_duration_s,
    linear_path_limits,
    profile_fraction,
    segment_length_mm,
    servo_move_duration_s,
)
from core.planning.envelope import LegsEnvelope, envelope_violations, folded_front_extent_mm
from core.planning.limits import MotionLimits
from core.validation import as_array, as_finite_scalar, as_transform

__all__ = [
    "PHASES",
    "RobotMove",
    "TrackSegment",
    "RobotTrack",
    "LinearMove",
    "ServoMove",
    "SetOutputs",
    "CheckAttachment",
    "Wait",
    "Step",
    "DeviceState",
    "Plan",
    "PlanCheck",
    "validate",
    "sample_states",
    "sample_times",
    "envelope_reasons",
    "resolve_start_times",
    "track_segment_ends_s",
    "tracking_lag_mm",
]

PHASES = ("retrieving", "waiting_for_teats", "approaching", "positioning", "applying", "releasing", "retracting")
Phase = Literal["retrieving", "waiting_for_teats", "approaching", "positioning", "applying", "releasing", "retracting"]

_TOL_S = 1e-6
_TOL_MM = 1e-6
_TOL_RAD = 1e-9


def _frozen_array(name: str, value: ArrayLike, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
    array = as_array(name, value, shape).copy()
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class RobotMove:
    T_robot_flange: NDArray[np.float64]
    speed: Literal["fast", "slow", "transfer"]
    speed_mm_s: float
    waypoints: tuple[NDArray[np.float64], ...] = ()

    def __post_init__(self) -> None:
        T = as_transform("T_robot_flange", self.T_robot_flange).copy()
        T.flags.writeable = False
        object.__setattr__(self, "T_robot_flange", T)
        if self.speed not in ("fast", "slow", "transfer"):  # transfer: away from the cow (core/planning/transfer.py)
            raise ValueError(f"speed: expected 'fast', 'slow' or 'transfer', got {self.speed!r}")
        object.__setattr__(self, "speed_mm_s", as_finite_scalar("speed_mm_s", self.speed_mm_s, positive=True))
        points = []
        for i, W in enumerate(self.waypoints):
            W = as_transform(f"waypoints[{i}]", W).copy()
            W.flags.writeable = False
            points.append(W)
        object.__setattr__(self, "waypoints", tuple(points))

    @property
    def path(self) -> tuple[NDArray[np.float64], ...]:
        """Every pose the robot is sent to, in order: the waypoints, then the target."""
        return self.waypoints + (self.T_robot_flange,)


@dataclass(frozen=True, eq=False)
class TrackSegment:
    """One MOVEL of a tracking move: sent `start_offset_s` after the step starts, at `speed_mm_s`,
    to `T_robot_flange` (4, 4); `T_stall_flange` (4, 4) is that pose relative to the stall at clock
    time `stall_time_s` (the segment's planned end)."""

    T_robot_flange: NDArray[np.float64]
    speed_mm_s: float
    start_offset_s: float
    T_stall_flange: NDArray[np.float64]
    stall_time_s: float

    def __post_init__(self) -> None:
        for key in ("T_robot_flange", "T_stall_flange"):
            T = as_transform(key, getattr(self, key)).copy()
            T.flags.writeable = False
            object.__setattr__(self, key, T)
        object.__setattr__(self, "speed_mm_s", as_finite_scalar("speed_mm_s", self.speed_mm_s, positive=True))
        offset = as_finite_scalar("start_offset_s", self.start_offset_s)
        if offset < 0:
            raise ValueError(f"start_offset_s: must be >= 0, got {offset}")
        object.__setattr__(self, "start_offset_s", offset)
        object.__setattr__(self, "stall_time_s", as_finite_scalar("stall_time_s", self.stall_time_s))


@dataclass(frozen=True, eq=False)
class RobotTrack:
    """Follow the stall: `segments` (at least one) run in order, each rest to rest (module docstring).

    `relative_speed_mm_s`: the planned speed relative to the stall (0 for holding still under the
    cow), for reports. The move is of the "fast" class: no segment may exceed the fast limit.
    """

    segments: tuple[TrackSegment, ...]
    relative_speed_mm_s: float = 0.0

    speed = "fast"

    def __post_init__(self) -> None:
        segments = tuple(self.segments)
        if not segments or not all(isinstance(s, TrackSegment) for s in segments):
            raise ValueError("segments: expected a non-empty sequence of TrackSegment")
        object.__setattr__(self, "segments", segments)
        object.__setattr__(self, "relative_speed_mm_s", as_finite_scalar("relative_speed_mm_s", self.relative_speed_mm_s))

    @property
    def T_robot_flange(self) -> NDArray[np.float64]:
        """The last segment's pose (where the robot ends)."""
        return self.segments[-1].T_robot_flange

    @property
    def path(self) -> tuple[NDArray[np.float64], ...]:
        return tuple(s.T_robot_flange for s in self.segments)

    @property
    def speed_mm_s(self) -> float:
        """The fastest segment's speed."""
        return max(s.speed_mm_s for s in self.segments)


@dataclass(frozen=True, eq=False)
class LinearMove:
    targets_mm: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets_mm", _frozen_array("targets_mm", self.targets_mm, (4,)))


@dataclass(frozen=True, eq=False)
class ServoMove:
    targets_rad: NDArray[np.float64]
    axes: tuple[int, ...] = (0, 1, 2, 3)

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets_rad", _frozen_array("targets_rad", self.targets_rad, (4,)))
        axes = tuple(self.axes)
        if not axes or len(set(axes)) != len(axes) or any(
                isinstance(a, bool) or not isinstance(a, (int, np.integer)) or not 0 <= a < 4 for a in axes):
            raise ValueError(f"axes: expected distinct indices 0..3 (arms 1–4), got {self.axes!r}")
        object.__setattr__(self, "axes", tuple(int(a) for a in axes))


@dataclass(frozen=True)
class SetOutputs:
    outputs: Mapping[str, bool]

    def __post_init__(self) -> None:
        if not isinstance(self.outputs, Mapping) or not self.outputs:
            raise ValueError("outputs: expected a non-empty mapping {output name: bool}")
        for name, value in self.outputs.items():
            if not isinstance(name, str) or not isinstance(value, bool):
                raise ValueError(f"outputs: expected {{str: bool}}, got {name!r}: {value!r}")
        object.__setattr__(self, "outputs", dict(self.outputs))


@dataclass(frozen=True)
class CheckAttachment:
    """Read which cups attached (cup sensors, or the world in simulation)."""


@dataclass(frozen=True)
class Wait:
    reason: str = ""


Action = Union[RobotMove, RobotTrack, LinearMove, ServoMove, SetOutputs, CheckAttachment, Wait]
_ACTIONS = (RobotMove, RobotTrack, LinearMove, ServoMove, SetOutputs, CheckAttachment, Wait)


@dataclass(frozen=True)
class Step:
    """One step: starts `delay_s` after the last of `after` ends (or the plan start), lasts `duration_s`."""

    name: str
    phase: Phase
    action: Action
    duration_s: float
    after: tuple[str, ...] = ()
    delay_s: float = 0.0
    start_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("name: a step needs a non-empty name")
        if self.phase not in PHASES:
            raise ValueError(f"phase: {self.phase!r} is not one of {', '.join(PHASES)}")
        if not isinstance(self.action, _ACTIONS):
            raise ValueError(f"action: unknown action type {type(self.action).__name__}")
        for key in ("duration_s", "delay_s"):
            value = as_finite_scalar(key, getattr(self, key))
            if value < 0:
                raise ValueError(f"{key}: must be >= 0, got {value}")
            object.__setattr__(self, key, value)
        object.__setattr__(self, "start_s", as_finite_scalar("start_s", self.start_s))
        object.__setattr__(self, "after", tuple(self.after))

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def devices(self) -> tuple[str, ...]:
        """The devices the step occupies (no two steps may use one at the same time)."""
        a = self.action
        if isinstance(a, (RobotMove, RobotTrack)):
            return ("robot",)
        if isinstance(a, LinearMove):
            return ("linear",)
        if isinstance(a, ServoMove):
            return tuple(f"servo{i + 1}" for i in a.axes)
        if isinstance(a, (SetOutputs, CheckAttachment)):
            return ("io",)
        return ()


@dataclass(frozen=True, eq=False)
class DeviceState:
    """Where the devices are: T_robot_flange (4, 4), x_L_mm (4,), theta_rad (4,)."""

    T_robot_flange: NDArray[np.float64]
    x_L_mm: NDArray[np.float64]
    theta_rad: NDArray[np.float64]

    def __post_init__(self) -> None:
        T = as_transform("T_robot_flange", self.T_robot_flange).copy()
        T.flags.writeable = False
        object.__setattr__(self, "T_robot_flange", T)
        object.__setattr__(self, "x_L_mm", _frozen_array("x_L_mm", self.x_L_mm, (4,)))
        object.__setattr__(self, "theta_rad", _frozen_array("theta_rad", self.theta_rad, (4,)))


@dataclass(frozen=True, eq=False)
class Plan:
    """Steps (start times resolved) from `initial`, starting at clock time t0_s.

    reasons: why no plan could be made (unreachable placement, ...): then `steps` is empty.
    envelope: the legs band the plan must respect (None before the cow is known).
    ceiling_flange_z_mm: the highest flange z allowed while the effector is under the cow
    (lowest tip − clearance + stroke − cup rim height), None before the teats are known.
    info: what the plan was built from (placement, teats, schedule, ...), for reports.
    """

    name: str
    steps: tuple[Step, ...]
    initial: DeviceState
    t0_s: float = 0.0
    reasons: tuple[str, ...] = ()
    envelope: LegsEnvelope | None = None
    ceiling_flange_z_mm: float | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.reasons

    @property
    def end_s(self) -> float:
        return max((s.end_s for s in self.steps), default=self.t0_s)

    @property
    def duration_s(self) -> float:
        return self.end_s - self.t0_s

    def step(self, name: str) -> Step:
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(f"no step named {name!r}; steps: {', '.join(s.name for s in self.steps)}")

    def final_state(self) -> DeviceState:
        T, x_L, theta = _final_targets(self.initial, self.steps)
        return DeviceState(T, x_L, theta)


def resolve_start_times(steps: Sequence[Step], t0_s: float = 0.0) -> tuple[Step, ...]:
    """The steps with start_s = max(end of `after`, t0_s) + delay_s; `after` must name earlier steps."""
    ends: dict[str, float] = {}
    out = []
    for step in steps:
        missing = [a for a in step.after if a not in ends]
        if missing:
            raise ValueError(f"step {step.name!r}: predecessor {missing[0]!r} is not an earlier step")
        start = max([t0_s] + [ends[a] for a in step.after]) + step.delay_s
        resolved = Step(step.name, step.phase, step.action, step.duration_s, step.after, step.delay_s, start)
        ends[step.name] = resolved.end_s
        out.append(resolved)
    return tuple(out)


def _final_targets(initial: DeviceState, steps: Sequence[Step]):
    T = np.array(initial.T_robot_flange)
    x_L = np.array(initial.x_L_mm)
    theta = np.array(initial.theta_rad)
    for step in sorted(steps, key=lambda s: s.start_s):
        a = step.action
        if isinstance(a, (RobotMove, RobotTrack)):
            T = np.array(a.T_robot_flange)
        elif isinstance(a, LinearMove):
            x_L = np.array(a.targets_mm)
        elif isinstance(a, ServoMove):
            for i in a.axes:
                theta[i] = a.targets_rad[i]
    return T, x_L, theta


def track_segment_ends_s(start: NDArray, track: RobotTrack, limits: MotionLimits) -> list[tuple[float, float]]:
    """(start offset, end offset) of each segment of a tracking move from `start` (its profile)."""
    out, current = [], start
    for seg in track.segments:
        length = segment_length_mm(current, seg.T_robot_flange, limits.robot_rotation_radius_mm)
        duration = TrapezoidalProfile(length, seg.speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
        out.append((seg.start_offset_s, seg.start_offset_s + duration))
        current = seg.T_robot_flange
    return out


# --------------------------------------------------------------------------------------
# Where everything is over time (the same motion laws as the twins)
# --------------------------------------------------------------------------------------


def _motion_duration_s(step: Step, before: tuple[NDArray, NDArray, NDArray], limits: MotionLimits) -> float | None:
    """Duration the devices take for the step's motion from `before`; None for non-motions."""
    T, x_L, theta = before
    a = step.action
    if isinstance(a, RobotMove):
        total, current = 0.0, T
        for pose in a.path:
            length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
            total += TrapezoidalProfile(length, a.speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
            current = pose
        return total
    if isinstance(a, RobotTrack):
        return track_segment_ends_s(T, a, limits)[-1][1]
    if isinstance(a, LinearMove):
        return linear_move_duration_s(x_L, a.targets_mm, limits.linear_speed_mm_s, limits.linear_acceleration_mm_s2)
    if isinstance(a, ServoMove):
        idx = list(a.axes)
        return servo_move_duration_s(theta[idx], a.targets_rad[idx], limits.servo_speed_rad_s,
                                     limits.servo_acceleration_rad_s2)
    return None


def _slerp(R_a: NDArray, R_b: NDArray, u: NDArray) -> NDArray:
    """(N, 3, 3) orientations along the shortest rotation from R_a to R_b (as the twin's Slerp).

    Two yaw-only orientations (the planner's poses) are interpolated in yaw directly, which is
    the same curve as the slerp; anything else goes through scipy.
    """
    if abs(R_a[2, 2] - 1.0) < 1e-12 and abs(R_b[2, 2] - 1.0) < 1e-12:
        yaw_a = math.atan2(R_a[1, 0], R_a[0, 0])
        delta = math.remainder(math.atan2(R_b[1, 0], R_b[0, 0]) - yaw_a, 2.0 * math.pi)
        yaw = yaw_a + u * delta
        out = np.zeros((u.shape[0], 3, 3))
        out[:, 0, 0] = out[:, 1, 1] = np.cos(yaw)
        out[:, 1, 0] = np.sin(yaw)
        out[:, 0, 1] = -out[:, 1, 0]
        out[:, 2, 2] = 1.0
        return out
    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R_a, R_b])))(u).as_matrix()


def sample_states(plan: Plan, times_s: ArrayLike, limits: MotionLimits) -> tuple[NDArray, NDArray, NDArray]:
    """(T_robot_flange (N, 4, 4), x_L_mm (N, 4), theta_rad (N, 4)) at clock times (N,)."""
    t = np.atleast_1d(np.asarray(times_s, float))
    n = t.shape[0]
    T_out = np.broadcast_to(plan.initial.T_robot_flange, (n, 4, 4)).copy()
    x_out = np.broadcast_to(plan.initial.x_L_mm, (n, 4)).copy()
    th_out = np.broadcast_to(plan.initial.theta_rad, (n, 4)).copy()
    T_now = np.array(plan.initial.T_robot_flange)
    x_now = np.array(plan.initial.x_L_mm)
    th_now = np.array(plan.initial.theta_rad)
    for step in sorted(plan.steps, key=lambda s: s.start_s):
        a = step.action
        if isinstance(a, RobotMove):
            t_seg, current = step.start_s, T_now
            for pose in a.path:
                length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
                profile = TrapezoidalProfile(length, a.speed_mm_s, limits.robot_acceleration_mm_s2)
                mask = t >= t_seg
                if mask.any():
                    u = profile_fraction(profile, t[mask] - t_seg)
                    T_m = np.broadcast_to(np.eye(4), (u.shape[0], 4, 4)).copy()
                    T_m[:, :3, :3] = _slerp(current[:3, :3], pose[:3, :3], u)
                    T_m[:, :3, 3] = current[:3, 3] + u[:, None] * (pose[:3, 3] - current[:3, 3])
                    T_out[mask] = T_m
                t_seg += profile.duration_s
                current = np.array(pose)
            T_now = current
        elif isinstance(a, RobotTrack):
            current = T_now
            for seg in a.segments:
                t_seg = step.start_s + seg.start_offset_s
                pose = seg.T_robot_flange
                length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
                profile = TrapezoidalProfile(length, seg.speed_mm_s, limits.robot_acceleration_mm_s2)
                mask = t >= t_seg
                if mask.any():
                    u = profile_fraction(profile, t[mask] - t_seg)
                    T_m = np.broadcast_to(np.eye(4), (u.shape[0], 4, 4)).copy()
                    T_m[:, :3, :3] = _slerp(current[:3, :3], pose[:3, :3], u)
                    T_m[:, :3, 3] = current[:3, 3] + u[:, None] * (pose[:3, 3] - current[:3, 3])
                    T_out[mask] = T_m
                current = np.array(pose)
            T_now = current
        elif isinstance(a, LinearMove):
            length, speed, accel = linear_path_limits(x_now, a.targets_mm, limits.linear_speed_mm_s,
                                                      limits.linear_acceleration_mm_s2)
            mask = t >= step.start_s
            if mask.any():
                u = (profile_fraction(TrapezoidalProfile(length, speed, accel), t[mask] - step.start_s)
                     if length > 0 else np.ones(int(mask.sum())))
                x_out[mask] = x_now + u[:, None] * (a.targets_mm - x_now)
            x_now = np.array(a.targets_mm)
        elif isinstance(a, ServoMove):
            mask = t >= step.start_s
            for i in a.axes:
                d = float(a.targets_rad[i] - th_now[i])
                if mask.any():
                    u = profile_fraction(TrapezoidalProfile(abs(d), limits.servo_speed_rad_s,
                                                            limits.servo_acceleration_rad_s2), t[mask] - step.start_s)
                    th_out[mask, i] = th_now[i] + u * d
                th_now[i] = a.targets_rad[i]
    return T_out, x_out, th_out


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanCheck:
    ok: bool
    reasons: tuple[str, ...]

    def __bool__(self) -> bool:
        return self.ok


def _workspace_reason(workspace: Any, xyz: NDArray, where: str) -> str | None:
    for axis, value in zip("xyz", xyz):
        low, high = getattr(workspace, f"{axis}_min_mm"), getattr(workspace, f"{axis}_max_mm")
        if not value >= low - _TOL_MM:
            return f"{where}: robot target {axis} = {value:.1f} mm is below the workspace limit {axis}_min_mm = {low:.1f} mm"
        if not value <= high + _TOL_MM:
            return f"{where}: robot target {axis} = {value:.1f} mm is above the workspace limit {axis}_max_mm = {high:.1f} mm"
    return None


def sample_times(plan: Plan, dt_s: float) -> NDArray[np.float64]:
    """Regular samples every dt_s over the plan plus every step's start and end."""
    if not plan.steps:
        return np.array([plan.t0_s])
    grid = np.arange(plan.t0_s, plan.end_s + dt_s, dt_s)
    marks = [s.start_s for s in plan.steps] + [s.end_s for s in plan.steps]
    return np.unique(np.concatenate([grid, marks]))


def envelope_reasons(plan: Plan, constants: EffectorConstants, limits: MotionLimits,
                     window_s: tuple[float, float] | None = None, margin_mm: float = 0.0,
                     along_margin_mm: float = 0.0) -> list[str]:
    """The legs-band and ceiling rules checked on the sampled robot and arm state along the plan.

    window_s: only sample clock times in [start, end] (the planner's search looks at the part it
    moves); margin_mm / along_margin_mm: narrow the envelope / lengthen the band by this much (the
    planner keeps margins so that the validator, sampling at other instants, still passes).
    """
    if plan.envelope is None and plan.ceiling_flange_z_mm is None:
        return []
    t = sample_times(plan, limits.envelope_sample_dt_s)
    if window_s is not None:
        t = t[(t >= window_s[0] - _TOL_S) & (t <= window_s[1] + _TOL_S)]
        if t.size == 0:
            return []
    T, x_L, theta = sample_states(plan, t, limits)
    reasons = []
    if plan.envelope is not None:
        bad, worst = envelope_violations(plan.envelope, constants, T, x_L, theta, margin_mm=margin_mm,
                                         along_margin_mm=along_margin_mm, times_s=t)
        if bad.any():
            i = int(np.argmax(bad))
            step = _step_at(plan, float(t[i]))
            tracking = any(isinstance(s.action, RobotTrack) and s.start_s - _TOL_S <= t[i] <= s.end_s + _TOL_S
                           for s in plan.steps)
            why = ("a tracking move lags or leads the moving legs by more than the slack" if tracking
                   else "the arms unfold too early, or the robot does not keep up with the moving legs"
                   if plan.envelope.moving else "the arms unfold too early")
            reasons.append(
                f"envelope: at t = {t[i]:.2f} s ({step}) a part of the effector is {worst[i]:.1f} mm outside "
                f"±{plan.envelope.half_width_mm:g} mm between the hind legs ({why}); "
                f"{int(bad.sum())} of {len(t)} samples violate it"
            )
    if plan.ceiling_flange_z_mm is not None and plan.envelope is not None:
        front = folded_front_extent_mm(constants)
        tips_x = np.einsum("nij,j->ni", T[:, :2, :3], [front, 0.0, 0.0]) + T[:, :2, 3]
        along, lateral = plan.envelope.along_lateral_at(tips_x[:, None, :], t)
        along = along[:, 0]
        # under her: in front of the legs band's rear edge and not wholly beside her (a platform that
        # has turned the cow can put the robot's side of the aisle "in front" of that edge)
        under = (along >= plan.envelope.s_from_mm) & (np.abs(lateral[:, 0]) < plan.envelope.outer_half_width_mm)
        high = under & (T[:, 2, 3] > plan.ceiling_flange_z_mm + _TOL_MM)
        if high.any():
            i = int(np.argmax(high))
            reasons.append(
                f"ceiling: at t = {t[i]:.2f} s ({_step_at(plan, float(t[i]))}) the flange is at z = {T[i, 2, 3]:.1f} mm "
                f"under the cow, above the {plan.ceiling_flange_z_mm:.1f} mm allowed (lowest tip + stroke − clearance)"
            )
    return reasons


def _step_at(plan: Plan, t: float) -> str:
    names = [s.name for s in plan.steps if s.start_s - _TOL_S <= t <= s.end_s + _TOL_S]
    return "during " + ", ".join(names) if names else "between steps"


def _track_reasons(plan: Plan, step: Step, a: RobotTrack, T_from: NDArray, workspace: Any,
                   limits: MotionLimits) -> list[str]:
    """A tracking move's own rules: one MOVEL at a time, in the box, no faster than the fast limit,
    and a stall whose motion the plan knows (its legs band moves)."""
    reasons = []
    if plan.envelope is None or not plan.envelope.moving:
        reasons.append(f"step {step.name!r}: a tracking move needs the stall's motion, but the plan's legs band "
                       "does not move (no rotary prediction)")
    previous_end = 0.0
    for k, ((start, end), seg) in enumerate(zip(track_segment_ends_s(T_from, a, limits), a.segments)):
        where = f"step {step.name!r} segment {k + 1}"
        if start < previous_end - _TOL_S:
            reasons.append(f"{where}: starts at +{start:.3f} s before segment {k} ends at +{previous_end:.3f} s "
                           "(the controller runs one move at a time)")
        previous_end = end
        reason = _workspace_reason(workspace, seg.T_robot_flange[:3, 3], where)
        if reason:
            reasons.append(reason)
        if seg.speed_mm_s > limits.robot_fast_speed_mm_s + _TOL_MM:
            reasons.append(f"{where}: speed {seg.speed_mm_s:.1f} mm/s exceeds the fast limit "
                           f"{limits.robot_fast_speed_mm_s:g} mm/s")
    return reasons


def tracking_lag_mm(plan: Plan, limits: MotionLimits, dt_s: float = 0.01) -> dict[str, float]:
    """Per tracking step: the largest horizontal distance (mm) between where the robot is (the
    segments' rest-to-rest profiles) and where the stall-relative path wants it (the segments'
    `T_stall_flange` interpolated in time, carried by the band's motion). The envelope check
    in `validate` is what refuses a plan; this says how much of the slack the tracking uses."""
    if plan.envelope is None:
        return {}
    out: dict[str, float] = {}
    T_prev = {}
    for step in sorted(plan.steps, key=lambda s: s.start_s):
        if not isinstance(step.action, RobotTrack):
            continue
        T_prev[step.name] = step
    for name, step in T_prev.items():
        a = step.action
        assert isinstance(a, RobotTrack)
        t = np.arange(step.start_s, step.end_s + 1e-9, dt_s)
        T, _, _ = sample_states(plan, t, limits)
        knots_t = np.array([step.start_s] + [seg.stall_time_s for seg in a.segments])
        first = np.linalg.solve(plan.envelope.T_robot_stall([step.start_s])[0], T[0])
        knots_q = np.array([first[:3, 3]] + [seg.T_stall_flange[:3, 3] for seg in a.segments])
        ideal_stall = np.column_stack([np.interp(t, knots_t, knots_q[:, k]) for k in range(3)])
        M = plan.envelope.T_robot_stall(t)
        ideal = np.einsum("nij,nj->ni", M[:, :3, :3], ideal_stall) + M[:, :3, 3]
        out[name] = float(np.max(np.linalg.norm(T[:, :2, 3] - ideal[:, :2], axis=1)))
    return out


def validate(plan: Plan, workspace: Any, *, constants: EffectorConstants, limits: MotionLimits) -> PlanCheck:
    """Every reason the plan must not be run (empty when it may); see the module docstring."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")
    for attr in ("x_min_mm", "x_max_mm", "y_min_mm", "y_max_mm", "z_min_mm", "z_max_mm"):
        if not hasattr(workspace, attr):
            raise ValueError(f"workspace: expected a box with {attr} (core.workspace.Workspace)")
    reasons: list[str] = list(plan.reasons)
    names: dict[str, Step] = {}
    for step in plan.steps:
        if step.name in names:
            reasons.append(f"step {step.name!r}: the name is used twice")
        for pred in step.after:
            if pred not in names:
                reasons.append(f"step {step.name!r}: predecessor {pred!r} is not an earlier step")
            elif step.start_s < names[pred].end_s + step.delay_s - _TOL_S:
                reasons.append(f"step {step.name!r}: starts at {step.start_s:.3f} s before its predecessor "
                               f"{pred!r} ends at {names[pred].end_s:.3f} s (+ delay {step.delay_s:.3f} s)")
        if step.start_s < plan.t0_s - _TOL_S:
            reasons.append(f"step {step.name!r}: starts at {step.start_s:.3f} s, before the plan ({plan.t0_s:.3f} s)")
        names[step.name] = step

    ordered = sorted(plan.steps, key=lambda s: (s.start_s, s.end_s))
    busy: dict[str, Step] = {}
    for step in ordered:
        for device in step.devices:
            other = busy.get(device)
            if other is not None and step.start_s < other.end_s - _TOL_S:
                reasons.append(f"steps {other.name!r} and {step.name!r}: both use {device} at once "
                               f"({step.start_s:.3f} s < {other.end_s:.3f} s)")
            busy[device] = step

    T = np.array(plan.initial.T_robot_flange)
    x_L = np.array(plan.initial.x_L_mm)
    theta = np.array(plan.initial.theta_rad)
    for step in ordered:
        expected = _motion_duration_s(step, (T, x_L, theta), limits)
        if expected is not None and abs(expected - step.duration_s) > 1e-6:
            reasons.append(f"step {step.name!r}: duration {step.duration_s:.4f} s is not the profile's {expected:.4f} s")
        a = step.action
        if isinstance(a, RobotMove):
            for k, pose in enumerate(a.path):
                where = f"step {step.name!r}" + (f" waypoint {k + 1}" if k < len(a.waypoints) else "")
                reason = _workspace_reason(workspace, pose[:3, 3], where)
                if reason:
                    reasons.append(reason)
            limit = {"fast": limits.robot_fast_speed_mm_s, "slow": limits.robot_slow_speed_mm_s,
                     "transfer": limits.robot_transfer_speed_mm_s}[a.speed]
            if a.speed_mm_s > limit + _TOL_MM:
                reasons.append(f"step {step.name!r}: speed {a.speed_mm_s:.1f} mm/s exceeds the {a.speed} limit {limit:g} mm/s")
            T = np.array(a.T_robot_flange)
        elif isinstance(a, RobotTrack):
            reasons += _track_reasons(plan, step, a, T, workspace, limits)
            T = np.array(a.T_robot_flange)
        elif isinstance(a, LinearMove):
            for n, arm in enumerate(constants.arms):
                value = float(a.targets_mm[n])
                if not arm.linear_min_mm - _TOL_MM <= value <= arm.linear_max_mm + _TOL_MM:
                    reasons.append(f"step {step.name!r}: arm {n + 1} linear target {value:.2f} mm is outside "
                                   f"[{arm.linear_min_mm:g}, {arm.linear_max_mm:g}] mm")
            x_L = np.array(a.targets_mm)
        elif isinstance(a, ServoMove):
            for n in a.axes:
                arm, value = constants.arms[n], float(a.targets_rad[n])
                if not arm.theta_min_rad - _TOL_RAD <= value <= arm.theta_max_rad + _TOL_RAD:
                    reasons.append(f"step {step.name!r}: arm {n + 1} angle {math.degrees(value):.2f}° is outside "
                                   f"[{math.degrees(arm.theta_min_rad):.1f}, {math.degrees(arm.theta_max_rad):.1f}]°")
                theta[n] = value
    if plan.steps:
        reasons += envelope_reasons(plan, constants, limits)
        from core.planning.transfer import transfer_reasons  # noqa: PLC0415 - it samples plans with this module

        reasons += transfer_reasons(plan, constants, limits)
    return PlanCheck(not reasons, tuple(reasons))
