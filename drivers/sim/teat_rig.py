"""The dummy teat rig of thesis §2.1.6 and §5.5.2, as ground truth.

Four machined aluminium teats hang from a mounting plate on universal joints (each can be set to
any position and tilt and holds it); each tip is marked by a 2 mm axial hole (§5.2). The plate
rides on a screw-adjusted slider, graduated in 1 mm, that moves all four teats together along
(approximately) the robot y axis (Fig. 5.9).

`TeatGeometry` is what both the rig and a cow (drivers/sim/herd.py) report at an instant: where
each tip is, which way each teat points, and its size — enough to render it and to pull a cup on.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array, as_finite_scalar, as_points


@dataclass(frozen=True, eq=False)
class TeatGeometry:
    """Four teats in the robot frame, order 1..4 (1, 3 rear; 1, 2 on the cow's left, +y).

    tips_mm (4, 3): centre of each tip's end face (the centre of the 2 mm hole); for a cow drawn in the
      parlour scene (drivers/sim/parlour_cow.py), the lowest point of the teat's rounded end.
    axes (4, 3): unit vectors from the tip up along the teat towards its root.
    lengths_mm (4,), diameters_mm (4,), hole_diameter_mm: sizes.
    """

    tips_mm: NDArray[np.float64]
    axes: NDArray[np.float64]
    lengths_mm: NDArray[np.float64]
    diameters_mm: NDArray[np.float64]
    hole_diameter_mm: float = 2.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tips_mm", as_points("tips_mm", self.tips_mm, count=4))
        axes = as_points("axes", self.axes, count=4)
        norms = np.linalg.norm(axes, axis=1)
        if np.any(norms < 1e-9):
            raise ValueError("axes: each teat axis must be a non-zero vector")
        if np.any(axes[:, 2] / norms <= 0.0):
            raise ValueError("axes: each teat must point upwards from its tip (axis z > 0)")
        object.__setattr__(self, "axes", axes / norms[:, None])
        for name in ("lengths_mm", "diameters_mm"):
            value = as_array(name, getattr(self, name), (4,))
            if np.any(value <= 0):
                raise ValueError(f"{name}: must be > 0, got {value}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "hole_diameter_mm", as_finite_scalar("hole_diameter_mm", self.hole_diameter_mm,
                                                                      positive=True))

    def moved(self, offset_mm: ArrayLike, R: ArrayLike | None = None, centre_mm: ArrayLike | None = None) -> TeatGeometry:
        """The same teats rotated by R about `centre_mm` (default: no rotation), then shifted by offset."""
        offset = as_array("offset_mm", offset_mm, (3,))
        tips, axes = self.tips_mm, self.axes
        if R is not None:
            R = as_array("R", R, (3, 3))
            c = np.zeros(3) if centre_mm is None else as_array("centre_mm", centre_mm, (3,))
            tips = (tips - c) @ R.T + c
            axes = axes @ R.T
        if R is not None and abs(float(R[2, 2]) - 1.0) > 1e-12:  # not about z: an axis could tip over, check it
            return TeatGeometry(tips + offset, axes, self.lengths_mm, self.diameters_mm, self.hole_diameter_mm)
        # a shift, or a turn about z (the world's carousel), of valid teats keeps them valid, so the checks
        # of __post_init__ are not run again: this is called at every sample of the simulated world
        moved = object.__new__(TeatGeometry)
        for name, value in (("tips_mm", tips + offset), ("axes", axes), ("lengths_mm", self.lengths_mm),
                            ("diameters_mm", self.diameters_mm), ("hole_diameter_mm", self.hole_diameter_mm)):
            object.__setattr__(moved, name, value)
        return moved


def vertical_axes(tilts_deg: ArrayLike | None = None) -> NDArray[np.float64]:
    """(4, 3) teat axes tilted from vertical by (tilt about x, tilt about y) in degrees per teat."""
    if tilts_deg is None:
        return np.tile([0.0, 0.0, 1.0], (4, 1))
    tilts = np.radians(as_array("tilts_deg", tilts_deg, (4, 2)))
    a, b = tilts[:, 0], tilts[:, 1]
    # rotate +z by a about x then by b about y
    v = np.column_stack([np.zeros(4), -np.sin(a), np.cos(a)])
    return np.column_stack([v[:, 0] * np.cos(b) + v[:, 2] * np.sin(b), v[:, 1],
                            -v[:, 0] * np.sin(b) + v[:, 2] * np.cos(b)])


class TeatRig:
    """The rig: teats set on their universal joints relative to the plate, plus the slider.

    `slider_mm` is the graduated scale reading (whole millimetres: it is read off a 1 mm scale);
    the teats are at `geometry_at_zero` shifted by slider_mm along `slider_direction`.
    `plate_size_mm` (x, y, thickness) is the mounting plate, `plate_gap_mm` above the highest teat
    root; each teat hangs from it on a rod through its universal joint (for the renderer).
    """

    def __init__(self, geometry: TeatGeometry, *, slider_direction: ArrayLike = (0.0, 1.0, 0.0),
                 slider_range_mm: tuple[float, float] = (-100.0, 100.0),
                 plate_size_mm: tuple[float, float, float] = (240.0, 160.0, 12.0),
                 plate_gap_mm: float = 90.0) -> None:
        direction = as_array("slider_direction", slider_direction, (3,))
        norm = float(np.linalg.norm(direction))
        if norm < 1e-9:
            raise ValueError("slider_direction: must be a non-zero vector")
        self.slider_direction = direction / norm
        low, high = float(slider_range_mm[0]), float(slider_range_mm[1])
        if not low < high:
            raise ValueError(f"slider_range_mm: need min < max, got {slider_range_mm}")
        self.slider_range_mm = (low, high)
        self.plate_size_mm = tuple(float(v) for v in plate_size_mm)
        self.plate_gap_mm = float(plate_gap_mm)
        self._geometry_at_zero = geometry
        self._slider_mm = 0
        self._lock = threading.Lock()
        self.version = 0  # changes whenever the teats move (renderers cache on it)

    @property
    def slider_mm(self) -> int:
        return self._slider_mm

    def set_slider_mm(self, reading_mm: float) -> int:
        """Turn the knob to a scale reading; it snaps to the nearest whole mm. Returns the reading."""
        value = as_finite_scalar("reading_mm", reading_mm)
        low, high = self.slider_range_mm
        if not low <= value <= high:
            raise ValueError(f"reading_mm: the slider travels {low:g}..{high:g} mm, got {value:g}")
        with self._lock:
            self._slider_mm = int(round(value))
            self.version += 1
            return self._slider_mm

    def set_teats(self, tips_mm: ArrayLike, axes: ArrayLike | None = None) -> None:
        """Set the four teats on their joints so the tips are at `tips_mm` (4, 3) now (slider as is)."""
        tips = as_points("tips_mm", tips_mm, count=4)
        with self._lock:
            g = self._geometry_at_zero
            self._geometry_at_zero = TeatGeometry(tips - self._slider_mm * self.slider_direction,
                                                  g.axes if axes is None else axes, g.lengths_mm, g.diameters_mm,
                                                  g.hole_diameter_mm)
            self.version += 1

    def geometry(self) -> TeatGeometry:
        with self._lock:
            return self._geometry_at_zero.moved(self._slider_mm * self.slider_direction)

    def plate_centre_mm(self) -> NDArray[np.float64]:
        """Centre of the mounting plate's underside: above the highest teat root by plate_gap_mm."""
        g = self.geometry()
        roots = g.tips_mm + g.axes * g.lengths_mm[:, None]
        centre = roots.mean(axis=0)
        centre[2] = roots[:, 2].max() + self.plate_gap_mm
        return centre
