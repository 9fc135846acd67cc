"""Steps of the planner with their durations from the profiles: a robot move of a speed class,
the linear axes, the servos, the arms' positioning (sequential or overlapped) and folding, and the
planners' input check.

Pure (core/): no I/O.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import EffectorConstants, folded_joints
from core.motion_profile import TrapezoidalProfile
from core.placement import FRONT_PAIR, REAR_PAIR
from core.planning.durations import linear_move_duration_s, segment_length_mm, servo_move_duration_s
from core.planning.limits import MotionLimits
from core.planning.model import LinearMove, RobotMove, ServoMove, Step

__all__ = ["PAD_OUTPUTS", "robot_duration_s", "robot_step", "linear_step", "servo_step", "positioning_steps",
           "folding_steps", "check_planner_inputs"]

PAD_OUTPUTS = ("vacuum_pad_1", "vacuum_pad_2", "vacuum_pad_3", "vacuum_pad_4")


def robot_duration_s(T_from: NDArray, path: tuple[NDArray, ...], speed_mm_s: float, limits: MotionLimits) -> float:
    """How long a robot move from T_from through `path` (one rest-to-rest trapezoid per pose) takes."""
    total, current = 0.0, T_from
    for pose in path:
        length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
        total += TrapezoidalProfile(length, speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
        current = pose
    return total


def robot_step(name: str, phase: str, T_from: NDArray, target: NDArray, speed: str, limits: MotionLimits, *,
               waypoints: tuple[NDArray, ...] = (), after: tuple[str, ...] = (), delay_s: float = 0.0,
               speed_mm_s: float | None = None) -> Step:
    """A straight-line robot move (through `waypoints`) of the class `speed`: "fast", "slow", or
    "transfer" (only wholly outside the cow's zone; the validator checks it, core/planning/transfer.py)."""
    v = speed_mm_s if speed_mm_s is not None else {
        "fast": limits.robot_fast_speed_mm_s, "slow": limits.robot_slow_speed_mm_s,
        "transfer": limits.robot_transfer_speed_mm_s}[speed]
    move = RobotMove(target, speed, v, waypoints)  # type: ignore[arg-type]
    return Step(name, phase, move, robot_duration_s(T_from, move.path, v, limits), after, delay_s)  # type: ignore[arg-type]


def linear_step(name: str, phase: str, x_from: NDArray, x_to: NDArray, limits: MotionLimits, *,
                after: tuple[str, ...] = (), delay_s: float = 0.0) -> Step:
    duration = linear_move_duration_s(x_from, x_to, limits.linear_speed_mm_s, limits.linear_acceleration_mm_s2)
    return Step(name, phase, LinearMove(x_to), duration, after, delay_s)  # type: ignore[arg-type]


def servo_step(name: str, phase: str, th_from: NDArray, th_to: NDArray, axes: tuple[int, ...], limits: MotionLimits,
               *, after: tuple[str, ...] = (), delay_s: float = 0.0) -> Step:
    idx = list(axes)
    duration = servo_move_duration_s(th_from[idx], th_to[idx], limits.servo_speed_rad_s, limits.servo_acceleration_rad_s2)
    targets = np.array(th_from, float)
    targets[idx] = th_to[idx]
    return Step(name, phase, ServoMove(targets, axes), duration, after, delay_s)  # type: ignore[arg-type]


def positioning_steps(schedule: str, x_from: NDArray, x_to: NDArray, th_from: NDArray, th_to: NDArray,
                      limits: MotionLimits, *, after: str,
                      delays: dict[str, float]) -> tuple[list[Step], tuple[str, ...]]:
    """Each arm to its target: the linear axes and the servos (phase "positioning"), and the names
    of the steps the rise must wait for.

    sequential (Fig. 2.10): the linear axes once the robot move `after` ends, then all four servos.
    overlapped: the linear axes, the front servos 2/4 and the rear servos 1/3 each `delays["linear"]`,
    `delays["front"]`, `delays["rear"]` after the plan's start (found by the envelope search).
    """
    if schedule == "sequential":
        steps = [
            linear_step("position_linear", "positioning", x_from, x_to, limits, after=(after,)),
            servo_step("position_servos", "positioning", th_from, th_to, (0, 1, 2, 3), limits,
                       after=("position_linear",)),
        ]
        return steps, ("position_servos",)
    steps = [
        linear_step("position_linear", "positioning", x_from, x_to, limits, delay_s=delays["linear"]),
        servo_step("position_servos_front", "positioning", th_from, th_to, tuple(FRONT_PAIR), limits,
                   delay_s=delays["front"]),
        servo_step("position_servos_rear", "positioning", th_from, th_to, tuple(REAR_PAIR), limits,
                   delay_s=delays["rear"]),
    ]
    return steps, ("position_linear", "position_servos_front", "position_servos_rear")


def folding_steps(schedule: str, x_from: NDArray, th_from: NDArray, constants: EffectorConstants,
                  limits: MotionLimits) -> list[Step]:
    """The arms folded after "retract_down" (phase "retracting"), in the reverse order of positioning:
    servos first, so a rear cup swung out sideways is never pulled back into the legs band by its
    linear axis (the validator refuses that order); the linear axes after the servos (sequential)
    or with them (overlapped)."""
    x_home, th_home = folded_joints(constants)
    return [
        servo_step("fold_servos", "retracting", th_from, th_home, (0, 1, 2, 3), limits, after=("retract_down",)),
        linear_step("fold_linear", "retracting", x_from, x_home, limits,
                    after=("fold_servos",) if schedule == "sequential" else ("retract_down",)),
    ]


def check_planner_inputs(constants: Any, limits: Any) -> None:
    """A planner's ValueError for constants or limits of the wrong type."""
    if not isinstance(constants, EffectorConstants):
        raise ValueError(f"constants: expected EffectorConstants, got {type(constants).__name__}")
    if not isinstance(limits, MotionLimits):
        raise ValueError(f"limits: expected MotionLimits, got {type(limits).__name__}")
