"""Live tracking of the four teat tips in every new frame pair, from where the filter predicts them.

Once a selection is made, each new stereo pair is measured near the prediction (issue 15):

1. the filter (core/tracking/kalman.py) predicts the four tips at the pair's instant, with their
   covariance; each is projected into both images (the calibrated rig and T_robot_camera);
2. each image is searched for the tip's hole near that pixel (core/vision/hole_match.py): the
   expected size from the tip's depth, a score, a refusal when doubtful (in the parlour, the
   teat's rounded end: see below);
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
the effector blocks one view; the stereo pair stays the measurement. The depth is not merely held:
the udder moves as one body, so the lines of sight of two or more tips seen in one image each (the
two cameras' from 30° apart; even one camera's, spread over the udder) fix its shift in all three
axes since the tips were last seen in both (core/vision/udder_shift.py), and each tip is looked for
along its line nearest its last stereo place moved by that shift (`udder_shift=True`). Without it,
a sway along the lines goes unseen: in the executor bench all four tips drifted up to 4 mm in depth
over an approach. It is OFF by default: in the full executor bench it ran away (one-image errors
p95 7–20 mm, 60 of 400 jobs aborted on a false 10 mm udder movement) — the anchors are of
different instants, and the weak along-line direction absorbed their disagreement; it needs the
shift bounded by its own covariance before it can be on. The filter's start (its
second measurement) needs three tips measured, at least two of them in both images: a cow standing
with two tips outside one image (seen in the other only) starts from her two stereo tips and the
other two's lines of sight, anchored where the selection put them (the clicks in the one image and
her pattern). A tip not measured at the start (outside both images, placed from her pattern) is
carried by the measured ones' mean shift since the selection.

On a moving platform (a rotary parlour) the udder is carried past the cameras at ~0.1 m/s: 7 mm
between frames, beyond what a standing udder's prediction allows. Given `carry(points, from_s,
to_s)` (the platform encoder's rigid motion, core/tracking/platform.py `RotaryPlatform.carry`) the
filter works in the platform's frame as it was at the selection's instant, where only the cow's own
sway moves the tips: each measurement is carried back to that instant, each prediction forward to
its pair's. What the tracker reports stays in the robot frame at the pair's instant.

In the parlour (`scene="parlour"`: real-looking teats with no hole, drivers/sim/parlour_cow.py) step
2 finds each teat's rounded end instead (core/vision/end_match.py): the end's outline circle whose
tip — the end sphere's lowest point, inside the outline as the floor cameras look up at it — is
nearest the predicted one, searched for from where its centre must be for an end of the radius the
tracker knows for it (`end_radius_mm`: the median of its recent stereo measurements), or fitted
again from the outline the image had of it in the previous pair. Step 3 matches the two images'
ends as the detector does (core/vision/teat_detect.py `match_candidates`: the readings of each
outline that agree, their centres within `max_residual_px` of each other's epipolar line, their
sizes within PARLOUR_MAX_SIZE_DISAGREEMENT), step 4 places the tip as the detector does
(core/vision/parlour_stereo.py `parlour_tips`: C − r·ẑ), so the tracker measures the point the
selection was made of. Its covariance is wider than a hole's: the tip pixels' σ (PARLOUR_SIGMA_PX),
grown by the two images' disagreement on the end's size (an outline taken one edge in moves its
centre by about as much, into the depth), and the radius's σ along the robot's up. Two ends whose
sizes disagree beyond the limit are one image's outline taken one edge in or out: the image nearer
the known radius is kept, as a tip seen in that image only.

A tip not measured (hidden by a cup, the effector, a leg; refused) is reported as lost with its
age, and predicted: the udder moves as one body, so while two or more other tips are measured it is
carried by their mean displacement since it was last seen (better than extrapolating its own velocity through
a second of sway); with none measured, by the filter's model. `lost_too_long` says when the caller
should stop relying on it. No step looks at the world's truth: it takes images, a rig and time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import transform_points
from core.stereo_rig import StereoRig
from core.tracking.kalman import TeatTracker
from core.tracking.noise_models import AccelerationProcessNoise
from core.triangulation import triangulate
from core.validation import as_array, as_finite_scalar
from core.vision.end_match import END_RADIUS_MM, EndMatch, at_known_radius, match_end
from core.vision.hole_match import HoleMatch, match_hole
from core.vision.udder_shift import shift_from_lines_of_sight
from core.vision.parlour_stereo import parlour_tips
from core.vision.teat_detect import PARLOUR_DETECTION, match_candidates

__all__ = ["TipMeasurement", "TrackedTips", "StereoTipTracker", "measure_tips", "ray_constraint", "NIS_GATE_3DOF",
           "SCENES"]

SCENES = ("lab", "parlour")  # what a tip is measured by: its hole, or its rounded end (module docstring)
Match = HoleMatch | EndMatch
Outline = tuple[NDArray[np.float64], NDArray[np.float64]]   # a parlour end's U (6,) in one image, its tip pixel (2,)

NIS_GATE_3DOF = 16.27        # χ²₃ at 0.999: a true measurement is refused once in a thousand
ALONG_RAY_SIGMA_MM = 1000.0  # ray_constraint's default: a single image says nothing of depth
SINGLE_IMAGE_DEPTH_SIGMA_MM = 5.0  # the tracker's: the last stereo depth ± a sway's few mm (module docstring)
HOLE_DIAMETER_MM = 2.0       # the dummy teats' tip hole (thesis §2.1.6)
TEATS = 4
MIN_TIPS_TO_CARRY = 2        # a lost tip is carried by the mean displacement of at least this many measured ones
MIN_TIPS_TO_START = 3        # the filter starts from a pair with this many; the others carried by them
MIN_STEREO_TO_START = 2      # ... of which at least this many seen in both images (module docstring)
MIN_LINES_FOR_SHIFT = 2      # tips seen in one image only that move their anchors by the udder's shift
SHIFT_OUTLIER_MM = 3.0       # a line of sight this far from the others' shift is a false match, left out of it
CARRIED_START_SIGMA_MM = 3.0  # a tip carried into the start: its place known this loosely beyond the selection's
# The parlour's (module docstring, "In the parlour"). The tip pixels' σ: an end's outline circle is
# found to about a pixel, and one edge in or out now and then (on rendered parlour pairs with a 1 mm
# prediction: 3-D error median 0.8 mm, p95 3.3 mm, mostly in depth; 0.7 px, grown as _place_ends
# says, gives those errors a median NIS of ~0.8, on the safe side of χ²₃'s 2.4).
PARLOUR_SIGMA_PX = 0.7
# The ends' largest epipolar distance (the detector's gate is 8 px over a whole image; here each end
# is near its prediction: p95 2.8 px on those pairs).
PARLOUR_MAX_EPIPOLAR_PX = 6.0
# The two images' largest disagreement on the end's size (|log|; the detector's is 0.25): one image's
# outline taken one edge in puts the tip 2–5 mm off in depth (_place_ends); on those pairs 0.08
# refuses a third of the tips 2 mm or more off and 1 % of those within 1 mm.
PARLOUR_MAX_SIZE_DISAGREEMENT = 0.08
# Each end fitted again from the outline it had in the previous pair (end_match.py); False: searched
# for afresh from its seed every pair (the executor bench's 10 parlour cows: horizontal p95 1.9 mm
# with, 2.4 mm without; the tracker's pair-to-pair jitter a third lower).
PARLOUR_REFIT_OUTLINES = True
END_RADIUS_SIGMA_MM = 0.5    # the end radius's own σ (its two images' difference added), along the robot's up
END_RADIUS_MEMORY = 15       # stereo radii a teat's end radius is the median of


@dataclass(frozen=True)
class TipMeasurement:
    """One tip in one pair: robot_mm (3,) and covariance_robot_mm2 (3, 3) when `found`, else NaN;
    the pixels where it was predicted and found, both images' matches, the residual."""

    teat: int
    found: bool
    robot_mm: NDArray[np.float64]
    covariance_robot_mm2: NDArray[np.float64]
    predicted_px: dict[str, NDArray[np.float64]]
    matches: dict[str, Match]
    residual_px: float = math.nan       # lab: the triangulation's reprojection residual; parlour: the ends' epipolar distance
    reason: str = ""
    # "stereo" when found; "left"/"right" when only that image matched (then robot_mm is NaN and the
    # tracker may fold in that image's line of sight, `ray_constraint`); "" when neither did
    view: str = ""
    end_radius_mm: float = math.nan     # parlour: the end's radius the two images gave (its size at the stereo depth)
    # the σ of its tip pixels when not the caller's (parlour: grown by how far the end's size is from
    # the other image's, or from the radius known for it when one image saw it: `_place_ends`)
    sigma_px: float = math.nan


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
                 hole_diameter_mm: float = HOLE_DIAMETER_MM, scene: str = "lab",
                 end_radius_mm: float | ArrayLike = math.nan, end_outlines: list[dict[str, Outline]] | None = None,
                 checkpoint: Callable[[], None] | None = None) -> list[TipMeasurement]:
    """Measure the four tips (rows of `predicted_robot_mm` (4, 3), robot frame) in one pair;
    `search_radius_px`: one radius, or one per tip (4,). `scene`: "lab" (each tip's hole,
    core/vision/hole_match.py) or "parlour" (each teat's rounded end, core/vision/end_match.py, of
    radius `end_radius_mm`, one or one per tip, NaN where not known yet; `end_outlines`: per tip, the
    U each image had of its end when last measured and the tip pixel it gave, `(outline (6,), tip_px
    (2,))` by side, fitted again from there moved to the prediction (end_match.py); `sigma_px` is
    then the tip pixels' σ and `max_residual_px` the ends' largest epipolar distance). `checkpoint`,
    if given, is called before each tip: the caller may pause there, or raise to abandon the pair
    (nothing has changed yet)."""
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
    if rig.T_robot_camera is None:
        raise ValueError("rig: it has no T_robot_camera; run the camera→robot procedure first")
    predicted = as_array("predicted_robot_mm", predicted_robot_mm, (TEATS, 3))
    radii = np.broadcast_to(np.asarray(search_radius_px, dtype=np.float64), (TEATS,))
    if not (np.all(np.isfinite(radii)) and np.all(radii > 0)):
        raise ValueError(f"search_radius_px: must be finite and > 0, got {search_radius_px!r}")
    ends_mm = np.broadcast_to(np.asarray(end_radius_mm, dtype=np.float64), (TEATS,))
    if np.any(np.isinf(ends_mm)) or np.any(ends_mm <= 0):   # NaN: not known (the nominal radius)
        raise ValueError(f"end_radius_mm: must be > 0 (NaN: not known), got {end_radius_mm!r}")
    images = {"left": np.asarray(left_image), "right": np.asarray(right_image)}
    pixels, depth_mm = _project(rig, predicted)
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    R = T[:3, :3]
    up = _up_in_cameras(rig)
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    fc_mean = float(np.mean(rig.left.fc))
    out: list[TipMeasurement | None] = [None] * TEATS
    found: list[tuple[int, dict[str, NDArray[np.float64]], dict[str, Match]]] = []
    expected_px: dict[int, float] = {}   # parlour: each end's apparent radius from the radius known for it
    for i in range(TEATS):
        if checkpoint is not None:
            checkpoint()
        predicted_px = {side: pixels[side][i].copy() for side in ("left", "right")}
        if not depth_mm[i] > 1.0 or not np.isfinite(pixels["right"][i]).all():
            out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, {}, reason="behind a camera")
            continue
        matches: dict[str, Match]
        known = False   # the end's radius (the parlour's)
        if scene == "lab":
            radius_px = 0.5 * hole_diameter_mm * fc_mean / float(depth_mm[i])
            matches = {side: match_hole(images[side], pixels[side][i], expected_radius_px=radius_px,
                                        search_radius_px=float(radii[i])) for side in ("left", "right")}
        else:
            # the end's apparent radius at the tip's depth (the end's centre is r nearer or farther: ~1 %)
            known = bool(np.isfinite(ends_mm[i]))
            end_px = float(ends_mm[i] if known else END_RADIUS_MM) * fc_mean / float(depth_mm[i])
            last = end_outlines[i] if end_outlines is not None else {}
            guesses = {side: None if side not in last else
                       np.concatenate([last[side][0][:2] + pixels[side][i] - last[side][1], last[side][0][2:]])
                       for side in ("left", "right")}
            matches = {side: match_end(images[side], pixels[side][i], rig=rig, side=side, up_camera=up[side],
                                       expected_radius_px=end_px, search_radius_px=float(radii[i]),
                                       outline=guesses[side])
                       for side in ("left", "right")}
        missing = [f"{side}: {m.reason}" for side, m in matches.items() if not m.found]
        if known:
            expected_px[i] = end_px
        if missing:
            seen = [side for side, m in matches.items() if m.found]
            view = seen[0] if len(seen) == 1 else ""
            out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, matches, reason="; ".join(missing),
                                    view=view)
            if view and scene == "parlour" and known:
                out[i] = _one_end(rig, out[i], view, end_px, up, sigma_px=sigma_px)
            continue
        found.append((i, predicted_px, matches))
    if found and scene == "lab":
        _triangulate_holes(rig, found, out, sigma_px=sigma_px, max_residual_px=max_residual_px)
    elif found:
        _place_ends(rig, found, out, expected_px, up, sigma_px=sigma_px, max_epipolar_px=max_residual_px)
    return out  # type: ignore[return-value] - every tip has its answer by now


def _up_in_cameras(rig: StereoRig) -> dict[str, NDArray[np.float64]]:
    """The robot's up (its z) in each camera's frame: a parlour end's tip is its lowest point."""
    z_left = np.asarray(rig.T_robot_camera, dtype=np.float64)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return {"left": z_left, "right": np.asarray(rig.R_right_left, dtype=np.float64) @ z_left}


def _triangulate_holes(rig: StereoRig, found: list[tuple[int, dict[str, NDArray[np.float64]], dict[str, Match]]],
                       out: list[TipMeasurement | None], *, sigma_px: float, max_residual_px: float) -> None:
    """The lab's tips matched in both images, triangulated together (one call: per call the
    undistortion and the projections cost more than per point); a batch refused for one pair is
    redone tip by tip, so each tip gets its own answer."""
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    R = T[:3, :3]
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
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


def _one_end(rig: StereoRig, m: TipMeasurement, view: str, end_px: float, up: dict[str, NDArray[np.float64]], *,
             sigma_px: float) -> TipMeasurement:
    """A parlour tip taken from one image (`view`) only: its reading at the radius the pairs measured
    (`end_px` as seen), its tip pixels' σ grown by how far its size is off that (as two images'
    disagreement is in `_place_ends`): the tracker folds in its line of sight."""
    one = at_known_radius(m.matches[view], end_px, rig=rig, side=view, up_camera=up[view])  # type: ignore[arg-type]
    tip_sigma_px = math.hypot(sigma_px, one.radius_px * abs(math.log(one.radius_px / end_px)))
    return replace(m, matches={**m.matches, view: one}, view=view, sigma_px=tip_sigma_px)


def _place_ends(rig: StereoRig, found: list[tuple[int, dict[str, NDArray[np.float64]], dict[str, Match]]],
                out: list[TipMeasurement | None], expected_px: dict[int, float], up: dict[str, NDArray[np.float64]],
                *, sigma_px: float, max_epipolar_px: float) -> None:
    """The parlour's tips whose end both images found, placed as the detector places them
    (core/vision/end_match.py): the two ends matched at the readings that agree (`match_candidates`:
    the epipolar distance of their centres, at most `max_epipolar_px`, and their sizes at the stereo
    depth), the tip the end sphere's lowest point (`parlour_tips`).

    Its covariance: the first-order one of that point's two projections, each at σ = `sigma_px`
    grown by the two images' disagreement on the end's size. One image's outline taken one edge in
    (its dark rim's inner edge, the outer edge too faint in that frame) looks smaller by that edge's
    few pixels AND has its centre moved by up to as much, mostly sideways (the rim is wide on the
    side turned from the lamp): along the epipolar line, so into the depth. So a size disagreement of
    |log(r_l / r_r)| is a centre uncertain by about R·|log(r_l / r_r)| px (measured on rendered
    parlour pairs: tips with the sizes 1 % apart are mostly within 1 mm, those 6 % apart 2–5 mm off
    in depth); and the radius's own σ along the robot's up, with half the two radii's difference."""
    T = np.asarray(rig.T_robot_camera, dtype=np.float64)
    R = T[:3, :3]
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    settings = replace(PARLOUR_DETECTION, epipolar_tol_px=max_epipolar_px, size_agree_tol=PARLOUR_MAX_SIZE_DISAGREEMENT)
    placed: list[tuple[int, dict[str, NDArray[np.float64]], dict[str, Match], NDArray[np.float64], float, float,
                       float, float]] = []
    for i, predicted_px, matches in found:
        left, right = matches["left"].candidate, matches["right"].candidate  # type: ignore[union-attr]
        assert left is not None and right is not None   # found: an end in each image
        pair = match_candidates(rig, [left], [right], settings)
        if not pair:
            out[i] = TipMeasurement(i + 1, False, nan3, nan33, predicted_px, matches,
                                    reason=f"the two images' ends disagree (their centres more than {max_epipolar_px:g} px "
                                           "from each other's epipolar line, or their sizes at the stereo depth "
                                           f"more than {100 * PARLOUR_MAX_SIZE_DISAGREEMENT:.0f} % apart)")
            if i in expected_px:
                # one image has taken its outline one edge in or out: the one nearer the radius known
                # for this end is kept, as a tip seen in that image only
                off = {side: min(abs(math.log(c.reading(k)[1] / expected_px[i])) for k in range(1 + len(c.alternatives)))
                       for side, c in (("left", left), ("right", right))}
                out[i] = _one_end(rig, out[i], min(off, key=off.__getitem__), expected_px[i], up,  # type: ignore[arg-type]
                                  sigma_px=sigma_px)
            continue
        moved, _ = parlour_tips(rig, T, {"left": [left], "right": [right]}, pair)
        m = moved[0]
        radius_l, radius_r = m.size_ratio[0] * left.size_mm, m.size_ratio[1] * right.size_mm   # mm
        radius_px = 0.5 * (left.reading(m.readings[0])[1] + right.reading(m.readings[1])[1])
        tip_sigma_px = math.hypot(sigma_px, radius_px * abs(math.log(radius_l / radius_r)))
        readings = {side: replace(matches[side], reading=m.readings[k]) for k, side in enumerate(("left", "right"))}
        placed.append((i, predicted_px, readings, m.point_camera_mm, m.epipolar_px, 0.5 * (radius_l + radius_r),
                       abs(radius_l - radius_r), tip_sigma_px))
    if not placed:
        return
    tips_left = np.array([p[3] for p in placed])
    projected = {"left": rig.left.project(tips_left),
                 "right": rig.right.project(tips_left @ np.asarray(rig.R_right_left).T + np.asarray(rig.T))}
    # the point's own projections triangulate back to it: what is wanted is its covariance, σ² (JᵀJ)⁻¹
    unit = triangulate(rig, projected["left"], projected["right"], method="dlt", sigma_px=1.0).covariance_mm2
    along_up = np.outer([0.0, 0.0, 1.0], [0.0, 0.0, 1.0])   # the robot's up: the tip is C − r·ẑ
    for k, (i, predicted_px, matches, tip_left, epipolar_px, radius_mm, spread_mm, tip_sigma_px) in enumerate(placed):
        robot = transform_points(T, tip_left[None, :])[0]
        covariance = (tip_sigma_px ** 2 * (R @ unit[k] @ R.T)
                      + (END_RADIUS_SIGMA_MM ** 2 + (0.5 * spread_mm) ** 2) * along_up)
        shown = {side: replace(matches[side], pixel=projected[side][k].copy()) for side in ("left", "right")}
        out[i] = TipMeasurement(i + 1, True, robot, covariance, predicted_px, shown, epipolar_px, view="stereo",
                                end_radius_mm=radius_mm, sigma_px=tip_sigma_px)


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
                 sigma_px: float | None = None, max_residual_px: float | None = None, nis_gate: float = NIS_GATE_3DOF,
                 nis_gate_single_image: float = NIS_GATE_3DOF, single_image: bool = True,
                 single_image_depth_sigma_mm: float = SINGLE_IMAGE_DEPTH_SIGMA_MM, udder_shift: bool = False,
                 carry: Callable[[NDArray[np.float64], float, float], NDArray[np.float64]] | None = None,
                 lost_limit_s: float = 0.5, history_steps: int = 64, start_speed_mm_s: float = 15.0,
                 max_search_radius_px: float = 40.0, max_extrapolation_s: float = 0.3, scene: str = "lab") -> None:
        if rig.T_robot_camera is None:
            raise ValueError("rig: it has no T_robot_camera; run the camera→robot procedure first")
        if scene not in SCENES:
            raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
        self.rig = rig
        self.scene = scene   # a tip's hole ("lab") or its rounded end ("parlour"): measure_tips
        self.acceleration_mm_s2 = as_finite_scalar("acceleration_mm_s2", acceleration_mm_s2, positive=True)
        self.search_radius_px = as_finite_scalar("search_radius_px", search_radius_px, positive=True)
        # None: the scene's (a hole's centroid is good to hundredths of a pixel, an end's tip to about one)
        lab = scene == "lab"
        self.sigma_px = as_finite_scalar("sigma_px", (0.3 if lab else PARLOUR_SIGMA_PX) if sigma_px is None
                                         else sigma_px, positive=True)
        self.max_residual_px = as_finite_scalar("max_residual_px", (1.5 if lab else PARLOUR_MAX_EPIPOLAR_PX)
                                                if max_residual_px is None else max_residual_px, positive=True)
        self.nis_gate = as_finite_scalar("nis_gate", nis_gate, positive=True)
        self.nis_gate_single_image = as_finite_scalar("nis_gate_single_image", nis_gate_single_image, positive=True)
        self.single_image = bool(single_image)   # fold in tips seen in one image (module docstring)
        # move one-image tips' anchors by the udder's shift (module docstring): off by default, see there
        self.udder_shift = bool(udder_shift)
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
        self._end_radii_mm: list[list[float]] = [[] for _ in range(TEATS)]   # parlour: each end's recent stereo radii
        self._end_outlines: list[dict[str, Outline]] = [{} for _ in range(TEATS)]  # parlour: each end's last U per image
        self.pairs = 0
        self.last: TrackedTips | None = None

    @property
    def started(self) -> bool:
        return self._start is not None

    @property
    def filter_started(self) -> bool:
        """Whether a pair after the selection measured enough tips to start the filter (MIN_TIPS_TO_START)."""
        return self._filter is not None and self._filter.initialised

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
        self._end_radii_mm = [[] for _ in range(TEATS)]
        self._end_outlines = [{} for _ in range(TEATS)]
        self.pairs = 0
        self.last = None

    def end_radius_mm(self) -> NDArray[np.float64]:
        """(4,) each parlour teat's end radius as the tracker knows it: the median of its last
        END_RADIUS_MEMORY stereo measurements (a teat's end does not change; one reading in a few is
        its dark rim's inner edge), NaN before the first (measure_tips then looks for the nominal one)."""
        return np.array([float(np.median(r)) if r else math.nan for r in self._end_radii_mm])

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

    def _shifted_anchors(self, measurements: list[TipMeasurement], anchors: NDArray[np.float64]) -> NDArray[np.float64]:
        """Where the tips seen in one image only are looked for along their lines of sight: where each was
        last seen in both images, moved by the udder's shift since, which their lines of sight fix
        together (core/vision/udder_shift.py; module docstring). A line that disagrees with the others'
        shift by more than SHIFT_OUTLIER_MM (a match on a cup's rim) is left out of it."""
        singles = [i for i, m in enumerate(measurements)
                   if not m.found and m.view in ("left", "right") and np.all(np.isfinite(anchors[i]))]
        if len(singles) < MIN_LINES_FOR_SHIFT or not self.single_image or not self.udder_shift:
            return anchors
        lines = {}
        for i in singles:
            m = measurements[i]
            lines[i] = ray_constraint(self.rig, m.view, m.matches[m.view].pixel, anchors[i],
                                      sigma_px=m.sigma_px if math.isfinite(m.sigma_px) else self.sigma_px,
                                      along_sigma_mm=self.single_image_depth_sigma_mm)
        for _ in range(2):
            shift, _cov = shift_from_lines_of_sight(anchors[singles], [lines[i][0] for i in singles],
                                                    [lines[i][1] for i in singles],
                                                    prior_sigma_mm=self.single_image_depth_sigma_mm)
            # each line's distance from its anchor moved by the shift, across the line
            off = {}
            for i in singles:
                point, cov = lines[i]
                direction = np.linalg.eigh(cov)[1][:, -1]
                gap = anchors[i] + shift - point
                off[i] = float(np.linalg.norm(gap - (gap @ direction) * direction))
            keep = [i for i in singles if off[i] <= SHIFT_OUTLIER_MM]
            if len(keep) == len(singles) or len(keep) < MIN_LINES_FOR_SHIFT:
                break
            singles = keep
        if len(singles) < MIN_LINES_FOR_SHIFT:
            return anchors
        return anchors + shift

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
                                    scene=self.scene, end_radius_mm=self.end_radius_mm(),
                                    end_outlines=self._end_outlines if PARLOUR_REFIT_OUTLINES else None,
                                    checkpoint=checkpoint)
        accepted = np.zeros(TEATS, dtype=bool)
        views = ["" for _ in range(TEATS)]
        reasons = ["" for _ in range(TEATS)]
        nis_values: list[float | None] = [None] * TEATS
        tips = predicted_f.copy()
        cov = np.array([np.eye(3) for _ in range(TEATS)])
        anchors = self._shifted_anchors(measurements, self._robot_at(self._stereo_seen_mm, None, t)[0])
        initialising = not self._filter.initialised
        for i, m in enumerate(measurements):
            if m.found:
                z, R, gate, view = m.robot_mm, m.covariance_robot_mm2, self.nis_gate, "stereo"
            elif m.view in ("left", "right") and self.single_image and (
                    not initialising or sum(x.found for x in measurements) >= MIN_STEREO_TO_START):
                # one image saw it: its line of sight (module docstring)
                z, R = ray_constraint(self.rig, m.view, m.matches[m.view].pixel, anchors[i],
                                      sigma_px=m.sigma_px if math.isfinite(m.sigma_px) else self.sigma_px,
                                      along_sigma_mm=self.single_image_depth_sigma_mm)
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
            if not m.sigma_px <= 2.0 * self.sigma_px:
                continue   # the lab's (no σ of its own), or sizes that disagree (_place_ends): nothing to remember
            if view == "stereo":
                # the two images agreed on its size (within ~5 %): a radius to remember
                self._end_radii_mm[i] = (self._end_radii_mm[i] + [m.end_radius_mm])[-END_RADIUS_MEMORY:]
            for side in ("left", "right") if view == "stereo" else (view,):
                match = m.matches.get(side)
                # the U this image gave an accepted tip (at the reading taken): next frame's first guess
                outline = match.outline() if isinstance(match, EndMatch) else None
                if outline is not None:
                    self._end_outlines[i][side] = (outline, match.pixel.copy())
        stereo_accepted = sum(accepted[i] and views[i] == "stereo" for i in range(TEATS))
        if initialising and not (accepted.all() and stereo_accepted >= MIN_STEREO_TO_START):
            if accepted.sum() >= MIN_TIPS_TO_START and stereo_accepted >= MIN_STEREO_TO_START:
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
