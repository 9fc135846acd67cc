"""From eight clicked pixels to teat estimates, a misidentification verdict and a placement.

The thesis's §3.2.3–3.2.5 chain, in one place the API, the executor's benchmarks and the
experiments share: triangulate (core/triangulation.py), move into the robot frame with the
calibration's T_robot_camera, check the four tips against the cow's stored pattern
(core/misid/pattern_check.py — repair one misidentified teat, refuse two), then place the
effector (core/placement.py). Pure computation on its inputs; no devices, no I/O.

`SelectionResult.teats` are the measurements, `SelectionResult.estimates` the final estimate of
each teat (what the placement used): a teat the pattern check repaired is its pattern prediction
there (`source == "repaired"`, its measurement kept in `measured_robot_mm`), a relabelled one the
measurement that turned out to be that teat.

A teat not visible in one image (outside it, or hidden by a leg) is a row of NaN in that
image's pixels. With the cow's stored pattern the pattern's pose is fitted to every click made
(core/pattern_fit.py) and that teat is placed from it (`TeatEstimate.source == "pattern"`, its
covariance the fit's plus the pattern's own σ², `PATTERN_SIGMA_MM`); the teats clicked in both
images stay triangulated ("stereo"). The fit replaces the misidentification check, which needs
four measured tips: clicks that do not fit the pattern (RMS over `PATTERN_FIT_MAX_RMS_SIGMA`
click σ) are refused as a misidentification would be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants
from core.frames import transform_points
from core.misid.pattern_check import MisidVerdict, check_against_pattern
from core.placement import Placement, plan_placement
from core.stereo_rig import StereoRig
from core.teat_pattern import TeatPattern
from core.triangulation import triangulate
from core.validation import as_points

TEAT_IDS = (1, 2, 3, 4)
# The stored pattern's own 1σ (mm) per axis: what the misidentification check assumes
# (core/misid/pattern_check.py `pattern_sigma_mm`), added to a pattern-placed teat's covariance.
PATTERN_SIGMA_MM = 0.5
# Clicks whose reprojection RMS against the fitted pattern exceeds this many click σ do not fit it.
PATTERN_FIT_MAX_RMS_SIGMA = 4.0


@dataclass(frozen=True, eq=False)
class TeatEstimate:
    """One teat: camera_mm / robot_mm (3,), sigma_mm (3,) 1σ per robot axis, covariance_robot_mm2
    (3, 3), residual_px (2,) reprojection error in the left and right image (NaN where it was not
    clicked; for a repaired teat, how far its clicks are from where the repair puts it);
    source: "stereo" (clicked in both images, triangulated), "pattern" (placed from the cow's
    stored pattern fitted to the clicks) or "repaired" (measured, but the pattern check found it
    misidentified and replaced it with her pattern's prediction);
    measured_robot_mm (3,): where the triangulation put it (None: not triangulated, "pattern")."""

    teat: int
    camera_mm: NDArray[np.float64]
    robot_mm: NDArray[np.float64]
    sigma_mm: NDArray[np.float64]
    covariance_robot_mm2: NDArray[np.float64]
    residual_px: NDArray[np.float64]
    source: str = "stereo"
    measured_robot_mm: NDArray[np.float64] | None = None


@dataclass(frozen=True, eq=False)
class SelectionResult:
    """teats: the four measured estimates, in the order clicked; tips_robot_mm (4, 3): what the
    placement used (the measured tips, relabelled or with one teat repaired when the verdict says
    so); estimates: the final estimate of each teat 1–4, `estimates[i].robot_mm == tips_robot_mm[i]`
    with its covariance (module docstring); misid: the verdict, or None when the cow has no stored
    pattern; placement: reachable or not and why."""

    frame_id: int | None
    teats: tuple[TeatEstimate, ...]
    tips_robot_mm: NDArray[np.float64]
    misid: MisidVerdict | None
    placement: Placement
    method: str
    sigma_px: float
    # Where the tips used (after any relabelling or repair) fall in each image: (4, 2) per side,
    # NaN for a tip behind a camera. The console draws them back onto both feeds.
    reprojected_px: dict[str, NDArray[np.float64]]
    estimates: tuple[TeatEstimate, ...]

    @property
    def usable(self) -> bool:
        """Cups may be applied: placement reachable and the pattern check did not refuse."""
        return self.placement.reachable and (self.misid is None or self.misid.status != "rejected")


def estimate_selection(rig: StereoRig, effector: EffectorConstants, pixels_left: ArrayLike, pixels_right: ArrayLike,
                       *, method: str = "optimal", sigma_px: float = 1.0, cow_pattern: TeatPattern | None = None,
                       clearance_mm: float = 30.0, frame_id: int | None = None) -> SelectionResult:
    """Estimate the four teat tips from pixels (4, 2) per image, in the thesis's teat order 1–4.

    A row of NaN: that teat is not visible in that image (module docstring; needs `cow_pattern`)."""
    left = _clicks("left", pixels_left)
    right = _clicks("right", pixels_right)
    for name, pixels, camera in (("left", left, rig.left), ("right", right, rig.right)):
        for index, (u, v) in enumerate(pixels):
            if np.isnan(u):
                continue
            if not (0 <= u <= camera.width_px - 1 and 0 <= v <= camera.height_px - 1):
                raise ValueError(f"{name}[{index}]: pixel ({u:.1f}, {v:.1f}) is outside the "
                                 f"{camera.width_px}×{camera.height_px} image")
    if rig.T_robot_camera is None:
        raise ValueError("calibration: it has no T_robot_camera; run the camera→robot procedure first")
    unseen = np.isnan(left[:, 0]) | np.isnan(right[:, 0])
    if np.any(unseen):
        return _estimate_with_pattern(rig, effector, left, right, method=method, sigma_px=sigma_px,
                                      cow_pattern=cow_pattern, clearance_mm=clearance_mm, frame_id=frame_id)
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    result = triangulate(rig, left, right, method=method, sigma_px=sigma_px)
    robot = transform_points(T, result.points_mm)
    R = T[:3, :3]
    covariance_robot = np.einsum("ij,njk,lk->nil", R, result.covariance_mm2, R)
    teats = tuple(
        TeatEstimate(teat, result.points_mm[i].copy(), robot[i].copy(), np.sqrt(np.diag(covariance_robot[i])),
                     covariance_robot[i].copy(), result.residual_px[i].copy(), "stereo", robot[i].copy())
        for i, teat in enumerate(TEAT_IDS)
    )
    verdict = None
    tips = robot
    if cow_pattern is not None:
        verdict = check_against_pattern(robot, cow_pattern, measurement_cov_mm2=covariance_robot)
        if verdict.tips_mm is not None:
            tips = np.asarray(verdict.tips_mm, dtype=np.float64)
    placement = plan_placement(tips, effector, clearance_mm=clearance_mm)
    reprojected = reproject_tips(rig, tips)
    estimates = final_estimates(teats, tips, verdict, T, {"left": left, "right": right}, reprojected)
    return SelectionResult(frame_id, teats, tips.copy(), verdict, placement, method, float(sigma_px),
                           reprojected, estimates)


def final_estimates(measured: tuple[TeatEstimate, ...], tips_robot_mm: NDArray[np.float64],
                    verdict: MisidVerdict | None, T_robot_camera: NDArray[np.float64],
                    clicks: dict[str, NDArray[np.float64]],
                    reprojected_px: dict[str, NDArray[np.float64]]) -> tuple[TeatEstimate, ...]:
    """Each teat's final estimate from the four measurements and the pattern check's verdict:
    teat i is measurement `verdict.permutation[i]` (relabelled), or, for the repaired teat, her
    pattern's prediction with the verdict's covariance (its residual: its clicks against where
    the repair reprojects). No verdict, or a rejection: the measurements as they are."""
    if verdict is None or verdict.tips_mm is None:
        return measured
    T_camera_robot = np.linalg.inv(T_robot_camera)
    out = []
    for i, teat in enumerate(TEAT_IDS):
        source = measured[int(verdict.permutation[i])]
        if verdict.status == "repaired" and verdict.repaired_teat == teat:
            tip = np.asarray(tips_robot_mm[i], dtype=np.float64).copy()
            cov = (source.covariance_robot_mm2 if verdict.repaired_cov_mm2 is None
                   else np.asarray(verdict.repaired_cov_mm2, dtype=np.float64))
            k = int(verdict.permutation[i])
            residual = np.array([float(np.linalg.norm(reprojected_px[side][i] - clicks[side][k]))
                                 for side in ("left", "right")])
            out.append(TeatEstimate(teat, transform_points(T_camera_robot, tip[None])[0], tip, np.sqrt(np.diag(cov)),
                                    cov.copy(), residual, "repaired", source.measured_robot_mm))
        else:
            out.append(replace(source, teat=teat))
    return tuple(out)


def _clicks(name: str, pixels: ArrayLike) -> NDArray[np.float64]:
    """(4, 2) clicks; a row may be all NaN (not visible in this image), never half NaN or infinite."""
    array = np.asarray(pixels, dtype=np.float64)
    if array.shape != (4, 2):
        raise ValueError(f"{name}: expected shape (4, 2), four [u, v] pixels (teats 1–4); got {array.shape}")
    for index, (u, v) in enumerate(array):
        if np.isnan(u) != np.isnan(v) or np.isinf(u) or np.isinf(v):
            raise ValueError(f"{name}[{index}]: expected a finite [u, v] pixel, or NaN for both coordinates "
                             f"when teat {index + 1} is not visible in the {name} image; got ({u}, {v})")
    return array


def _estimate_with_pattern(rig: StereoRig, effector: EffectorConstants, left: NDArray[np.float64],
                           right: NDArray[np.float64], *, method: str, sigma_px: float,
                           cow_pattern: TeatPattern | None, clearance_mm: float,
                           frame_id: int | None) -> SelectionResult:
    """Some teat is not visible in one image: fit the stored pattern to the clicks (module docstring)."""
    from core.pattern_fit import fit_pattern_to_clicks  # noqa: PLC0415 - only for this path

    both = ~np.isnan(left[:, 0]) & ~np.isnan(right[:, 0])
    if cow_pattern is None:
        k = int(np.flatnonzero(~both)[0])
        side = "left" if np.isnan(left[k, 0]) else "right"
        raise ValueError(f"{side}[{k}]: teat {k + 1} is not clicked in the {side} image and this cow has no stored "
                         "teat pattern to place it from; click it in both images, or store her pattern first")
    fit = fit_pattern_to_clicks(rig, cow_pattern, left, right, sigma_px=sigma_px)
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    T_camera_robot = np.linalg.inv(T)
    R = T[:3, :3]
    stereo = triangulate(rig, left[both], right[both], method=method, sigma_px=sigma_px)
    stereo_robot = transform_points(T, stereo.points_mm)
    teats, tips = [], np.array(fit.tips_robot_mm, dtype=np.float64)
    rows = {int(k): n for n, k in enumerate(np.flatnonzero(both))}
    for i, teat in enumerate(TEAT_IDS):
        if i in rows:
            n = rows[i]
            cov = R @ stereo.covariance_mm2[n] @ R.T
            tips[i] = stereo_robot[n]
            teats.append(TeatEstimate(teat, stereo.points_mm[n].copy(), stereo_robot[n].copy(), np.sqrt(np.diag(cov)),
                                      cov, stereo.residual_px[n].copy(), "stereo", stereo_robot[n].copy()))
        else:
            cov = np.asarray(fit.covariance_robot_mm2[i], dtype=np.float64) + PATTERN_SIGMA_MM**2 * np.eye(3)
            residual = np.array([fit.residual_px["left"][i], fit.residual_px["right"][i]], dtype=np.float64)
            teats.append(TeatEstimate(teat, transform_points(T_camera_robot, tips[i:i + 1])[0], tips[i].copy(),
                                      np.sqrt(np.diag(cov)), cov, residual, "pattern"))
    where = ", ".join(f"teat {t.teat} ({'left' if np.isnan(left[t.teat - 1, 0]) else 'right'} image)" for t in teats
                      if t.source == "pattern")
    limit = PATTERN_FIT_MAX_RMS_SIGMA * float(sigma_px)
    if fit.rms_px > limit:
        verdict = MisidVerdict("rejected", f"the clicks do not fit this cow's stored teat pattern (RMS {fit.rms_px:.1f} px "
                                           f"> {limit:.1f} px): a teat may be misidentified or her udder has changed; "
                                           "click again, or update her pattern", None,
                               T_robot_cluster=np.asarray(fit.T_robot_cluster, dtype=np.float64))
    else:
        verdict = MisidVerdict("ok", f"not visible: {where}; placed from her stored pattern fitted to the other clicks "
                                     f"(RMS {fit.rms_px:.2f} px)", tips.copy(),
                               T_robot_cluster=np.asarray(fit.T_robot_cluster, dtype=np.float64))
    placement = plan_placement(tips, effector, clearance_mm=clearance_mm)
    # the fit is the pattern check of this path: the teats as estimated are the final ones
    return SelectionResult(frame_id, tuple(teats), tips.copy(), verdict, placement, method, float(sigma_px),
                           reproject_tips(rig, tips), tuple(teats))


def reproject_tips(rig: StereoRig, tips_robot_mm: ArrayLike) -> dict[str, NDArray[np.float64]]:
    """Pixels (4, 2) of robot-frame tips in the left and right images (NaN behind a camera)."""
    tips = as_points("tips_robot_mm", tips_robot_mm)
    camera_left = transform_points(np.linalg.inv(np.asarray(rig.T_robot_camera, dtype=np.float64)), tips)
    camera_right = camera_left @ np.asarray(rig.R_right_left).T + np.asarray(rig.T)
    out: dict[str, NDArray[np.float64]] = {}
    for side, camera, points in (("left", rig.left, camera_left), ("right", rig.right, camera_right)):
        pixels = np.full((len(points), 2), np.nan)
        front = points[:, 2] > 1e-6
        if np.any(front):
            pixels[front] = camera.project(points[front])
        out[side] = pixels
    return out


def _list(array: Any, digits: int = 3) -> list:
    return np.round(np.asarray(array, dtype=np.float64), digits).tolist()


def verdict_to_json(verdict: MisidVerdict | None) -> dict[str, Any]:
    if verdict is None:
        return {"status": "unchecked", "reason": "no stored pattern for this cow (or no cow in the stall)"}
    return {
        "status": verdict.status,
        "reason": verdict.reason,
        "repaired_teat": verdict.repaired_teat,
        "repaired_error_mm": None if verdict.repaired_error_mm is None else round(float(verdict.repaired_error_mm), 3),
        "relabelled": verdict.relabelled,
        "permutation": [int(i) for i in verdict.permutation],
    }


def placement_to_json(placement: Placement) -> dict[str, Any]:
    arms = []
    targets, positions = _list(placement.cup_targets_mm), _list(placement.cup_positions_mm)  # one rounding each
    for index, solution in enumerate(placement.arm_solutions):
        arms.append({
            "arm": index + 1,
            "reachable": bool(solution.reachable),
            "linear_mm": round(float(solution.x_L_mm), 3),
            "theta_deg": round(float(np.degrees(solution.theta_rad)), 3),
            "cup_target_mm": targets[index],
            "cup_position_mm": positions[index],
            "reasons": list(solution.reasons),
        })
    return {
        "reachable": bool(placement.reachable),
        "reasons": list(placement.reasons),
        "centroid_mm": _list(placement.centroid_mm),
        "phi_deg": round(float(np.degrees(placement.phi_rad)), 3),
        "flange_xyz_mm": _list(placement.T_robot_flange[:3, 3]),
        "arms": arms,
    }


def selection_to_json(result: SelectionResult) -> dict[str, Any]:
    """Each teat: its final estimate (`robot_mm`, `sigma_mm`, `camera_mm`; equal to `tips_robot_mm`),
    its raw measurement (`measured_robot_mm`, null when not triangulated) and `source`."""
    # each quantity of the four teats rounded as one array (a rounding per value costs more than the rest)
    final = result.estimates
    camera = _list([t.camera_mm for t in final])
    robot = _list([t.robot_mm for t in final])
    sigma = _list([t.sigma_mm for t in final], 4)
    measured = [None if t.measured_robot_mm is None else _list(t.measured_robot_mm) for t in final]
    return {
        "frame_id": result.frame_id,
        "method": result.method,
        "sigma_px": result.sigma_px,
        "teats": [
            {"id": t.teat, "camera_mm": camera[i], "robot_mm": robot[i], "measured_robot_mm": measured[i],
             "sigma_mm": sigma[i],
             "residual_px": [None if not math.isfinite(r) else round(r, 4) for r in t.residual_px.tolist()],
             "source": t.source}
            for i, t in enumerate(final)
        ],
        "tips_robot_mm": _list(result.tips_robot_mm),
        "misidentification": verdict_to_json(result.misid),
        "placement": placement_to_json(result.placement),
        "usable": result.usable,
        "reprojected_px": {side: [None if not all(math.isfinite(x) for x in p) else p for p in _list(pixels, 3)]
                           for side, pixels in result.reprojected_px.items()},
    }
