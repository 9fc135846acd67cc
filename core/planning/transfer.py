"""The "transfer" speed class: robot moves wholly outside the cow's zone (config [transfer]).

Near the animal every robot move is at most the fast speed (250 mm/s, the ISO 10218-1 reduced
speed, config/motion.toml). Moves that stay away from her — in the aisle beside the legs' outer
band (the cup stand's side) or behind the stall's rear rail — may use `robot_transfer_speed_mm_s`.
The rule the validator applies (`transfer_reasons`, from `core.planning.validation.validate`):

- the cow's zone is the half-strip x ≥ `cow_zone_rear_x_mm` (the rear rail, worst case) with
  |y − `cow_zone_centre_y_mm`| ≤ `cow_zone_half_width_mm` (the legs' outer sides) in the robot frame,
  extruded vertically (nothing under or over her counts as away from her);
- along a transfer-class `RobotMove`, sampled so that no part moves more than `_SAMPLE_MM`
  between samples, every part of the effector (chassis, arms, cups with their radii, in its
  sampled joint state) stays outside that zone by at least the move's stopping distance
  v² / 2a (`robot_acceleration_mm_s2`) plus the sample spacing — so a stop commanded at any
  instant of the move still ends outside the zone. A transfer move that does not is refused
  with the step, the part's position and by how much.

Pure (core/): no I/O.
"""

from __future__ import annotations

import numpy as np

from core.effector import EffectorConstants
from core.planning.envelope import effector_parts_flange
from core.planning.limits import MotionLimits
from core.planning.model import Plan, RobotMove
from core.planning.sampling import sample_states

__all__ = ["TRANSFER", "transfer_margin_mm", "zone_clearance_mm", "transfer_reasons", "transfer_violations"]

TRANSFER = "transfer"
_SAMPLE_MM = 2.0


def transfer_margin_mm(limits: MotionLimits, speed_mm_s: float | None = None) -> float:
    """The clearance a transfer move keeps from the cow's zone: its stopping distance v² / 2a."""
    v = limits.robot_transfer_speed_mm_s if speed_mm_s is None else float(speed_mm_s)
    return v * v / (2.0 * limits.robot_acceleration_mm_s2)


def zone_clearance_mm(limits: MotionLimits, xy_mm: np.ndarray, radii_mm: np.ndarray) -> np.ndarray:
    """How far each disc (centre xy (..., 2), radius (...)) is outside the cow's zone (< 0: inside).

    Outside means behind the rear rail or beyond the legs' outer band: the larger of the two gaps.
    """
    behind = limits.cow_zone_rear_x_mm - (xy_mm[..., 0] + radii_mm)
    beside = np.abs(xy_mm[..., 1] - limits.cow_zone_centre_y_mm) - radii_mm - limits.cow_zone_half_width_mm
    return np.maximum(behind, beside)


def transfer_reasons(plan: Plan, constants: EffectorConstants, limits: MotionLimits) -> list[str]:
    """Why a plan's transfer-class moves are not allowed (empty if they are); see the module docstring."""
    return list(transfer_violations(plan, constants, limits).values())


def transfer_violations(plan: Plan, constants: EffectorConstants, limits: MotionLimits) -> dict[str, str]:
    """{step name: reason} for each transfer-class move that comes too near the cow's zone."""
    reasons: dict[str, str] = {}
    for step in plan.steps:
        a = step.action
        if not isinstance(a, RobotMove) or a.speed != TRANSFER or step.duration_s <= 0.0:
            continue
        dt = _SAMPLE_MM / max(float(a.speed_mm_s), 1e-9)
        n = max(2, int(np.ceil(step.duration_s / dt)) + 1)
        t = np.linspace(step.start_s, step.end_s, n)
        T, x_L, theta = sample_states(plan, t, limits)
        points, radii = effector_parts_flange(constants, x_L, theta)        # (N, P, 3), (P,)
        px, py = points[..., 0], points[..., 1]
        xy = np.stack([T[:, 0, 0, None] * px + T[:, 0, 1, None] * py + T[:, 0, 3, None],
                       T[:, 1, 0, None] * px + T[:, 1, 1, None] * py + T[:, 1, 3, None]], axis=-1)
        clearance = zone_clearance_mm(limits, xy, np.broadcast_to(radii, px.shape))
        need = transfer_margin_mm(limits, a.speed_mm_s) + _SAMPLE_MM
        worst = np.unravel_index(int(np.argmin(clearance)), clearance.shape)
        if clearance[worst] < need - 1e-6:
            where = xy[worst]
            reasons[step.name] = (
                f"step {step.name!r}: a transfer-speed move ({a.speed_mm_s:g} mm/s) brings the effector to "
                f"({where[0]:.0f}, {where[1]:.0f}) mm, {clearance[worst]:.0f} mm outside the cow's zone (x ≥ "
                f"{limits.cow_zone_rear_x_mm:g} mm, |y − {limits.cow_zone_centre_y_mm:g}| ≤ "
                f"{limits.cow_zone_half_width_mm:g} mm) where {need:.0f} mm are needed (its stopping distance): "
                "use the fast speed near the cow")
    return reasons
