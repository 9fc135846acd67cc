"""Live tracking of the four teat tips in every new frame pair, from where the filter predicts them.

Once a selection is made, each new stereo pair is measured near the prediction (issue 15):

1. the filter (core/tracking/kalman.py) predicts the four tips at the pair's instant, with their
   covariance; each is projected into both images (the calibrated rig and T_robot_camera);
2. each image is searched for the tip's hole near that pixel (core/vision/hole_match.py): the
   expected size from the tip's depth, a score, a refusal when doubtful;
3. the two matches must be one point: the triangulation's reprojection residual (which is the
   epipolar inconsistency shared between the two images) at most `max_residual_px`;
4. triangulated with its first-order covariance and taken into the robot frame;
5. gated by its normalised innovation squared against the prediction (χ², 3 degrees of freedom):
   a measurement the filter finds implausible is refused, not folded in;
6. folded into the filter with only the tips that passed.

A tip matched in ONE image only (the other camera's view blocked: as the effector comes under the
udder each floor camera keeps two of the four tips, the other camera the other two) still measures
two of its three coordinates: its pixel's line of sight. It is folded in as the point of that line
nearest where the tip was when last seen in both images, with a covariance tight across the line
(the pixel's σ at the tip's range) and `single_image_depth_sigma_mm` along it (`ray_constraint`):
the filter takes the sideways position from the image and keeps the depth near the last stereo
one. A loose depth (metres) would leave the filter's velocity along the line unobserved, and the
depth drifts with it (1.5 mm in three seconds of sway in the tests); a sway moves a teat a few mm
about its place, so the last stereo depth ± 5 mm is the better prior. This bridges the seconds
the effector blocks one view; the stereo pair stays the measurement. The filter's start (its
second measurement) needs three tips seen in both images; a fourth (outside one image, placed from
the cow's pattern at the selection) is carried by their mean shift since the selection.

On a moving platform (a rotary parlour) the udder is carried past the cameras at ~0.1 m/s: 7 mm
between frames, beyond what a standing udder's prediction allows. Given `carry(points, from_s,
to_s)` (the platform encoder's rigid motion, core/tracking/platform.py `RotaryPlatform.carry`) the
filter works in the platform's frame as it was at the selection's instant, where only the cow's own
sway moves the tips: each measurement is carried back to that instant, each prediction forward to
its pair's. What the tracker reports stays in the robot frame at the pair's instant.

A tip not measured (hidden by a cup, the effector, a leg; refused) is reported as lost with its
age, and predicted: the udder moves as one body, so while two or more other tips are measured it is
carried by their mean displacement since it was last seen (better than extrapolating its own velocity through
a second of sway); with none measured, by the filter's model. `lost_too_long` says when the caller
should stop relying on it. No step looks at the world's truth: it takes images, a rig and time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import transform_points
from core.stereo_rig import StereoRig
from core.tracking.kalman import TeatTracker
from core.tracking.noise_models import AccelerationProcessNoise
from core.triangulation import triangulate
from core.validation import as_array, as_finite_scalar
from core.vision.hole_match import HoleMatch, match_hole

__all__ = ["TipMeasurement", "TrackedTips", "StereoTipTracker", "measure_tips", "ray_constraint", "NIS_GATE_3DOF"]

NIS_GATE_3DOF = 16.27        # χ²₃ at 0.999: a true measurement is refused once in a thousand
ALONG_RAY_SIGMA_MM = 1000.0  # ray_constraint's default: a single image says nothing of depth
SINGLE_IMAGE_DEPTH_SIGMA_MM = 5.0  # the tracker's: the last stereo depth ± a sway's few mm (module docstring)
HOLE_DIAMETER_MM = 2.0       # the dummy teats' tip hole (thesis §2.1.6)
TEATS = 4
MIN_TIPS_TO_CARRY = 2        # a lost tip is carried by the mean displacement of at least this many measured ones
MIN_TIPS_TO_START = 3        # the filter starts from a pair with this many; the others carried by them
CARRIED_START_SIGMA_MM = 3.0  # a tip carried into the start: its place known this loosely beyond the selection's


@dataclass(frozen=True)
class TipMeasurement:
    """One tip in one pair: robot_mm (3,) and covariance_robot_mm2 (3, 3) when `found`, else NaN;
    the pixels where it was predicted and found, both images' matches, the residual."""

    teat: int
    found: bool
    robot_mm: NDArray[np.float64]
    covariance_robot_mm2: NDArray[np.float64]
    predicted_px: dict[str, NDArray[np.float64]]
    matches: dict[str, HoleMatch]
    residual_px: float = math.nan
    reason: str = ""
    # "stereo" when found; "left"/"right" when only that image matched (then robot_mm is NaN and the
    # tracker may fold in that image's line of sight, `ray_constraint`); "" when neither did
    view: str = ""


def _project(rig: StereoRig, points_robot_mm: NDArray[np.float64]
             ) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.float64]]:
    """Pixels (N, 2) in each image (NaN behind a camera) and the left-camera depths (N,) mm."""
    T_camera_robot = np.linalg.inv(np.asarray(rig.T_robot_camera, dtype=np.float64))
    left = transform_points(T_camera_robot, points_robot_mm)
    right = left @ np.asarray(rig.R_right_left).T + np.asarray(rig.T)
    out: dict[str, NDArray[np.float64]] = {}
    for side, camera, points in (("left", rig.left, left), ("right", rig.right, right)):
        pixels = np.full((len(points), 2), np.nan)
        front = points[:, 2] > 1.0
        if np.any(front):
            pixels[front] = camera.project(points[front])
        out[side] = pixels
    return out, left[:, 2]


def measure_tips(rig: StereoRig, left_image: ArrayLike, right_image: ArrayLike, predicted_robot_mm: ArrayLike, *,
                 search_radius_px: float | ArrayLike = 10.0, sigma_px: float = 0.3, max_residual_px: float = 1.5,
                 hole_diameter_mm: float = HOLE_DIAMETER_MM,
                 checkpoint: Callable[[], None] | None = None) -> list[TipMeasurement]:
    """Measure the four tips (rows of `predicted_robot_mm` (4, 3), robot frame) in one pair;
    `search_radius_px`: one radius, or one per tip (4,). `checkpoint`, if given, is called before each
    tip: the caller may pause there, or raise to abandon the pair (nothing has changed yet)."""
    if rig.T_robot_camera is None:
        raise ValueError("rig: it has no T_robot_camera; run the camera→robot procedure first")
    predicted = as_array("predicted_robot_mm", predicted_robot_mm, (TEATS, 3))
    radii = np.broadcast_to(np.asarray(search_radius_px, dtype=np.float64), (TEATS,))
    if not (np.all(np.isfinite(radii)) and np.all(radii > 0)):
        raise ValueError(f"search_radius_px: must be finite and > 0, got {search_radius_px!r}")
    images = {"left": np.asarray(left_image), "right": np.asarray(right_image)}
    pixels, depth_mm = _project(rig, predicted)
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    R = T[:3, :3]
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    fc_mean = float(np.mean(rig.left.fc))
    out: list[TipMeasurement | None] = [None] * TEATS
    found: list[tuple[int, dict[str, NDArray[np.float64]], dict[str, HoleMatch]]] = []
    for i in range(TEATS):
        if checkpoint is not None:
            checkpoint()
        predicted_px = {side: pixels[side][i].copy() for side in ("left", "right")}
        if not depth_mm[i] > 1.0 or not np.isfinite(pixels["right"][i]).all():
            out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, {}, reason="behind a camera")
            continue
        radius_px = 0.5 * hole_diameter_mm * fc_mean / float(depth_mm[i])
        matches = {side: match_hole(images[side], pixels[side][i], expected_radius_px=radius_px,
                                    search_radius_px=float(radii[i])) for side in ("left", "right")}
        missing = [f"{side}: {m.reason}" for side, m in matches.items() if not m.found]
        if missing:
            seen = [side for side, m in matches.items() if m.found]
            out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, matches, reason="; ".join(missing),
                                    view=seen[0] if len(seen) == 1 else "")
            continue
        found.append((i, predicted_px, matches))
    # The tips matched in both images, triangulated together (one call: per call the undistortion and
    # the projections cost more than per point); a batch refused for one pair is redone tip by tip, so
    # each tip gets its own answer.
    if found:
        lefts = np.array([m["left"].pixel for _, _, m in found])
        rights = np.array([m["right"].pixel for _, _, m in found])
        try:
            batch = [triangulate(rig, lefts, rights, method="dlt", sigma_px=sigma_px)]
        except ValueError:
            batch = None
        for k, (i, predicted_px, matches) in enumerate(found):
            if batch is not None:
                tri, row = batch[0], k
            else:
                try:
                    tri, row = triangulate(rig, lefts[k:k + 1], rights[k:k + 1], method="dlt", sigma_px=sigma_px), 0
                except ValueError as error:
                    out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, matches, reason=str(error))
                    continue
            residual = float(np.max(tri.residual_px[row]))
            if residual > max_residual_px:
                out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, matches, residual,
                                        f"the two images disagree: reprojection residual {residual:.2f} px "
                                        f"> {max_residual_px:g} px")
                continue
            robot = transform_points(T, tri.points_mm[row:row + 1])[0]
            covariance = R @ tri.covariance_mm2[row] @ R.T
            out[i] = TipMeasurement(i + 1, True, robot, covariance, predicted_px, matches, residual, view="stereo")
    return out  # type: ignore[return-value] - every tip has its answer by now


def ray_constraint(rig: StereoRig, side: str, pixel: ArrayLike, near_robot_mm: ArrayLike, *, sigma_px: float,
                   along_sigma_mm: float = ALONG_RAY_SIGMA_MM) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A tip seen in one image as a 3-D measurement: (point (3,), covariance (3, 3)), robot frame.

    The point is the one of the pixel's line of sight nearest `near_robot_mm` (the prediction); the
    covariance is `sigma_px` at that range across the line (both directions) and `along_sigma_mm`
    along it. Folded into a Kalman filter it moves the estimate across the line only, to first order
    the update of the pixel itself (the 2×3 projection Jacobian's rows span the across-line plane)."""
    if side not in ("left", "right"):
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
    if rig.T_robot_camera is None:
        raise ValueError("rig: it has no T_robot_camera; run the camera→robot procedure first")
    camera = rig.left if side == "left" else rig.right
    xy = camera.undistort_pixels(as_array("pixel", pixel, (2,))[None, :])[0]
    direction_cam = np.array([xy[0], xy[1], 1.0])
    T_robot_left = np.asarray(rig.T_robot_camera, dtype=np.float64)
    if side == "left":
        T_robot_cam = T_robot_left
    else:
        T_robot_cam = T_robot_left @ np.asarray(rig.T_left_right, dtype=np.float64)
    centre = T_robot_cam[:3, 3]
    direction = T_robot_cam[:3, :3] @ direction_cam
    direction /= np.linalg.norm(direction)
    near = as_array("near_robot_mm", near_robot_mm, (3,))
    range_mm = float((near - centre) @ direction)
    if not range_mm > 1.0:
        raise ValueError(f"near_robot_mm: {near.tolist()} is behind the {side} camera")
    point = centre + range_mm * direction
    across_mm = float(sigma_px) * range_mm / float(np.mean(camera.fc))
    along = np.outer(direction, direction)
    covariance = across_mm ** 2 * (np.eye(3) - along) + float(along_sigma_mm) ** 2 * along
    return point, covariance


@dataclass
class TrackedTips:
    """The tracker's answer for one pair: the filtered tips (4, 3) with their 1σ per axis (4, 3),
    which tips this pair measured (`measured`), each tip's age (s since its last measurement) and
    why the others were not taken (`lost_reasons`)."""

    time_s: float
    tips_mm: NDArray[np.float64]
    sigma_mm: NDArray[np.float64]
    velocities_mm_s: NDArray[np.float64]
    measured: NDArray[np.bool_]
    age_s: NDArray[np.float64]
    nis: list[float | None]
    lost_reasons: list[str]
    measurements: list[TipMeasurement] = field(default_factory=list)
    # per tip: "stereo", "left"/"right" (taken from that image's line of sight) or "" (not measured)
    views: list[str] = field(default_factory=lambda: [""] * TEATS)


class StereoTipTracker:
    """The filter of the four tips fed by `measure_tips` on each pair (module docstring).

    Started from a selection (`start`: the clicked tips with their covariance at the click's
    instant); `step(left, right, t_s)` for each later pair. Not thread-safe: one caller feeds it."""

    def __init__(self, rig: StereoRig, *, acceleration_mm_s2: float = 20.0, search_radius_px: float = 10.0,
                 sigma_px: float = 0.3, max_residual_px: float = 1.5, nis_gate: float = NIS_GATE_3DOF,
                 nis_gate_single_image: float = NIS_GATE_3DOF, single_image: bool = True,
                 single_image_depth_sigma_mm: float = SINGLE_IMAGE_DEPTH_SIGMA_MM,
                 carry: Callable[[NDArray[np.float64], float, float], NDArray[np.float64]] | None = None,
                 lost_limit_s: float = 0.5, history_steps: int = 64, start_speed_mm_s: float = 15.0,
                 max_search_radius_px: float = 40.0, max_extrapolation_s: float = 0.3) -> None:
        if rig.T_robot_camera is None:
            raise ValueError("rig: it has no T_robot_camera; run the camera→robot procedure first")
        self.rig = rig
        self.acceleration_mm_s2 = as_finite_scalar("acceleration_mm_s2", acceleration_mm_s2, positive=True)
        self.search_radius_px = as_finite_scalar("search_radius_px", search_radius_px, positive=True)
        self.sigma_px = as_finite_scalar("sigma_px", sigma_px, positive=True)
        self.max_residual_px = as_finite_scalar("max_residual_px", max_residual_px, positive=True)
        self.nis_gate = as_finite_scalar("nis_gate", nis_gate, positive=True)
        self.nis_gate_single_image = as_finite_scalar("nis_gate_single_image", nis_gate_single_image, positive=True)
        self.single_image = bool(single_image)   # fold in tips seen in one image (module docstring)
        self.single_image_depth_sigma_mm = as_finite_scalar("single_image_depth_sigma_mm",
                                                            single_image_depth_sigma_mm, positive=True)
        self.carry = carry   # a platform's motion (module docstring); None: the stall stands still
        self.max_extrapolation_s = as_finite_scalar("max_extrapolation_s", max_extrapolation_s, positive=True)
        self.max_search_radius_px = max(self.search_radius_px,
                                        as_finite_scalar("max_search_radius_px", max_search_radius_px, positive=True))
        self.lost_limit_s = as_finite_scalar("lost_limit_s", lost_limit_s, positive=True)
        self.history_steps = int(history_steps)
        # How fast a standing udder may move (sway peaks at ~6 mm/s in the herd model) for the gate of
        # the first pairs after the selection, before the filter has a velocity.
        self.start_speed_mm_s = as_finite_scalar("start_speed_mm_s", start_speed_mm_s, positive=True)
        self._filter: TeatTracker | None = None
        self._start: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None
        self._last_seen_s = np.full(TEATS, -math.inf)
        self._last_time_s = -math.inf
        self._estimate_when_seen: list[NDArray[np.float64] | None] = [None] * TEATS
        self._stereo_seen_mm = np.full((TEATS, 3), np.nan)   # each tip's filtered place when last seen in both
        self.pairs = 0
        self.last: TrackedTips | None = None

    @property
    def started(self) -> bool:
        return self._start is not None

    def _to_robot(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(R (3, 3), b (3,)): the platform frame of the start instant → the robot frame at t_s
        (p_robot = R p + b), from `carry`; None without a platform."""
        if self.carry is None or self._start is None:
            return None
        t0 = self._start[2]
        basis = np.vstack([np.zeros(3), np.eye(3)])
        moved = np.asarray(self.carry(basis, t0, float(t_s)), dtype=np.float64)
        return (moved[1:] - moved[0]).T, moved[0]

    def _robot_at(self, points: NDArray[np.float64], cov: NDArray[np.float64] | None, t_s: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Filter-frame points (N, 3) and covariances (N, 3, 3) as robot-frame ones at t_s."""
        frame = self._to_robot(t_s)
        if frame is None:
            return points, cov
        R, b = frame
        return points @ R.T + b, None if cov is None else np.einsum("ij,njk,lk->nil", R, cov, R)

    def _filter_frame(self, point: NDArray[np.float64], cov: NDArray[np.float64], t_s: float
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """A robot-frame measurement at t_s in the filter's frame."""
        frame = self._to_robot(t_s)
        if frame is None:
            return point, cov
        R, b = frame
        return (point - b) @ R, R.T @ cov @ R

    def start(self, tips_robot_mm: ArrayLike, covariances_mm2: ArrayLike, time_s: float) -> None:
        """Begin from a selection: (4, 3) tips and (4, 3, 3) covariances measured at `time_s`."""
        tips = as_array("tips_robot_mm", tips_robot_mm, (TEATS, 3))
        cov = as_array("covariances_mm2", covariances_mm2, (TEATS, 3, 3))
        t = as_finite_scalar("time_s", time_s)
        self._filter = TeatTracker(AccelerationProcessNoise(self.acceleration_mm_s2), max_steps=self.history_steps)
        self._filter.update(tips, t, measurement_cov_mm2=cov)
        self._start = (tips.copy(), cov.copy(), t)
        self._last_seen_s = np.full(TEATS, t)
        self._last_time_s = t
        self._estimate_when_seen = [tips.copy() for _ in range(TEATS)]
        self._stereo_seen_mm = tips.copy()
        self.pairs = 0
        self.last = None

    def lost_too_long(self, now_s: float) -> list[int]:
        """Teats (1..4) not measured for more than `lost_limit_s` at `now_s`."""
        return [i + 1 for i in range(TEATS) if now_s - self._last_seen_s[i] > self.lost_limit_s]

    def predict(self, time_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(tips (4, 3), position covariances (4, 3, 3)) the filter expects at `time_s`, robot frame."""
        positions, cov = self._predict_filter_frame(time_s)
        robot, robot_cov = self._robot_at(positions, cov, time_s)
        return robot, robot_cov  # type: ignore[return-value] - a covariance in, a covariance out

    def _predict_filter_frame(self, time_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if self._filter is None or self._start is None:
            raise ValueError("tracker: not started; make a selection first")
        if not self._filter.initialised:
            # no velocity yet: the tips may have moved since the selection at up to the sway speed
            dt = max(0.0, time_s - self._start[2])
            spread = (self.start_speed_mm_s * dt) ** 2 * np.eye(3)
            return self._start[0].copy(), self._start[1] + spread
        t = max(time_s, self._last_time_s)
        estimate = self._filter.predict_at(t)
        held = self._filter.predict_at(min(t, self._last_time_s + self.max_extrapolation_s))
        # a sway reverses within a period: its velocity is carried a little past the last measurement,
        # then the position is held, while the uncertainty (so the search window) keeps growing
        return held.positions_mm, estimate.position_cov_mm2

    def _search_radii(self, predicted: NDArray[np.float64], cov: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per tip: 3σ of the prediction in pixels, at least `search_radius_px`, at most
        `max_search_radius_px` (a wide window is safe: two like candidates are refused as ambiguous)."""
        _, depth_mm = _project(self.rig, predicted)
        sigma_mm = np.sqrt(np.max(np.linalg.eigvalsh(cov), axis=1).clip(min=0.0))
        pixels_per_mm = float(np.mean(self.rig.left.fc)) / np.maximum(depth_mm, 1.0)
        return np.clip(3.0 * sigma_mm * pixels_per_mm, self.search_radius_px, self.max_search_radius_px)

    def _carried(self, positions: NDArray[np.float64], seen: NDArray[np.bool_]) -> NDArray[np.float64]:
        """`positions` with each tip not in `seen` moved with the mean displacement of the seen ones
        since it was itself last seen (the udder moves as one body)."""
        out = positions.copy()
        for i in np.flatnonzero(~seen):
            then = self._estimate_when_seen[i]
            if then is not None:
                out[i] = then[i] + np.mean(positions[seen] - then[seen], axis=0)
        return out

    def step(self, left_image: ArrayLike, right_image: ArrayLike, time_s: float, *,
             checkpoint: Callable[[], None] | None = None) -> TrackedTips:
        """Measure the pair taken at `time_s` near the prediction and fold in what passes.
        `checkpoint`: see `measure_tips` (an exception it raises leaves the tracker as it was)."""
        if self._filter is None or self._start is None:
            raise ValueError("tracker: not started; make a selection first")
        t = as_finite_scalar("time_s", time_s)
        if t <= self._last_time_s:
            raise ValueError(f"time_s: {t} is not after the last pair's {self._last_time_s}")
        # the filter's frame is the robot's, or on a moving platform the platform's at the start
        # (module docstring): `_f` names are in it, the others in the robot frame at t
        predicted_f, predicted_cov_f = self._predict_filter_frame(t)
        if self.last is not None and not self.last.measured.all() and self.last.measured.sum() >= MIN_TIPS_TO_CARRY:
            # look for a lost tip where the udder carried it, not where its own velocity would
            predicted_f = self._carried(predicted_f, self.last.measured)
        predicted, predicted_cov = self._robot_at(predicted_f, predicted_cov_f, t)
        measurements = measure_tips(self.rig, left_image, right_image, predicted,
                                    search_radius_px=self._search_radii(predicted, predicted_cov),
                                    sigma_px=self.sigma_px, max_residual_px=self.max_residual_px,
                                    checkpoint=checkpoint)
        accepted = np.zeros(TEATS, dtype=bool)
        views = ["" for _ in range(TEATS)]
        reasons = ["" for _ in range(TEATS)]
        nis_values: list[float | None] = [None] * TEATS
        tips = predicted_f.copy()
        cov = np.array([np.eye(3) for _ in range(TEATS)])
        anchors = self._robot_at(self._stereo_seen_mm, None, t)[0]
        initialising = not self._filter.initialised
        for i, m in enumerate(measurements):
            if m.found:
                z, R, gate, view = m.robot_mm, m.covariance_robot_mm2, self.nis_gate, "stereo"
            elif m.view in ("left", "right") and self.single_image and not initialising:
                # one image saw it: its line of sight (module docstring)
                z, R = ray_constraint(self.rig, m.view, m.matches[m.view].pixel, anchors[i],
                                      sigma_px=self.sigma_px, along_sigma_mm=self.single_image_depth_sigma_mm)
                gate, view = self.nis_gate_single_image, m.view
            else:
                reasons[i] = m.reason
                continue
            z, R = self._filter_frame(z, R, t)
            innovation = z - predicted_f[i]
            S = predicted_cov_f[i] + R
            value = float(innovation @ np.linalg.solve(S, innovation))
            nis_values[i] = round(value, 3)
            if value > gate:
                seen = "" if view == "stereo" else f" (the {view} image only)"
                reasons[i] = f"refused{seen}: {np.linalg.norm(innovation):.1f} mm from the prediction (NIS {value:.1f})"
                continue
            accepted[i] = True
            views[i] = view
            tips[i], cov[i] = z, R
        if initialising and not accepted.all():
            if accepted.sum() >= MIN_TIPS_TO_START:
                # the filter's second measurement must hold all four: a tip not seen (out of one image,
                # placed from the cow's pattern at the selection) is carried by the others' mean shift
                # since the selection (the udder moves as one body), loosely
                shift = np.mean(tips[accepted] - self._start[0][accepted], axis=0)
                for i in np.flatnonzero(~accepted):
                    tips[i] = self._start[0][i] + shift
                    cov[i] = self._start[1][i] + CARRIED_START_SIGMA_MM ** 2 * np.eye(3)
                self._filter.update(tips, t, measurement_cov_mm2=cov, visible=np.ones(TEATS, dtype=bool))
                self._last_time_s = t
                self._last_seen_s[accepted] = t
            # else: wait for a pair that sees enough
        elif accepted.any():
            estimate = self._filter.update(tips, t, measurement_cov_mm2=cov, visible=accepted)
            self._last_time_s = t
            self._last_seen_s[accepted] = t
        if self._filter.initialised:
            positions, position_cov = self._predict_filter_frame(t)
            velocities = self._filter.predict_at(max(t, self._last_time_s)).velocities_mm_s
        else:
            positions, position_cov, velocities = self._start[0], self._start[1], np.zeros((TEATS, 3))
        positions = positions.copy()
        for i in range(TEATS):
            if accepted[i]:
                self._estimate_when_seen[i] = positions.copy()
                if views[i] == "stereo":
                    self._stereo_seen_mm[i] = positions[i]
        if accepted.sum() >= MIN_TIPS_TO_CARRY:
            positions = self._carried(positions, accepted)
        positions, position_cov = self._robot_at(positions, position_cov, t)  # reported in the robot frame
        frame = self._to_robot(t)
        if frame is not None:  # the sway's velocity, turned to the robot frame (not the platform's own)
            velocities = velocities @ frame[0].T
        sigma = np.sqrt(np.maximum(np.diagonal(position_cov, axis1=1, axis2=2), 0.0))
        self.pairs += 1
        self.last = TrackedTips(t, positions.copy(), sigma, velocities.copy(), accepted,
                                np.maximum(t - self._last_seen_s, 0.0), nis_values, reasons, measurements, views)
        return self.last
