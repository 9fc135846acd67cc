"""The routine's fixed poses and device states: neutral, the cup stand's contact and park poses,
the arms folded (config [neutral], [stand], [park]).

Pure (core/): no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants, cup_positions_robot, flange_pose, folded_joints
from core.planning.durations import rotation_angle_rad
from core.planning.limits import MotionLimits
from core.planning.model import DeviceState

__all__ = ["neutral_pose", "stand_contact_pose", "park_pose", "park_state", "stand_openings_robot", "folded_state",
           "at_pose", "raised_pose"]


def neutral_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange of the neutral position (config [neutral])."""
    return flange_pose(limits.neutral_xyz, limits.neutral_phi_rad)


def stand_contact_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange in contact with the cups on the stand (config [stand])."""
    return flange_pose(limits.stand_contact_xyz, limits.stand_phi_rad)


def park_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange where the robot waits between jobs with `park_at_stand`: the stand's
    approach pose, `stand_approach_below_mm` below the contact, where every retrieval begins its
    slow rise into contact (config [park])."""
    return raised_pose(stand_contact_pose(limits), -limits.stand_approach_below_mm)


def park_state(constants: EffectorConstants, limits: MotionLimits) -> DeviceState:
    """The devices parked: at `park_pose`, arms folded (the state a job starts from after the last one parked)."""
    return folded_state(constants, park_pose(limits))


def at_pose(T: ArrayLike, target: NDArray[np.float64], tol_mm: float = 0.5, tol_rad: float = 1e-3) -> bool:
    """Whether the robot at T is at `target` (within tol_mm and tol_rad)."""
    A = np.asarray(T, float)
    return (float(np.linalg.norm(A[:3, 3] - target[:3, 3])) <= tol_mm
            and rotation_angle_rad(A, target) <= tol_rad)


def stand_openings_robot(constants: EffectorConstants, limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 3) where the cup openings stand on the stand: the folded cups at the contact pose.

    The simulated world's stand must hold its cups here for the retrieval to pick them up.
    """
    x_L, theta = folded_joints(constants)
    return cup_positions_robot(constants, stand_contact_pose(limits), x_L, theta)


def folded_state(constants: EffectorConstants, T_robot_flange: ArrayLike) -> DeviceState:
    """The devices with the robot at T_robot_flange (4, 4) and the arms folded."""
    x_L, theta = folded_joints(constants)
    return DeviceState(np.asarray(T_robot_flange, float), x_L, theta)


def raised_pose(T: NDArray[np.float64], dz_mm: float) -> NDArray[np.float64]:
    """The pose T moved dz_mm up (down if negative)."""
    out = np.array(T, float)
    out[2, 3] += dz_mm
    return out
