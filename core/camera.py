"""One camera's intrinsic model: pinhole with skew and Brown distortion, in Bouguet's names.

Thesis §3.1.1 (eq. 3.4–3.6, the calibration matrix K) and §3.2.2 (the Bouguet toolbox model
with radial and tangential "plumb line" distortion, Table 3.1). The model, for a point
(X, Y, Z) in the camera's optical frame (x right, y down, z forward, mm):

    x = X / Z,  y = Y / Z                                  (undistorted normalized coordinates)
    r² = x² + y²
    radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
    x_d = radial·x + 2 p1 x y + p2 (r² + 2 x²)
    y_d = radial·y + p1 (r² + 2 y²) + 2 p2 x y
    u = fc[0] (x_d + alpha_c y_d) + cc[0]
    v = fc[1] y_d + cc[1]

with kc = [k1, k2, p1, p2, k3]: the same order and meaning as OpenCV's distCoeffs, so `K` and
`dist_coeffs` can be handed to cv2 directly. Pixel convention (Bouguet and OpenCV alike): (0, 0)
is the centre of the upper-left pixel, so the image covers [-0.5, width-0.5] × [-0.5, height-0.5].

Points behind the camera: `project` raises ValueError naming `points_cam` (a point with Z ≤ 0
has no image; returning a number for it would be a silent lie). A renderer that may hold such
points filters them first with `in_front(points_cam)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array, as_finite_scalar, as_points

# Undistortion (Newton on the 2×2 distortion map) stops when the step is below this, in
# normalized units (1e-15 ≈ 3e-12 px at fc ≈ 2600 px), or after this many iterations.
_UNDISTORT_TOL = 1e-15
_UNDISTORT_MAX_ITER = 50
_SCALAR_UNDISTORT_MAX_POINTS = 8  # up to this many points, undistorted on Python floats


@dataclass(frozen=True, eq=False)
class IntrinsicsStd:
    """1σ standard deviations of a camera's calibrated intrinsics (same shapes as CameraModel's).

    Bouguet prints `fc_error` etc., which are ≈ 3σ (his documentation says so); divide by 3 before
    putting them here.
    """

    fc: NDArray[np.float64]
    cc: NDArray[np.float64]
    alpha_c: float
    kc: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "fc", _frozen(as_array("fc_std", self.fc, (2,))))
        object.__setattr__(self, "cc", _frozen(as_array("cc_std", self.cc, (2,))))
        object.__setattr__(self, "alpha_c", as_finite_scalar("alpha_c_std", self.alpha_c))
        object.__setattr__(self, "kc", _frozen(as_array("kc_std", self.kc, (5,))))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, IntrinsicsStd):
            return NotImplemented
        return (np.array_equal(self.fc, other.fc) and np.array_equal(self.cc, other.cc)
                and self.alpha_c == other.alpha_c and np.array_equal(self.kc, other.kc))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics of one camera (Bouguet's fc, cc, alpha_c, kc; pixels) and its image size.

    fc: (2,) focal lengths in pixels (Table 3.1 labels them "mm"; they are pixels).
    cc: (2,) principal point in pixels.  alpha_c: skew, the angle term so K[0, 1] = alpha_c·fc[0].
    kc: (5,) [k1, k2, p1, p2, k3].  width_px, height_px: image size.
    std: optional 1σ uncertainties of the intrinsics (carried through calibration files).
    """

    fc: NDArray[np.float64]
    cc: NDArray[np.float64]
    alpha_c: float
    kc: NDArray[np.float64]
    width_px: int
    height_px: int
    std: IntrinsicsStd | None = field(default=None)

    def __post_init__(self) -> None:
        fc = as_array("fc", self.fc, (2,))
        if np.any(fc <= 0):
            raise ValueError(f"fc: focal lengths must be > 0 pixels, got {fc}")
        object.__setattr__(self, "fc", _frozen(fc))
        object.__setattr__(self, "cc", _frozen(as_array("cc", self.cc, (2,))))
        object.__setattr__(self, "alpha_c", as_finite_scalar("alpha_c", self.alpha_c))
        object.__setattr__(self, "kc", _frozen(as_array("kc", self.kc, (5,))))
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name}: expected a positive integer number of pixels, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.std is not None and not isinstance(self.std, IntrinsicsStd):
            raise ValueError(f"std: expected IntrinsicsStd or None, got {type(self.std).__name__}")

    # Arrays make the generated __eq__ ambiguous, so compare them explicitly (exactly).
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (np.array_equal(self.fc, other.fc) and np.array_equal(self.cc, other.cc)
                and self.alpha_c == other.alpha_c and np.array_equal(self.kc, other.kc)
                and self.width_px == other.width_px and self.height_px == other.height_px
                and self.std == other.std)

    __hash__ = None  # type: ignore[assignment]

    @property
    def K(self) -> NDArray[np.float64]:
        """(3, 3) calibration matrix of eq. 3.6, with skew s = alpha_c·fc[0] (Bouguet's KK)."""
        return np.array([
            [self.fc[0], self.alpha_c * self.fc[0], self.cc[0]],
            [0.0, self.fc[1], self.cc[1]],
            [0.0, 0.0, 1.0],
        ])

    @property
    def dist_coeffs(self) -> NDArray[np.float64]:
        """(5,) [k1, k2, p1, p2, k3], as OpenCV's distCoeffs."""
        return self.kc.copy()

    @property
    def image_size(self) -> tuple[int, int]:
        """(width_px, height_px), the order OpenCV calls imageSize."""
        return self.width_px, self.height_px

    # --- projection -------------------------------------------------------------------------

    def project(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) of points (N, 3) in this camera's frame (mm). Z ≤ 0 → ValueError."""
        points = self._points_in_front(points_cam)
        return self.normalized_to_pixels(points[:, :2] / points[:, 2:3])

    def project_with_jacobian(self, points_cam: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(pixels (N, 2), J (N, 2, 3)) with J[i] = ∂(u, v)/∂(X, Y, Z) at point i (px/mm), analytic."""
        points = self._points_in_front(points_cam)
        inv_z = 1.0 / points[:, 2]
        normalized = points[:, :2] * inv_z[:, None]
        distorted, d_distorted = self._distort(normalized, with_jacobian=True)
        pixels = self._distorted_to_pixels(distorted)
        # ∂pixel/∂distorted is the upper-left 2×2 of K.
        A = np.array([[self.fc[0], self.alpha_c * self.fc[0]], [0.0, self.fc[1]]])
        # ∂normalized/∂point: [[1/Z, 0, −x/Z], [0, 1/Z, −y/Z]].
        d_normalized = np.zeros((len(points), 2, 3))
        d_normalized[:, 0, 0] = inv_z
        d_normalized[:, 1, 1] = inv_z
        d_normalized[:, :, 2] = -normalized * inv_z[:, None]
        J = np.einsum("ab,nbc,ncd->nad", A, d_distorted, d_normalized)
        return pixels, J

    def normalized_to_pixels(self, normalized: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) of undistorted normalized coordinates (N, 2) = (X/Z, Y/Z): distort, then K."""
        points = as_points("normalized", normalized, dim=2)
        distorted, _ = self._distort(points, with_jacobian=False)
        return self._distorted_to_pixels(distorted)

    def undistort_pixels(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Undistorted normalized coordinates (N, 2) of pixels (N, 2): the inverse of `normalized_to_pixels`.

        K⁻¹ gives the distorted normalized point exactly; the distortion is then inverted by
        Bouguet's fixed-point start (x = (x_d − tangential)/radial, as comp_distortion_oulu.m) and
        Newton steps on the analytic 2×2 Jacobian, which reach ~1e-12 px even in the corners where
        the fixed-point iteration alone converges slowly.
        """
        px = as_points("pixels", pixels, dim=2)
        y_d = (px[:, 1] - self.cc[1]) / self.fc[1]
        x_d = (px[:, 0] - self.cc[0]) / self.fc[0] - self.alpha_c * y_d
        target = np.column_stack([x_d, y_d])
        if not np.any(self.kc):
            return target
        kc = tuple(float(k) for k in self.kc)
        if len(px) <= _SCALAR_UNDISTORT_MAX_POINTS:
            # A few points (a selection's four, one tracked tip): the same iteration on Python floats, a
            # point at a time, is several times faster than numpy's per-call cost on 4-element arrays
            points = [_invert_distortion(u, v, kc) for u, v in zip(x_d.tolist(), y_d.tolist())]
            return np.array(points, dtype=np.float64).reshape(-1, 2)
        x, y = _invert_distortion(x_d, y_d, kc)
        return np.column_stack([x, y])

    # --- helpers for callers ----------------------------------------------------------------

    def in_front(self, points_cam: ArrayLike) -> NDArray[np.bool_]:
        """(N,) mask of points with Z > 0 (those `project` accepts)."""
        return as_points("points_cam", points_cam)[:, 2] > 0.0

    def contains_pixels(self, pixels: ArrayLike) -> NDArray[np.bool_]:
        """(N,) mask of pixels inside the image area [-0.5, width-0.5] × [-0.5, height-0.5]."""
        px = as_points("pixels", pixels, dim=2)
        return ((px[:, 0] >= -0.5) & (px[:, 0] <= self.width_px - 0.5)
                & (px[:, 1] >= -0.5) & (px[:, 1] <= self.height_px - 0.5))

    # --- internals --------------------------------------------------------------------------

    def _points_in_front(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        points = as_points("points_cam", points_cam)
        behind = np.flatnonzero(points[:, 2] <= 0.0)
        if behind.size:
            raise ValueError(f"points_cam: {behind.size} point(s) are not in front of the camera (Z ≤ 0), "
                             f"first at index {behind[0]}: {points[behind[0]]}; filter with in_front()")
        return points

    def _distorted_to_pixels(self, distorted: NDArray[np.float64]) -> NDArray[np.float64]:
        u = self.fc[0] * (distorted[:, 0] + self.alpha_c * distorted[:, 1]) + self.cc[0]
        v = self.fc[1] * distorted[:, 1] + self.cc[1]
        return np.column_stack([u, v])

    def _distort(self, normalized: NDArray[np.float64], *, with_jacobian: bool
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Distorted normalized (N, 2) and, if asked, ∂distorted/∂normalized (N, 2, 2)."""
        k1, k2, p1, p2, k3 = self.kc
        x, y = normalized[:, 0], normalized[:, 1]
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x_d = radial * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        y_d = radial * y + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        distorted = np.column_stack([x_d, y_d])
        if not with_jacobian:
            return distorted, None
        # ∂radial/∂r² = k1 + 2 k2 r² + 3 k3 r⁴, and ∂r²/∂x = 2x.
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        J = np.empty((len(normalized), 2, 2))
        J[:, 0, 0] = radial + 2.0 * xx * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        J[:, 0, 1] = 2.0 * xy * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 0] = 2.0 * xy * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 1] = radial + 2.0 * yy * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        return distorted, J


def _invert_distortion(x_d: Any, y_d: Any, kc: tuple[float, float, float, float, float]) -> tuple[Any, Any]:
    """Undistorted normalized (x, y) of distorted (x_d, y_d): floats, or arrays of points iterated together.

    Bouguet's fixed-point start (x = (x_d − tangential)/radial, as comp_distortion_oulu.m), then Newton
    steps with the 2×2 Jacobian of `CameraModel._distort` inverted in closed form, until a step is below
    _UNDISTORT_TOL (~1e-12 px even in the corners, where the fixed point alone converges slowly)."""
    k1, k2, p1, p2, k3 = kc
    x, y = x_d, y_d
    for _ in range(5):  # a few fixed-point steps: a good start for Newton
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x, y = (x_d - dx) / radial, (y_d - dy) / radial
    scalar = not isinstance(x, np.ndarray)
    for _ in range(_UNDISTORT_MAX_ITER):
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        error_x = radial * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx) - x_d
        error_y = radial * y + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy - y_d
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        j_xx = radial + 2.0 * xx * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        j_xy = 2.0 * xy * d_radial + 2.0 * p1 * x + 2.0 * p2 * y   # = j_yx
        j_yy = radial + 2.0 * yy * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j_xx * j_yy - j_xy * j_xy
        step_x = (j_yy * error_x - j_xy * error_y) / det
        step_y = (j_xx * error_y - j_xy * error_x) / det
        x, y = x - step_x, y - step_y
        if scalar:
            finite, largest = math.isfinite(x) and math.isfinite(y), max(abs(step_x), abs(step_y))
        else:
            finite = bool(np.isfinite(x).all() and np.isfinite(y).all())
            largest = max(np.abs(step_x).max(initial=0.0), np.abs(step_y).max(initial=0.0))
        if not finite:
            raise ValueError("pixels: undistortion diverged; the pixels lie far outside the "
                             "region where the distortion model is invertible")
        if largest < _UNDISTORT_TOL:
            break
    return x, y


def _frozen(array: NDArray[np.float64]) -> NDArray[np.float64]:
    """A read-only copy, so a frozen dataclass's arrays cannot be changed in place either."""
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array
