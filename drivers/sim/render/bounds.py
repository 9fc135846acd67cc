"""Which pixels a primitive can cover: a conservative screen-space box, exact under distortion.

Rays are (x, y, 1) in the camera frame, so a surface point P in front of the camera is seen along
the ray of every pixel whose undistorted coordinates (x, y) equal (P_x/P_z, P_y/P_z). A primitive
lies inside the convex hull of a few points (`hull_points`: a box's corners, the polygons
circumscribing a cylinder's end circles), and a central projection maps that hull onto the hull
of the projected points — so every pixel the primitive covers has (x, y) inside the rectangle R
spanned by the projected points (points behind the camera are first clipped to the plane
z = Z_NEAR). Which pixels have rays in R is read from the ray map itself, not from the distortion
model: `RayGrid` keeps, for each row of the map, the range of y along it (and for each column the
range of x), made monotone (an envelope: the running max of the upper ends, the running min from
the end of the lower ends), and the region is the rows and columns whose envelopes meet R, found
by bisection. No margin is guessed: a pixel outside the region has a ray outside R, so it cannot
see the primitive (R is padded by PAD to cover the kernels' float32 rounding). With this camera's
distortion the box is within a couple of pixels of the tightest one; testing pixels (or blocks)
one by one would gain that and cost more than it saves.

The same holds for a grid of sample rays other than the pixel centres (the static lab's small
background grid): a `RayGrid` is built from whatever (x, y) map the caster uses.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.sim.render.primitives import Cylinder, perpendicular_basis

Z_NEAR = 1e-3  # mm: a hit nearer than this to the camera plane is not looked for
PAD = 1e-5     # normalized units (~0.03 px at fc ≈ 2600 px) around R


class Region(NamedTuple):
    """Rows v0:v1, columns u0:u1 of a ray grid, sampled every `step` (v0, u0 multiples of step)."""

    v0: int
    v1: int
    u0: int
    u1: int
    step: int = 1

    @property
    def shape(self) -> tuple[int, int]:
        return self.v1 - self.v0, self.u1 - self.u0

    @property
    def sample_shape(self) -> tuple[int, int]:
        s = self.step
        return -(-(self.v1 - self.v0) // s), -(-(self.u1 - self.u0) // s)

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.v0, self.v1), slice(self.u0, self.u1)

    @property
    def sample_slices(self) -> tuple[slice, slice]:
        return slice(self.v0, self.v1, self.step), slice(self.u0, self.u1, self.step)


class RayGrid:
    """The (x, y) of a grid of rays as two contiguous float32 planes, and their ranges per row/column."""

    def __init__(self, x: NDArray, y: NDArray) -> None:
        self.x = np.ascontiguousarray(x, dtype=np.float32)
        self.y = np.ascontiguousarray(y, dtype=np.float32)
        self.x.setflags(write=False)
        self.y.setflags(write=False)
        self.height, self.width = self.x.shape
        # the rows whose y range meets [y0, y1] are found by bisection in monotone envelopes of the
        # rows' ranges (a superset of them, contiguous); columns likewise with x
        self._rows_hi = np.maximum.accumulate(self.y.max(axis=1))            # non-decreasing
        self._rows_lo = np.minimum.accumulate(self.y.min(axis=1)[::-1])[::-1]  # non-decreasing
        self._cols_hi = np.maximum.accumulate(self.x.max(axis=0))
        self._cols_lo = np.minimum.accumulate(self.x.min(axis=0)[::-1])[::-1]
        self.field = (float(self.x.min()), float(self.x.max()), float(self.y.min()), float(self.y.max()))
        # the largest change of a ray from one sample to the next along a row or a column
        step_u = np.hypot(np.diff(self.x, axis=1), np.diff(self.y, axis=1)).max(initial=0.0)
        step_v = np.hypot(np.diff(self.x, axis=0), np.diff(self.y, axis=0)).max(initial=0.0)
        self.max_step = float(max(step_u, step_v))

    def region(self, corners_cam: NDArray[np.float64], step: int = 1) -> Region | None:
        """The rows and columns whose rays can meet the hull of `corners_cam` (N, 3, camera frame;
        e.g. `hull_points(prim)`), None if none can. With step 2 the region is widened to whole
        2×2 blocks of the grid (starting at even rows and columns)."""
        rect = _normalized_rect(np.asarray(corners_cam, dtype=np.float64))
        if rect is None:
            return None
        x0, x1, y0, y1 = rect
        fx0, fx1, fy0, fy1 = self.field
        if x1 < fx0 or x0 > fx1 or y1 < fy0 or y0 > fy1:
            return None
        r0, r1 = int(np.searchsorted(self._rows_hi, y0)), int(np.searchsorted(self._rows_lo, y1, "right"))
        c0, c1 = int(np.searchsorted(self._cols_hi, x0)), int(np.searchsorted(self._cols_lo, x1, "right"))
        if r0 >= r1 or c0 >= c1:
            return None
        v0, v1, u0, u1 = r0, r1, c0, c1
        if step > 1:
            v0, u0 = v0 - v0 % step, u0 - u0 % step
            v1 = min(self.height, v1 + (-(v1 - v0)) % step)
            u1 = min(self.width, u1 + (-(u1 - u0)) % step)
        return Region(int(v0), int(v1), int(u0), int(u1), step)

    def whole_region(self, step: int = 1) -> Region:
        """All of the grid (the reference renderer's region for every primitive)."""
        return Region(0, self.height, 0, self.width, step)


_RING = 16  # a cylinder's end circles are bounded by the regular 16-gons around them
_COS, _SIN = np.cos(2 * np.pi * np.arange(_RING) / _RING), np.sin(2 * np.pi * np.arange(_RING) / _RING)


def hull_points(prim: Any) -> NDArray[np.float64]:
    """Points whose convex hull contains the primitive: a cylinder's two end circles by the polygons
    circumscribing them (tighter than the corners of the square prism around it); else `corners()`."""
    if isinstance(prim, Cylinder):
        e1, e2 = perpendicular_basis(prim.axis)
        r = prim.radius_mm / np.cos(np.pi / _RING)
        ring = r * (_COS[:, None] * e1 + _SIN[:, None] * e2)
        return np.vstack([prim.base + ring, prim.base + prim.axis * prim.length_mm + ring])
    return prim.corners()


def _normalized_rect(points: NDArray[np.float64]) -> tuple[float, float, float, float] | None:
    """(x0, x1, y0, y1) around the projections of the part of hull(points) with z ≥ Z_NEAR."""
    z = points[:, 2]
    front = z >= Z_NEAR
    if not np.all(front):
        if not np.any(front):
            return None
        inside, outside = points[front], points[~front]
        # every segment from a point in front to one behind, cut at z = Z_NEAR: with the points in
        # front they span the clipped hull
        zi, zo = inside[:, 2][:, None], outside[:, 2][None, :]
        f = ((Z_NEAR - zo) / (zi - zo))[:, :, None]
        cut = (outside[None, :, :] + f * (inside[:, None, :] - outside[None, :, :])).reshape(-1, 3)
        cut[:, 2] = Z_NEAR
        points = np.vstack([inside, cut])
    xy = points[:, :2] / points[:, 2:3]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = PAD * (1.0 + np.abs(np.concatenate([lo, hi])))
    return float(lo[0] - pad[0]), float(hi[0] + pad[2]), float(lo[1] - pad[1]), float(hi[1] + pad[3])
