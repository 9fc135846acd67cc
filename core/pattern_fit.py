"""Place all four teats from incomplete clicks by fitting the cow's stored teat pattern.

Why: the operator clicks the four teat ends in the left and right stereo images, but a teat may
be outside one camera's image (about 2 % of the simulated herd: the rear teats above the top of
the right image, or a front teat below the bottom of the left one) or hidden in it. A teat seen
in one image only cannot be triangulated. If the cow has a stored `TeatPattern` (core/teat_pattern.py:
the four tips in her own cluster frame), the teats can still all be placed: the pattern's pose is
fitted to whatever was clicked, and the fitted pattern gives every tip.

Model: tip_i = Rz(ψ) · p_i + t, with p_i the pattern's points and T_robot_cluster = [Rz(ψ) | t].
Four unknowns (yaw ψ about the robot's z axis and the translation t), not six, for the reason
the pattern is stored the way it is: the cluster frame's z is exactly up, and gravity fixes "up"
in the robot frame too, so the cow can only move on the platform and turn about the vertical.
The fit minimises the sum of squared reprojection errors (pixels) of the transformed pattern
points over the clicked points of both cameras (the maximum-likelihood pose for isotropic click
noise in raw pixels), by Gauss–Newton with step halving on analytic Jacobians, started from a
triangulation of the teats clicked in both images (midpoint method) and a 2-D Procrustes of the
pattern's xy onto them (yaw) with the centroid difference (translation).

Requirements (ValueError naming the field and the fix otherwise): every teat clicked in at least
one image, and at least two teats clicked in both images (two triangulated teats give the
starting yaw, and they fix the pose without leaning on one camera's depth-blind rays alone).

Uncertainty: `covariance_robot_mm2` is the first-order covariance of each fitted tip from the
click noise only, σ²(JᵀJ)⁻¹ on (ψ, t) with J the pixel Jacobian of the residuals, propagated to
each tip through ∂tip/∂(ψ, t). It does NOT include the pattern's own error — how far her udder
has changed since the pattern was stored (the exponential update in `TeatPattern.updated` follows
a lactation's drift, not today's fill) — which for a teat seen in one image only adds directly to
its placement error; `residual_px`/`rms_px` are the place to notice a pattern that no longer fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import make_transform, rotation_z, transform_points
from core.stereo_rig import StereoRig
from core.teat_pattern import TeatPattern
from core.triangulation import triangulate
from core.validation import as_finite_scalar

__all__ = ["PatternFit", "fit_pattern_to_clicks"]

_SIDES = ("left", "right")
# Gauss–Newton stops when the largest tip moves less than this (mm) in a step, or after this many.
_GN_TOL_MM = 1e-11
_GN_MAX_ITER = 50
_MAX_HALVINGS = 30


@dataclass(frozen=True, eq=False)
class PatternFit:
    """Result of `fit_pattern_to_clicks`.

    T_robot_cluster: (4, 4) pose of the cow's cluster frame in the robot frame (a rotation about
        z — yaw — and a translation only).
    tips_robot_mm: (4, 3) = pattern.tips_in(T_robot_cluster), teats 1–4.
    covariance_robot_mm2: (4, 3, 3) first-order covariance of each fitted tip from the click noise
        (sigma_px); NOT including the pattern's own error.
    residual_px: "left"/"right" -> (4,) reprojection distance per click (px), NaN where not clicked.
    rms_px: RMS reprojection error over the clicked points (px).
    clicked: "left"/"right" -> (4,) bool, which teats were clicked in that image.
    """

    T_robot_cluster: NDArray[np.float64]
    tips_robot_mm: NDArray[np.float64]
    covariance_robot_mm2: NDArray[np.float64]
    residual_px: dict[str, NDArray[np.float64]]
    rms_px: float
    clicked: dict[str, NDArray[np.bool_]]


def fit_pattern_to_clicks(rig: StereoRig, pattern: TeatPattern, pixels_left: ArrayLike, pixels_right: ArrayLike,
                          *, sigma_px: float = 1.0) -> PatternFit:
    """Fit the pose (yaw about z, translation) of `pattern` to the clicked teats of both images.

    pixels_left, pixels_right: (4, 2) in teat order 1–4; a row of NaN means "not clicked in that
    image". sigma_px: standard deviation of each clicked pixel coordinate (> 0), for the covariance.
    See the module doc for the model and what the covariance leaves out.
    """
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig: expected a StereoRig, got {type(rig).__name__}")
    if rig.T_robot_camera is None:
        raise ValueError("rig.T_robot_camera: not set; the fit needs the left camera's pose in the robot frame "
                         "(run the hand–eye calibration, or give it with rig.with_T_robot_camera)")
    if not isinstance(pattern, TeatPattern):
        raise ValueError(f"pattern: expected a TeatPattern, got {type(pattern).__name__}; "
                         "build one with TeatPattern.from_tips")
    pixels = {"left": _clicks("pixels_left", pixels_left), "right": _clicks("pixels_right", pixels_right)}
    sigma = as_finite_scalar("sigma_px", sigma_px, positive=True)
    clicked = {side: ~np.isnan(pixels[side][:, 0]) for side in _SIDES}
    _check_coverage(clicked)

    model = _Model(rig, np.asarray(pattern.points_mm, dtype=np.float64), pixels, clicked)
    params = _minimise(model, _initial_guess(rig, pattern, pixels, clicked))

    residual, J = model.residuals(params, with_jacobian=True)
    covariance_params = sigma**2 * np.linalg.inv(J.T @ J)
    G = model.tip_jacobian(params)                                   # (4, 3, 4)
    covariance_tips = np.einsum("nip,pq,njq->nij", G, covariance_params, G)
    covariance_tips = 0.5 * (covariance_tips + np.swapaxes(covariance_tips, 1, 2))

    T_robot_cluster = make_transform(rotation_z(params[0]), params[1:])
    distances = np.linalg.norm(residual.reshape(-1, 2), axis=1)
    residual_px: dict[str, NDArray[np.float64]] = {}
    start = 0
    for side in _SIDES:
        per_teat = np.full(4, np.nan)
        count = int(clicked[side].sum())
        per_teat[clicked[side]] = distances[start:start + count]
        start += count
        residual_px[side] = _frozen(per_teat)
    return PatternFit(
        T_robot_cluster=_frozen(T_robot_cluster),
        tips_robot_mm=_frozen(pattern.tips_in(T_robot_cluster)),
        covariance_robot_mm2=_frozen(covariance_tips),
        residual_px=residual_px,
        rms_px=float(np.sqrt(np.mean(distances**2))),
        clicked={side: _frozen(clicked[side]) for side in _SIDES},
    )


# --- validation ---------------------------------------------------------------------------------

def _clicks(name: str, value: ArrayLike) -> NDArray[np.float64]:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected numbers of shape (4, 2) (NaN rows for teats not clicked), "
                         f"got {value!r:.80}") from error
    if array.shape != (4, 2):
        raise ValueError(f"{name}: expected shape (4, 2), one (u, v) row per teat 1–4 (NaN rows for teats "
                         f"not clicked), got {array.shape}")
    for i, row in enumerate(array):
        nan = np.isnan(row)
        if nan.any() and not nan.all():
            raise ValueError(f"{name}[{i}]: teat {i + 1} has one coordinate NaN and one not ({row}); "
                             "give both (clicked) or make the whole row NaN (not clicked)")
        if not nan.any() and not np.all(np.isfinite(row)):
            raise ValueError(f"{name}[{i}]: teat {i + 1}'s pixel {row} is not finite; "
                             "a clicked pixel must be two finite numbers (NaN for the whole row if not clicked)")
    return array


def _check_coverage(clicked: dict[str, NDArray[np.bool_]]) -> None:
    for i in range(4):
        if not clicked["left"][i] and not clicked["right"][i]:
            raise ValueError(f"pixels_left[{i}] and pixels_right[{i}]: teat {i + 1} is clicked in neither image; "
                             "click it in at least one")
    both = np.flatnonzero(clicked["left"] & clicked["right"])
    if len(both) < 2:
        which = "no teat is" if len(both) == 0 else f"only teat {both[0] + 1} is"
        raise ValueError(f"pixels_left/pixels_right: {which} clicked in both images; the pattern's pose needs two; "
                         "click another teat in both images")


# --- model --------------------------------------------------------------------------------------

class _Model:
    """Residuals (reprojected − clicked, px; left clicks then right, u/v interleaved) for (ψ, tx, ty, tz)."""

    def __init__(self, rig: StereoRig, points: NDArray[np.float64], pixels: dict[str, NDArray[np.float64]],
                 clicked: dict[str, NDArray[np.bool_]]) -> None:
        T_camera_robot = np.linalg.inv(np.asarray(rig.T_robot_camera, dtype=np.float64))
        self.A_left = T_camera_robot[:3, :3]
        self.b_left = T_camera_robot[:3, 3]
        self.R_right_left = np.asarray(rig.R_right_left, dtype=np.float64)
        self.T_right_left = np.asarray(rig.T, dtype=np.float64)
        self.cameras = {"left": rig.left, "right": rig.right}
        self.points = points
        self.clicked = clicked
        self.observed = np.concatenate([pixels[side][clicked[side]] for side in _SIDES]).ravel()

    def tips(self, params: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.points @ rotation_z(params[0]).T + params[1:]

    def tip_jacobian(self, params: NDArray[np.float64]) -> NDArray[np.float64]:
        """(4, 3, 4): ∂tip_i/∂(ψ, tx, ty, tz)."""
        rotated = self.points @ rotation_z(params[0]).T
        G = np.zeros((4, 3, 4))
        G[:, 0, 0] = -rotated[:, 1]   # ∂(Rz p)/∂ψ = ẑ × (Rz p)
        G[:, 1, 0] = rotated[:, 0]
        G[:, :, 1:] = np.eye(3)
        return G

    def in_cameras(self, params: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        left = self.tips(params) @ self.A_left.T + self.b_left
        return {"left": left, "right": left @ self.R_right_left.T + self.T_right_left}

    def in_front(self, params: NDArray[np.float64]) -> bool:
        cam = self.in_cameras(params)
        return all(np.all(cam[side][self.clicked[side], 2] > 0.0) for side in _SIDES)

    def residuals(self, params: NDArray[np.float64], *, with_jacobian: bool
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        cam = self.in_cameras(params)
        G = self.tip_jacobian(params) if with_jacobian else None
        predicted, jacobians = [], []
        for side in _SIDES:
            mask = self.clicked[side]
            if not mask.any():
                continue
            camera = self.cameras[side]
            if with_jacobian:
                pixels, J_point = camera.project_with_jacobian(cam[side][mask])       # (n, 2, 3)
                d_cam_d_robot = self.A_left if side == "left" else self.R_right_left @ self.A_left
                jacobians.append(np.einsum("nac,cd,ndp->nap", J_point, d_cam_d_robot, G[mask]).reshape(-1, 4))
            else:
                pixels = camera.project(cam[side][mask])
            predicted.append(pixels)
        residual = np.concatenate(predicted).ravel() - self.observed
        return residual, (np.concatenate(jacobians) if with_jacobian else None)


def _initial_guess(rig: StereoRig, pattern: TeatPattern, pixels: dict[str, NDArray[np.float64]],
                   clicked: dict[str, NDArray[np.bool_]]) -> NDArray[np.float64]:
    """(ψ, t) from the teats clicked in both images: midpoint triangulation, 2-D Procrustes for yaw."""
    both = clicked["left"] & clicked["right"]
    points_left = triangulate(rig, pixels["left"][both], pixels["right"][both], method="midpoint").points_mm
    measured = transform_points(rig.T_robot_camera, points_left)
    model = np.asarray(pattern.points_mm, dtype=np.float64)[both]
    m_centre, q_centre = model.mean(axis=0), measured.mean(axis=0)
    p, q = model[:, :2] - m_centre[:2], measured[:, :2] - q_centre[:2]
    yaw = float(np.arctan2(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]), np.sum(p[:, 0] * q[:, 0] + p[:, 1] * q[:, 1])))
    t = q_centre - rotation_z(yaw) @ m_centre
    return np.concatenate([[yaw], t])


def _minimise(model: _Model, params: NDArray[np.float64]) -> NDArray[np.float64]:
    """Gauss–Newton on the summed squared pixel residuals, halving a step that does not lower the cost."""
    if not model.in_front(params):
        raise ValueError("pixels_left/pixels_right: the clicked teats triangulate behind a camera; "
                         "check that the clicks in the two images are the same teats")
    radius = float(np.max(np.linalg.norm(model.points[:, :2], axis=1)))
    residual, J = model.residuals(params, with_jacobian=True)
    cost = float(residual @ residual)
    for _ in range(_GN_MAX_ITER):
        step = -np.linalg.lstsq(J, residual, rcond=None)[0]
        accepted = False
        for _ in range(_MAX_HALVINGS):
            candidate = params + step
            if model.in_front(candidate):
                new_residual, _ = model.residuals(candidate, with_jacobian=False)
                new_cost = float(new_residual @ new_residual)
                if new_cost <= cost:
                    accepted = True
                    break
            step = 0.5 * step
        if not accepted:
            break                       # at the minimum to round-off: no step lowers the cost
        params = candidate
        params[0] = float(np.arctan2(np.sin(params[0]), np.cos(params[0])))
        residual, J = model.residuals(params, with_jacobian=True)
        cost = float(residual @ residual)
        if abs(step[0]) * radius + float(np.max(np.abs(step[1:]))) < _GN_TOL_MM:
            break
    return params


def _frozen(array: NDArray) -> NDArray:
    array = np.array(array)
    array.setflags(write=False)
    return array
