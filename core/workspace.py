"""The robot's workspace: the axis-aligned box in the robot frame (mm) the flange must stay inside.

One definition for everyone who checks it: the robot driver refuses targets outside it before
anything is sent, the planner's validator refuses plans that leave it, and the executor's guard
checks each command against it. The box is convex, so a straight-line move between two poses
inside it stays inside it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Workspace:
    x_min_mm: float
    x_max_mm: float
    y_min_mm: float
    y_max_mm: float
    z_min_mm: float
    z_max_mm: float

    def __post_init__(self) -> None:
        for axis in AXES:
            low, high = self.bounds(axis)
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"workspace {axis}: need finite {axis}_min_mm < {axis}_max_mm, got {low}, {high}")

    def bounds(self, axis: str) -> tuple[float, float]:
        return getattr(self, f"{axis}_min_mm"), getattr(self, f"{axis}_max_mm")

    def violation(self, xyz_mm: Sequence[float]) -> tuple[str, str, float, float] | None:
        """None if inside, else (axis, "min"|"max", limit_mm, value_mm) of the first axis out."""
        for axis, value in zip(AXES, xyz_mm):
            low, high = self.bounds(axis)
            if not value >= low:  # also catches NaN
                return axis, "min", low, float(value)
            if not value <= high:
                return axis, "max", high, float(value)
        return None

    def contains(self, xyz_mm: Sequence[float]) -> bool:
        return self.violation(xyz_mm) is None
