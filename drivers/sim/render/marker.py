"""The calibration marker on the effector (issue 7, camera→robot procedure; thesis §3.2.4).

The thesis's "marked point on the end effector": here a short post on a bracket of the effector,
its flat tip facing the floor cameras (flange −z), painted white with a 3 mm black dot whose
centre is the marked point. It is drawn like a rig teat's tip (a capped `Cylinder` with a dark
hole, supersampled by the renderer), so the same snap (core.vision.snap_to_tip) finds its centre
to a few hundredths of a pixel. Ground truth for tests: the dot's centre is exactly
`T_robot_flange @ marker_flange_mm`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.sim.render.primitives import Cylinder

MARKER_DOT_DIAMETER_MM = 3.0
MARKER_POST_RADIUS_MM = 12.0
MARKER_POST_LENGTH_MM = 30.0


def marker_primitive(T_robot_flange: ArrayLike, marker_flange_mm: ArrayLike, *,
                     facing_flange: ArrayLike = (0.0, 0.0, -1.0), dot_diameter_mm: float = MARKER_DOT_DIAMETER_MM,
                     radius_mm: float = MARKER_POST_RADIUS_MM, length_mm: float = MARKER_POST_LENGTH_MM) -> Cylinder:
    """The post whose tip face (towards `facing_flange`, a flange-frame direction) carries the dot
    centred on `marker_flange_mm`; all in the robot frame for the flange pose T_robot_flange."""
    T = np.asarray(T_robot_flange, dtype=np.float64)
    facing = np.asarray(facing_flange, dtype=np.float64)
    facing = facing / np.linalg.norm(facing)
    tip = T[:3, :3] @ np.asarray(marker_flange_mm, dtype=np.float64) + T[:3, 3]
    axis = -(T[:3, :3] @ facing)  # the post runs from its tip back towards the bracket
    return Cylinder(tip, axis, float(length_mm), float(radius_mm), albedo=0.8, cap_albedo=0.92,
                    hole_radius_mm=float(dot_diameter_mm) / 2.0, hole_albedo=0.03, specular=10.0, shininess=8.0,
                    name="calibration marker")
