"""A calibrated stereo pair: two CameraModels and the pose of the right camera, Bouguet's way.

Thesis §3.1.2 (two-view geometry, eq. 3.8–3.9) and §3.2.2 (the extrinsics printed beside
Table 3.1: om = [0.0428; 0.1886; 0.0446], T = [-167.2018; -0.0786; -8.5913] mm).

Convention (Bouguet's, and OpenCV stereoCalibrate's): a point X_left in the left camera's optical
frame is X_right = R(om)·X_left + T in the right camera's frame; T in mm. "The camera frame" of
the rest of Mothership is the left camera's frame, so `T_right_left` is the 4×4 pose of the left
frame in the right frame (p_right = T_right_left @ p_left), and `T_robot_camera` (thesis ^R T_C,
eq. 6.5) is the pose of the left camera frame in the robot frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.camera import CameraModel
from core.frames import invert_transform, make_transform, rotation_from_rotvec
from core.validation import as_array, as_transform

# Sample count of an epipolar polyline across the image (a curve once distortion is applied).
_EPIPOLAR_SAMPLES = 256


@dataclass(frozen=True, eq=False)
class StereoRig:
    """left, right: CameraModel.  om (3,): Rodrigues vector of R_right_left.  T (3,): mm.

    T_robot_camera: optional (4, 4) pose of the left camera frame in the robot frame.
    om_std, T_std: optional (3,) 1σ uncertainties of the extrinsics (Bouguet's om_error/3, T_error/3).
    """

    left: CameraModel
    right: CameraModel
    om: NDArray[np.float64]
    T: NDArray[np.float64]
    T_robot_camera: NDArray[np.float64] | None = None
    om_std: NDArray[np.float64] | None = field(default=None)
    T_std: NDArray[np.float64] | None = field(default=None)

    def __post_init__(self) -> None:
        for name in ("left", "right"):
            if not isinstance(getattr(self, name), CameraModel):
                raise ValueError(f"{name}: expected a CameraModel, got {type(getattr(self, name)).__name__}")
        object.__setattr__(self, "om", _frozen(as_array("om", self.om, (3,))))
        T = as_array("T", self.T, (3,))
        if not np.any(T):
            raise ValueError("T: the baseline is zero; the two cameras must be at different places")
        object.__setattr__(self, "T", _frozen(T))
        if self.T_robot_camera is not None:
            object.__setattr__(self, "T_robot_camera", _frozen(as_transform("T_robot_camera", self.T_robot_camera)))
        for name in ("om_std", "T_std"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _frozen(as_array(name, getattr(self, name), (3,))))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StereoRig):
            return NotImplemented
        return (self.left == other.left and self.right == other.right
                and np.array_equal(self.om, other.om) and np.array_equal(self.T, other.T)
                and _optional_equal(self.T_robot_camera, other.T_robot_camera)
                and _optional_equal(self.om_std, other.om_std) and _optional_equal(self.T_std, other.T_std))

    __hash__ = None  # type: ignore[assignment]

    # --- extrinsics -------------------------------------------------------------------------

    @property
    def R_right_left(self) -> NDArray[np.float64]:
        """(3, 3) R(om): rotates left-frame coordinates into the right frame (a fresh copy each call)."""
        # om is frozen, so R(om) is computed once (scipy's Rotation costs ~70 µs, and a selection or a
        # tracked frame asks several times); callers get a copy they may write to.
        cached = self.__dict__.get("_R_right_left")
        if cached is None:
            cached = rotation_from_rotvec(np.array(self.om))  # a writable input: scipy refuses read-only ones
            object.__setattr__(self, "_R_right_left", cached)
        return cached.copy()

    @property
    def T_right_left(self) -> NDArray[np.float64]:
        """(4, 4) pose of the left camera frame in the right camera frame: [[R(om), T], [0, 1]]."""
        return make_transform(self.R_right_left, self.T)

    @property
    def T_left_right(self) -> NDArray[np.float64]:
        """(4, 4) pose of the right camera frame in the left camera frame (its centre is −Rᵀ T)."""
        return invert_transform(self.T_right_left)

    @property
    def baseline_mm(self) -> float:
        """Distance between the two camera centres, |T| in mm."""
        return float(np.linalg.norm(self.T))

    def with_T_robot_camera(self, T_robot_camera: ArrayLike | None) -> StereoRig:
        """A copy of this rig with `T_robot_camera` replaced (None removes it)."""
        return dataclasses.replace(self, T_robot_camera=T_robot_camera)

    # --- epipolar geometry ------------------------------------------------------------------

    def essential_matrix(self) -> NDArray[np.float64]:
        """(3, 3) E = [T]× R, so x̂_rightᵀ E x̂_left = 0 for undistorted normalized (x, y, 1)."""
        return _skew(self.T) @ self.R_right_left

    def fundamental_matrix(self) -> NDArray[np.float64]:
        """(3, 3) F = K_right⁻ᵀ E K_left⁻¹ of eq. 3.8 (x'ᵀ F x = 0), scaled to unit Frobenius norm.

        F relates *ideal* (undistorted) pixel coordinates, i.e. K·(x, y, 1) of the normalized
        points from `CameraModel.undistort_pixels`; raw clicked pixels must be undistorted first,
        or use `epipolar_line_right`, which follows the distortion.
        """
        F = np.linalg.inv(self.right.K).T @ self.essential_matrix() @ np.linalg.inv(self.left.K)
        return F / np.linalg.norm(F)

    def epipolar_line_right(self, pixel_left: ArrayLike) -> NDArray[np.float64]:
        """The epipolar curve (M, 2) in the right image, in distorted pixels, of a left pixel (2,).

        Lens distortion bends the straight epipolar line into a curve, so it is returned as a
        polyline: the straight line of the undistorted normalized plane, sampled uniformly across
        the image's extent, restricted to points that lie in front of both cameras, distorted and
        kept where it falls inside the image (ordered along the line; M = 0 if it misses the image).
        Samples are ~5 px apart, so the polyline's ends lie within one spacing of the image border.
        """
        return _epipolar_polyline(self.left, self.right, self.R_right_left, self.T, pixel_left, "pixel_left")

    def epipolar_line_left(self, pixel_right: ArrayLike) -> NDArray[np.float64]:
        """The epipolar curve (M, 2) in the left image of a right pixel (2,); see `epipolar_line_right`."""
        R = self.R_right_left.T
        return _epipolar_polyline(self.right, self.left, R, -R @ self.T, pixel_right, "pixel_right")


def _epipolar_polyline(source: CameraModel, target: CameraModel, R_target_source: NDArray[np.float64],
                       t_target_source: NDArray[np.float64], pixel: ArrayLike, name: str) -> NDArray[np.float64]:
    pixel = as_array(name, pixel, (2,))
    ray = np.append(source.undistort_pixels(pixel[None, :])[0], 1.0)  # direction in the source frame
    a = R_target_source @ ray            # the ray's direction in the target frame
    t = t_target_source                  # the source centre in the target frame
    # The line through the images of all ray points λ·a + t (λ > 0) in the target's normalized plane.
    line = np.cross(a, t)
    box_min, box_max = _normalized_extent(target)
    samples = _clip_line_to_box(line, box_min, box_max, _EPIPOLAR_SAMPLES)
    if len(samples) == 0:
        return np.zeros((0, 2))
    # Keep samples q that are the image of a ray point with positive depth in both cameras:
    # q ∝ a + ρ t with inverse depth ρ = 1/λ ≥ 0 and a_z + ρ t_z > 0.
    homog = np.column_stack([samples, np.ones(len(samples))])
    # q × (a + ρ t) = 0  →  ρ (q × t) = −(q × a): least squares in ρ.
    qt = np.cross(homog, t)
    qa = np.cross(homog, a)
    rho = -np.einsum("ij,ij->i", qt, qa) / np.maximum(np.einsum("ij,ij->i", qt, qt), 1e-300)
    depth_ok = (rho >= 0.0) & (a[2] + rho * t[2] > 0.0)
    samples = samples[depth_ok]
    if len(samples) == 0:
        return np.zeros((0, 2))
    pixels = target.normalized_to_pixels(samples)
    return pixels[target.contains_pixels(pixels)]


def _normalized_extent(camera: CameraModel) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bounding box (min (2,), max (2,)) of the image border in undistorted normalized coordinates."""
    w, h = camera.width_px - 0.5, camera.height_px - 0.5
    s = np.linspace(0.0, 1.0, 33)
    border = np.concatenate([
        np.column_stack([-0.5 + s * (w + 0.5), np.full_like(s, -0.5)]),
        np.column_stack([-0.5 + s * (w + 0.5), np.full_like(s, h)]),
        np.column_stack([np.full_like(s, -0.5), -0.5 + s * (h + 0.5)]),
        np.column_stack([np.full_like(s, w), -0.5 + s * (h + 0.5)]),
    ])
    normalized = camera.undistort_pixels(border)
    low, high = normalized.min(axis=0), normalized.max(axis=0)
    margin = 0.02 * (high - low)
    return low - margin, high + margin


def _clip_line_to_box(line: NDArray[np.float64], low: NDArray[np.float64], high: NDArray[np.float64],
                      count: int) -> NDArray[np.float64]:
    """`count` points evenly spaced on the part of line l·(x, y, 1) = 0 inside the box (or none)."""
    a, b, c = line
    norm = np.hypot(a, b)
    if norm == 0.0:
        return np.zeros((0, 2))
    point = -c * np.array([a, b]) / norm**2      # closest point of the line to the origin
    direction = np.array([-b, a]) / norm
    t_low, t_high = -np.inf, np.inf
    for axis in range(2):
        if abs(direction[axis]) < 1e-15:
            if not low[axis] <= point[axis] <= high[axis]:
                return np.zeros((0, 2))
            continue
        t1 = (low[axis] - point[axis]) / direction[axis]
        t2 = (high[axis] - point[axis]) / direction[axis]
        t_low, t_high = max(t_low, min(t1, t2)), min(t_high, max(t1, t2))
    if t_low >= t_high:
        return np.zeros((0, 2))
    steps = np.linspace(t_low, t_high, count)
    return point + steps[:, None] * direction


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _optional_equal(a: NDArray[np.float64] | None, b: NDArray[np.float64] | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(a, b)


def _frozen(array: NDArray[np.float64]) -> NDArray[np.float64]:
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array
