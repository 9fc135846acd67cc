"""A plan as data: steps with device targets, phases, start times and durations.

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
  one that does not sends `T_robot_flange` (the prediction). See core/planning/stall_tracking.py.
- `SetOutputs`: digital outputs {name: on} (vacuum_pad_1..4), then `duration_s` of settling.
- `CheckAttachment`: read which cups attached; `Wait`: nothing moves for `duration_s`.

Where the devices are over time along a plan: core/planning/sampling.py; whether a plan may run:
core/planning/validation.py.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.planning.envelope import LegsEnvelope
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
    "resolve_start_times",
]

PHASES = ("retrieving", "waiting_for_teats", "approaching", "positioning", "applying", "releasing", "retracting")
Phase = Literal["retrieving", "waiting_for_teats", "approaching", "positioning", "applying", "releasing", "retracting"]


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

