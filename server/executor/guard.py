"""The last check before a byte goes out: every device target, right before it is sent.

Defence in depth beyond `core.planning.plan.validate` (which the executor also runs on every
plan before starting it): whatever built the target — a validated plan, a retract computed at
run time after an abort — the robot is never commanded outside its configured workspace box,
and never above the application ceiling (lowest tip − clearance + stroke, as the flange z) while
the effector is under the cow; the linear axes and servos never outside their travel / angle
limits. A refused target raises `TargetRefusedError` with the reason; nothing was sent.

"Under the cow" is the planner's own rule (core/planning/plan.py `envelope_reasons`): the folded
effector's front is past the start of the legs band along the cow's centreline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from core.effector import EffectorConstants
from core.planning.envelope import LegsEnvelope, envelope_violations, folded_front_extent_mm
from server.executor.errors import TargetRefusedError

_TOL_MM = 1e-6


@dataclass(frozen=True)
class TargetGuard:
    """workspace: a box with x/y/z_min/max_mm (drivers.robot.Workspace); ceiling and envelope from the plan."""

    workspace: Any
    constants: EffectorConstants
    ceiling_flange_z_mm: float | None = None
    envelope: LegsEnvelope | None = None

    def robot_reason(self, T_robot_flange: ArrayLike) -> str | None:
        """None if the pose may be sent, else why not."""
        T = np.asarray(T_robot_flange, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return f"robot target is not a finite 4×4 pose (shape {T.shape})"
        xyz = T[:3, 3]
        for axis, value in zip("xyz", xyz):
            low, high = getattr(self.workspace, f"{axis}_min_mm"), getattr(self.workspace, f"{axis}_max_mm")
            if value < low - _TOL_MM:
                return f"robot target {axis} = {value:.1f} mm is below the workspace limit {axis}_min_mm = {low:.1f} mm"
            if value > high + _TOL_MM:
                return f"robot target {axis} = {value:.1f} mm is above the workspace limit {axis}_max_mm = {high:.1f} mm"
        if self.ceiling_flange_z_mm is not None and xyz[2] > self.ceiling_flange_z_mm + _TOL_MM and self.under_cow(T):
            return (f"robot target z = {xyz[2]:.1f} mm under the cow is above the ceiling "
                    f"{self.ceiling_flange_z_mm:.1f} mm (lowest tip − clearance + stroke): the cups would rise past the teats")
        return None

    def under_cow(self, T_robot_flange: ArrayLike) -> bool:
        """The folded effector's front is inside or past the legs band (True when no envelope is known)."""
        if self.envelope is None:
            return True
        T = np.asarray(T_robot_flange, dtype=float)
        front = T[:2, :3] @ np.array([folded_front_extent_mm(self.constants), 0.0, 0.0]) + T[:2, 3]
        along, _ = self.envelope.along_lateral(front)
        return bool(along >= self.envelope.s_from_mm)

    def check_robot(self, T_robot_flange: ArrayLike) -> None:
        reason = self.robot_reason(T_robot_flange)
        if reason:
            raise TargetRefusedError(f"refused before sending: {reason}")

    def check_linear(self, drive_mm: ArrayLike, linear: Any) -> None:
        """Drive positions (4,) mm from home: the joint limits of config/effector.toml and the driver's travel."""
        values = np.asarray(drive_mm, dtype=float).reshape(-1)
        if values.shape != (4,) or not np.all(np.isfinite(values)):
            raise TargetRefusedError(f"refused before sending: linear targets {values!r} are not 4 finite values")
        for n, (arm, value) in enumerate(zip(self.constants.arms, values)):
            joint = value + arm.linear_home_mm
            if not arm.linear_min_mm - _TOL_MM <= joint <= arm.linear_max_mm + _TOL_MM:
                raise TargetRefusedError(f"refused before sending: arm {n + 1} linear target {joint:.2f} mm is outside "
                                         f"[{arm.linear_min_mm:g}, {arm.linear_max_mm:g}] mm")
            if not linear.travel_min_mm - _TOL_MM <= value <= linear.travel_max_mm + _TOL_MM:
                raise TargetRefusedError(f"refused before sending: arm {n + 1} drive target {value:.2f} mm is outside "
                                         f"the axis travel [{linear.travel_min_mm:g}, {linear.travel_max_mm:g}] mm")

    def check_arms(self, T_robot_flange: ArrayLike, x_L_mm: ArrayLike, theta_rad: ArrayLike,
                   time_s: float | None = None) -> None:
        """The whole effector with these joint values (x_L (4,), θ (4,)) at this flange pose keeps the
        plan's legs band (the rule `validate` proves for the plan; run-time re-aiming must keep it too)."""
        if self.envelope is None:
            return
        T = np.asarray(T_robot_flange, dtype=float).reshape(1, 4, 4)
        bad, worst = envelope_violations(self.envelope, self.constants, T, np.asarray(x_L_mm, float).reshape(1, 4),
                                         np.asarray(theta_rad, float).reshape(1, 4),
                                         times_s=None if time_s is None else [float(time_s)])
        if bad[0]:
            raise TargetRefusedError(f"refused before sending: with these arm targets the effector pokes "
                                     f"{worst[0]:.1f} mm outside ±{self.envelope.half_width_mm:g} mm between the hind legs")

    def check_servo(self, index: int, drive_rad: float, servo: Any) -> None:
        arm = self.constants.arms[index]
        if not math.isfinite(drive_rad):
            raise TargetRefusedError(f"refused before sending: servo {index + 1} target {drive_rad} is not finite")
        joint = drive_rad + arm.theta_home_rad
        # the joint range may be given on either side of ±π: compare the nearest equivalent
        candidates = [joint + k * 2.0 * math.pi for k in (-1, 0, 1)]
        if not any(arm.theta_min_rad - 1e-9 <= c <= arm.theta_max_rad + 1e-9 for c in candidates):
            raise TargetRefusedError(
                f"refused before sending: arm {index + 1} angle {math.degrees(joint):.2f}° is outside "
                f"[{math.degrees(arm.theta_min_rad):.1f}, {math.degrees(arm.theta_max_rad):.1f}]°")
        if not servo.min_angle_rad - 1e-9 <= drive_rad <= servo.max_angle_rad + 1e-9:
            raise TargetRefusedError(
                f"refused before sending: servo {index + 1} drive angle {math.degrees(drive_rad):.2f}° is outside "
                f"the drive limits [{math.degrees(servo.min_angle_rad):.1f}, {math.degrees(servo.max_angle_rad):.1f}]°")


__all__ = ["TargetGuard"]
