"""Where to aim a cup that did not go on at the top of the rise: a search along the line of sight.

Why: with operator-like clicks (about 1 px) a triangulated teat end is off by 1–2 mm (1σ) mostly
along the cameras' line of sight — depth is what one pixel of disparity moves (thesis §5.2,
Table 5.5) — and a cup is pulled on only within 5 mm of the tip (§1.5.5). On the simulated herd
about one cup in a hundred misses, nearly all on the front teats (furthest from the cameras).
Commercial milking robots do not give a cup up after one try; neither do we: while its pad
still holds it, the cup's milk-line vacuum (a sensor on hardware, the world in simulation) says
whether a teat is inside. If not, the robot lowers all four cups back down the planned rise
(the cups that did go on are pulled off with it; the claw's shut-off closes their vacuum), the
arms of the missed cups re-aim a few mm along the line of sight, and the rise is made again.

The error's direction is known (the line of sight) but not its sign, so the k-th retry of a cup
aims at (−1)^(k+1) · ceil(k/2) · `offset_mm` along it: +d, −d, +2d, −2d, ... A cup that went on
once keeps the aim that worked. Pure: numbers in, numbers out (the executor does the moving).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.stereo_rig import StereoRig
from core.validation import as_array, as_points

__all__ = ["stereo_centre_robot_mm", "line_of_sight_xy", "retry_offset_along_mm", "reattach_aim_offsets_mm"]


def stereo_centre_robot_mm(rig: StereoRig) -> NDArray[np.float64]:
    """(3,) the midpoint of the two camera centres in the robot frame (needs rig.T_robot_camera).

    The depth error of a triangulated point lies along the line from this midpoint to the point."""
    if rig.T_robot_camera is None:
        raise ValueError("rig.T_robot_camera: the calibration has no camera→robot transform; "
                         "run the camera→robot procedure first")
    R = rig.R_right_left
    right_in_left = -np.asarray(R, float).T @ np.asarray(rig.T, float)  # X_r = R X_l + T, at X_r = 0
    middle = 0.5 * right_in_left
    T = np.asarray(rig.T_robot_camera, float)
    return T[:3, :3] @ middle + T[:3, 3]


def line_of_sight_xy(tips_robot_mm: ArrayLike, centre_robot_mm: ArrayLike) -> NDArray[np.float64]:
    """(N, 2) unit horizontal directions from the cameras' centre to each tip (away from the cameras).

    ValueError when a tip is straight above or below the centre (no horizontal direction)."""
    tips = as_points("tips_robot_mm", tips_robot_mm)
    centre = as_array("centre_robot_mm", centre_robot_mm, (3,))
    d = tips[:, :2] - centre[:2]
    norm = np.hypot(d[:, 0], d[:, 1])
    if np.any(norm < 1.0):
        k = int(np.argmin(norm))
        raise ValueError(f"tips_robot_mm[{k}]: straight above the cameras' centre ({norm[k]:.2f} mm off "
                         "horizontally); the line of sight gives no horizontal search direction")
    return d / norm[:, None]


def retry_offset_along_mm(retry: int, offset_mm: float) -> float:
    """The signed distance along the line of sight for a cup's `retry`-th retry (0: the click itself)."""
    if isinstance(retry, bool) or int(retry) != retry or retry < 0:
        raise ValueError(f"retry: expected a whole number >= 0, got {retry!r}")
    if not offset_mm > 0:
        raise ValueError(f"offset_mm: must be > 0, got {offset_mm!r}")
    k = int(retry)
    if k == 0:
        return 0.0
    return (1.0 if k % 2 else -1.0) * ((k + 1) // 2) * float(offset_mm)


def reattach_aim_offsets_mm(tips_robot_mm: ArrayLike, centre_robot_mm: ArrayLike, retries: ArrayLike,
                            offset_mm: float) -> NDArray[np.float64]:
    """(4, 2) horizontal aim offsets (robot frame, mm) from each clicked tip, for cups retried
    `retries` (4,) times so far (0: aim at the click). See the module docstring."""
    counts = np.asarray(retries)
    if counts.shape != (4,):
        raise ValueError(f"retries: expected 4 whole numbers (one per cup), got shape {counts.shape}")
    directions = line_of_sight_xy(tips_robot_mm, centre_robot_mm)
    if directions.shape[0] != 4:
        raise ValueError(f"tips_robot_mm: expected the 4 tips, got {directions.shape[0]}")
    along = np.array([retry_offset_along_mm(k.item(), offset_mm) for k in counts])
    return directions * along[:, None]
