"""Everything the application's steps aim at that depends on the teats: the placements at the key
times (predicted on a rotary platform), the legs band, and the entry and exit poses behind it.

Pure (core/): no I/O.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from core.effector import EffectorConstants, flange_pose
from core.placement import Placement, centreline_phi_rad, plan_placement
from core.planning.envelope import LegsEnvelope, folded_front_extent_mm, legs_envelope
from core.planning.limits import MotionLimits

__all__ = ["ApplicationTargets"]

# On a moving platform the legs band is carried with the predicted cow over this horizon.
_TRACK_HORIZON_S = 40.0
_TRACK_STEP_S = 0.2


def _entry_pose(placement: Placement, envelope: LegsEnvelope, constants: EffectorConstants,
                limits: MotionLimits) -> NDArray[np.float64]:
    """Behind the legs band on the approach line, at the placement's height and yaw."""
    T = placement.T_robot_flange
    along, lateral = envelope.along_lateral(T[:2, 3])
    entry_along = envelope.s_from_mm - limits.entry_margin_mm - folded_front_extent_mm(constants)
    entry_along = min(float(entry_along), float(along))
    xy = envelope.point_at(entry_along, float(lateral))
    return flange_pose([xy[0], xy[1], T[2, 3]], placement.phi_rad)


class ApplicationTargets:
    """Everything that depends on the teats: placements at the key times, envelope, entry."""

    def __init__(self, predict: Callable[[float], NDArray], times: dict[str, float], constants: EffectorConstants,
                 limits: MotionLimits, follow: bool, half_width_mm: float) -> None:
        self.times = dict(times)
        self.tips = {key: predict(t) for key, t in times.items()}
        self.arrive_s = times["arrive"]
        self.placements = {key: plan_placement(tips, constants, clearance_mm=limits.clearance_mm)
                           for key, tips in self.tips.items()}
        self.arrive = self.placements["arrive"]
        # The arms are set for the teats as they are when the cups come up.
        self.arms = self.placements["rise"] if follow else self.arrive
        self.envelope = legs_envelope(
            self.tips["arrive"], self.arrive.phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        # The entry point is where the gap between the legs is when the robot gets there.
        entry_envelope = legs_envelope(
            self.tips["entry"], self.placements["entry"].phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        self.entry = _entry_pose(self.placements["entry"], entry_envelope, constants, limits)
        exit_envelope = legs_envelope(
            self.tips["exit"], self.placements["exit"].phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        self.exit = _entry_pose(self.placements["exit"], exit_envelope, constants, limits)
        self.follow = follow

    def track_envelope(self, predict: Callable[[float], NDArray], t0: float) -> None:
        """Carry the legs band with the predicted cow (a moving platform), keyframes every 0.2 s."""
        times = t0 + np.arange(0.0, _TRACK_HORIZON_S + 1e-9, _TRACK_STEP_S)
        origins, phis = [], []
        for t in times:
            tips = predict(float(t))
            origins.append(tips[:, :2].mean(axis=0))
            phis.append(centreline_phi_rad(tips))
        self.envelope = self.envelope.with_track(times, origins, phis)
