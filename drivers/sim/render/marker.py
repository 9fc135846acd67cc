"""The calibration marker on the effector (issue 7, camera→robot procedure; thesis §3.2.4).

The thesis's "marked point on the end effector": here a short post on a bracket of the effector,
its flat tip facing the floor cameras (flange −z), painted white with a 3 mm black dot whose
centre is the marked point. It is drawn like a rig teat's tip (a capped `Cylinder` with a dark
hole, supersampled by the renderer), so the same snap (core.vision.snap_to_tip) finds its centre
to a few hundredths of a pixel. Ground truth for tests: the dot's centre is exactly
`T_robot_flange @ flange_mm`.

`MarkerMount` is the marker as the simulated world carries it (`[world.marker]` in
config/world.toml, validated by `MarkerMount.from_table`): the world draws it on the effector in
every rendered camera frame (drivers/sim/world.py) when `enabled` and the world has an effector.
Where it sits: 120 mm above the toolplate (the height a teat tip has when the cups are applied,
so it moves through the teats' working volume) on a bracket 110 mm to the left of the chassis
(at y = 0 the chassis hides it from both floor cameras). At that place it stays clear of the
teat tips in both default views with the effector folded at its neutral pose and under the
udder (tests/drivers/sim/test_marker_in_world.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.sim.render.primitives import Cylinder

MARKER_DOT_DIAMETER_MM = 3.0
MARKER_POST_RADIUS_MM = 12.0
MARKER_POST_LENGTH_MM = 30.0
DEFAULT_MARKER_FLANGE_MM = (60.0, 110.0, 120.0)
MARKER_KEYS = ("enabled", "flange_mm", "dot_diameter_mm", "post_radius_mm", "post_length_mm", "facing_flange")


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


@dataclass(frozen=True, eq=False)
class MarkerMount:
    """The marker the simulated effector carries: the dot's centre `flange_mm` (flange frame, mm),
    the dot's diameter, the post's radius and length, and the flange-frame direction its dot faces.
    `enabled` False: the effector carries no marker (nothing drawn)."""

    enabled: bool = True
    flange_mm: tuple[float, float, float] = DEFAULT_MARKER_FLANGE_MM
    dot_diameter_mm: float = MARKER_DOT_DIAMETER_MM
    post_radius_mm: float = MARKER_POST_RADIUS_MM
    post_length_mm: float = MARKER_POST_LENGTH_MM
    facing_flange: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled: expected true or false, got {self.enabled!r}")
        for name in ("flange_mm", "facing_flange"):
            value = getattr(self, name)
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected three numbers, got {value!r}") from None
            if array.shape != (3,) or not np.all(np.isfinite(array)):
                raise ValueError(f"{name}: expected three finite numbers [x, y, z], got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in array))
        if np.linalg.norm(self.facing_flange) < 1e-9:
            raise ValueError("facing_flange: the direction the dot faces must not be zero; e.g. [0, 0, -1] (down)")
        for name in ("dot_diameter_mm", "post_radius_mm", "post_length_mm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: expected a positive number of mm, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.dot_diameter_mm >= 2.0 * self.post_radius_mm:
            raise ValueError(f"dot_diameter_mm: {self.dot_diameter_mm:g} mm does not fit on the post's "
                             f"{2 * self.post_radius_mm:g} mm face; make it smaller or post_radius_mm larger")

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | None, where: str = "world.marker") -> MarkerMount:
        """From a `[world.marker]` table (every key optional); ValueError naming `where.key`."""
        if table is None:
            return cls()
        if not isinstance(table, Mapping):
            raise ValueError(f"{where}: expected a table, got {table!r:.60}")
        unknown = sorted(set(table) - set(MARKER_KEYS))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(MARKER_KEYS)}")
        try:
            return cls(**dict(table))
        except ValueError as error:
            raise ValueError(f"{where}.{error}") from None

    @property
    def flange(self) -> NDArray[np.float64]:
        return np.array(self.flange_mm, dtype=np.float64)

    def position_robot(self, T_robot_flange: ArrayLike) -> NDArray[np.float64]:
        """(3,) the dot's centre in the robot frame for the flange pose (ground truth)."""
        T = np.asarray(T_robot_flange, dtype=np.float64)
        return T[:3, :3] @ self.flange + T[:3, 3]

    def primitive(self, T_robot_flange: ArrayLike) -> Cylinder:
        return marker_primitive(T_robot_flange, self.flange, facing_flange=self.facing_flange,
                                dot_diameter_mm=self.dot_diameter_mm, radius_mm=self.post_radius_mm,
                                length_mm=self.post_length_mm)
