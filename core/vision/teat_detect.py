"""Automatic teat identification: the four tips from a stereo pair with no prediction (issue 17).

Thesis §7.2 names it the next step; §4.6 the risk it brings — a spurious object taken for a teat.
Today an operator clicks the four tips in both images (`POST /api/v1/selection`); this finds them:

1. candidates in each image, by the scene's finder (core/vision/teat_candidates.py, chosen by
   `scene`: "lab" is the dummy rig's and the lab herd's holed tips, "parlour" real-looking rounded
   teats with no hole, core/vision/parlour_candidates.py; "auto" runs both and keeps the answer
   whose teats score more in total);
2. stereo matching under the epipolar constraint: for every left/right pair the distance of the
   right candidate from the left one's epipolar line (E of core/stereo_rig.py on undistorted
   normalized coordinates, in right-image pixels, and the same the other way), then the depth of
   the midpoint triangulation checked against the candidate's apparent size in each image (a 2 mm
   hole at depth Z looks f·1 mm/Z in radius: this refuses the rear pair's crossed pairing, which
   lies on the same epipolar line, and the calibration marker, whose 3 mm dot is too big for its
   depth); one-to-one by least total cost (scipy's linear_sum_assignment). A parlour candidate is
   its end's outline circle (the end sphere's centre and radius as seen), of no fixed size: its
   radius must give 4–16 mm at the stereo depth and the same in both images; it may carry other
   readings of the outline (one edge in or out), and a pair is matched at the readings that agree
   best (`alternative_cost` for not taking a candidate's own); a good parlour candidate left
   unmatched is looked for again in the other image along its epipolar line (`look_again`: the
   finder refines an image's strongest few proposals only) and the pair matched again;
   the parlour's tip is then the lowest point of that end sphere, C − r·ẑ (C the midpoint of the
   circle centres' rays, r the two images' radius × depth / f averaged, ẑ the robot's up): the
   truth (drivers/sim/parlour_cow.py), inside the outline as the floor cameras see it, and its
   pixels are that point's projections (for one seen in one image only, `tip_pixels`;
   core/vision/parlour_stereo.py);
3. the matched points in the robot frame (T_robot_camera) labelled 1–4 from their geometry, with
   her stored pattern when given (core/vision/teat_labels.py); a point no teat takes is left out;
4. a teat left without a stereo point, with her pattern: its single-image candidate near where the
   fitted pattern puts it, if any; then the teat is placed from the pattern fitted to every pixel
   (core/pattern_fit.py), exactly as the selection does with a null pixel (server/estimation.py);
   without a pattern it is reported missing (no pixels, no position);
5. the teats seen in both images triangulated with covariance (core/triangulation.py, the
   selection's method and σ), into the robot frame.

So the pixels of a detection, given to `POST /api/v1/selection` as they are, make the same
selection as an operator's eight clicks at those pixels would (and the same teat positions as
this reports). Every teat gets a score 0..1: its candidates' own scores, how well they match, and
how sure its label is.

Pure computation on its inputs: no I/O, no truth. The world's true tips are only for scoring
(server/bench/bench_detect.py) and tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from core.frames import invert_transform, transform_points
from core.pattern_fit import fit_pattern_to_clicks
from core.stereo_rig import StereoRig
from core.teat_pattern import TeatPattern
from core.triangulation import triangulate
from core.validation import as_transform
from core.vision.parlour_stereo import look_again, parlour_tips
from core.vision.teat_candidates import TipCandidate, find_candidates
from core.vision.teat_labels import MAX_POINTS, label_tips

__all__ = ["PARLOUR_DETECTION", "SCENES", "SCENE_SETTINGS", "DetectedTeat", "DetectionSettings", "StereoMatch",
           "TeatDetection", "detect_teats", "match_candidates"]

TEAT_IDS = (1, 2, 3, 4)
SIDES = ("left", "right")
# A pattern-placed teat's own 1σ (mm) per axis, added to the fit's covariance: the value of
# server/estimation.py PATTERN_SIGMA_MM (core cannot import the server), so both say the same σ.
PATTERN_SIGMA_MM = 0.5


@dataclass(frozen=True)
class DetectionSettings:
    """epipolar_tol_px: a pair's largest distance from the other's epipolar line (calibration
    error and the tip's own ~0.05 px); size_tol: largest |log| of depth-from-size over stereo depth,
    hidden_size_tol: how much smaller (in log) a partly hidden feature may look on top of that;
    depth_range_mm: the tips' depth in the left camera; pattern_search_px: how far from where the
    fitted pattern puts an unmatched teat its single-image candidate may be; size_agree_tol (None:
    not checked): largest |log| of the left image's depth-from-size over the right one's;
    alternative_cost: what taking a candidate's alternative reading instead of its own costs (χ²);
    recover_min_score (None: not done, the lab's): a candidate of at least this score left unmatched
    is looked for again in the other image along its epipolar line, within recover_depth_band_mm of
    the matched ends' depths (the parlour's finder refines an image's strongest proposals only; a
    small teat in shadow may not be among them), for the recover_max best such candidates, while
    fewer than four are matched."""

    epipolar_tol_px: float = 2.0
    epipolar_sigma_px: float = 0.7
    size_tol: float = 0.25
    size_sigma: float = 0.08
    hidden_size_tol: float = 0.5
    depth_range_mm: tuple[float, float] = (250.0, 2500.0)
    pattern_search_px: float = 12.0
    min_match_score: float = 0.05
    size_agree_tol: float | None = None
    size_agree_sigma: float = 0.05
    alternative_cost: float = 2.0
    recover_min_score: float | None = None
    recover_depth_band_mm: float = 150.0
    recover_max: int = 2


# The parlour's ends have no fixed size: a candidate's nominal 8 mm radius (core/vision/
# parlour_candidates.py) may be 4–16 mm (size_tol), but the two images must agree on it (size_agree:
# |log| of the ratio of the radii they give at the stereo depth). An end circle's centre is found to
# about a pixel, but a few pixels off along the teat now and then (where the outline's end and sides
# trade off), and the teats placed from her pattern fitted to two or three stereo ones may be ~5 mm
# off: wider gates than the lab's holes.
PARLOUR_DETECTION = DetectionSettings(epipolar_tol_px=8.0, epipolar_sigma_px=2.5, size_tol=0.7, size_sigma=0.4,
                                      size_agree_tol=0.25, size_agree_sigma=0.08, pattern_search_px=25.0,
                                      alternative_cost=0.5, recover_min_score=0.6)
SCENE_SETTINGS = {"lab": DetectionSettings(), "parlour": PARLOUR_DETECTION}
SCENES = ("lab", "parlour", "auto")


@dataclass(frozen=True, eq=False)
class StereoMatch:
    """A left candidate and a right one that may be the same tip: indices into each list, their
    epipolar distance (px), the size ratios (apparent size × depth / physical size, per image), the
    midpoint in the left camera frame, the match's score 0..1 and which reading of each candidate
    it took (0: its own, k: its alternative k; `TipCandidate.reading`)."""

    left: int
    right: int
    epipolar_px: float
    size_ratio: tuple[float, float]
    point_camera_mm: NDArray[np.float64]
    score: float
    readings: tuple[int, int] = (0, 0)


@dataclass(frozen=True, eq=False)
class DetectedTeat:
    """Teat `id` 1–4. left/right (2,) pixel or None (not found in that image). robot_mm (3,),
    covariance_robot_mm2 (3, 3), sigma_mm (3,): None when missing. source: "stereo" (found in both
    images, triangulated), "pattern" (placed from her stored pattern fitted to the others) or
    "missing". score 0..1."""

    id: int
    left: NDArray[np.float64] | None
    right: NDArray[np.float64] | None
    robot_mm: NDArray[np.float64] | None
    covariance_robot_mm2: NDArray[np.float64] | None
    sigma_mm: NDArray[np.float64] | None
    score: float
    source: str


@dataclass(frozen=True, eq=False)
class TeatDetection:
    """teats: the four, in order 1–4. candidates: each image's candidates. matches: the stereo
    matches kept; unused: matches no teat took (spurious tips seen in both images).
    T_robot_cluster: the fitted template's (or pattern's) pose; scene: the candidate finder's."""

    teats: tuple[DetectedTeat, ...]
    candidates: dict[str, list[TipCandidate]]
    matches: tuple[StereoMatch, ...]
    unused: tuple[StereoMatch, ...]
    T_robot_cluster: NDArray[np.float64] | None
    scene: str
    notes: tuple[str, ...] = field(default_factory=tuple)

    def pixels(self, side: str) -> NDArray[np.float64]:
        """(4, 2) the teats' pixels in one image, NaN rows where not found (the selection's input)."""
        out = np.full((4, 2), np.nan)
        for i, teat in enumerate(self.teats):
            pixel = teat.left if side == "left" else teat.right
            if pixel is not None:
                out[i] = pixel
        return out


def _rays(rig: StereoRig, side: str, pixels: NDArray[np.float64]) -> NDArray[np.float64]:
    camera = rig.left if side == "left" else rig.right
    if len(pixels) == 0:
        return np.zeros((0, 3))
    return np.column_stack([camera.undistort_pixels(pixels), np.ones(len(pixels))])


def match_candidates(rig: StereoRig, left: list[TipCandidate], right: list[TipCandidate],
                     settings: DetectionSettings | None = None) -> list[StereoMatch]:
    """One-to-one stereo matches of two candidate lists (module docstring, step 2)."""
    s = settings or DetectionSettings()
    if not left or not right:
        return []
    # every reading of every candidate (its own, then its alternatives): a row of the matrices below
    group_l, alt_l, pixel_l, size_l = _readings(left)
    group_r, alt_r, pixel_r, size_r = _readings(right)
    rays_l = _rays(rig, "left", pixel_l)
    rays_r = _rays(rig, "right", pixel_r)
    E = rig.essential_matrix()
    f_l, f_r = float(np.mean(rig.left.fc)), float(np.mean(rig.right.fc))
    lines_r = rays_l @ E.T                      # (n, 3): the epipolar line of each left point, right plane
    lines_l = rays_r @ E                        # (m, 3)
    algebraic = rays_r @ E @ rays_l.T           # (m, n): x_rᵀ E x_l
    d_r = np.abs(algebraic.T) / np.hypot(lines_r[:, 0], lines_r[:, 1])[:, None] * f_r     # (n, m) px
    d_l = np.abs(algebraic.T) / np.hypot(lines_l[:, 0], lines_l[:, 1])[None, :] * f_l
    epi = 0.5 * (d_l + d_r)
    # midpoints of every pair (left frame), vectorised
    R, T = rig.R_right_left, rig.T
    centre_r = -R.T @ T
    dl = rays_l[:, None, :]
    dr = (rays_r @ R)[None, :, :]
    a = np.sum(dl * dl, axis=2)
    b = np.sum(dl * dr, axis=2)
    c = np.sum(dr * dr, axis=2)
    e = np.sum(dl * centre_r, axis=2)
    g = np.sum(dr * centre_r, axis=2)
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (c * e - b * g) / det
        mu = (b * e - a * g) / det
    points = 0.5 * (lam[:, :, None] * dl + centre_r + mu[:, :, None] * dr)       # (n, m, 3)
    z_l = points[:, :, 2]
    z_r = (points @ R.T + T)[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_l = size_l[:, None] * z_l / f_l    # 1 when the apparent size fits the stereo depth
        ratio_r = size_r[None, :] * z_r / f_r
    low, high = s.depth_range_mm
    ok = ((epi <= s.epipolar_tol_px) & (lam > 0) & (mu > 0) & (z_l >= low) & (z_l <= high) & (z_r > 0)
          & np.isfinite(ratio_l) & np.isfinite(ratio_r) & (ratio_l > 0) & (ratio_r > 0))
    log_l = np.log(np.where(ok, ratio_l, 1.0))
    log_r = np.log(np.where(ok, ratio_r, 1.0))
    # a feature partly hidden (a glint on a hole's rim) looks smaller, never bigger: only too big refutes
    lower_l = np.array([left[i].size_is_lower_bound for i in group_l])[:, None]
    lower_r = np.array([right[j].size_is_lower_bound for j in group_r])[None, :]
    log_l = np.where(lower_l & (log_l < 0), np.minimum(0.0, log_l + s.hidden_size_tol), log_l)
    log_r = np.where(lower_r & (log_r < 0), np.minimum(0.0, log_r + s.hidden_size_tol), log_r)
    ok &= (np.abs(log_l) <= s.size_tol) & (np.abs(log_r) <= s.size_tol)
    scores_l = np.array([left[i].score for i in group_l])[:, None]
    scores_r = np.array([right[j].score for j in group_r])[None, :]
    chi2 = (epi / s.epipolar_sigma_px) ** 2 + (log_l / s.size_sigma) ** 2 + (log_r / s.size_sigma) ** 2
    if s.size_agree_tol is not None:   # a feature of unknown size: the two images must agree on it
        ok &= np.abs(log_l - log_r) <= s.size_agree_tol
        chi2 = chi2 + ((log_l - log_r) / s.size_agree_sigma) ** 2
    match_score = np.exp(-0.5 * chi2 / 3.0)
    alt_cost = s.alternative_cost * ((alt_l > 0)[:, None].astype(float) + (alt_r > 0)[None, :])
    cost = np.where(ok, chi2 + alt_cost - 2.0 * np.log(np.clip(scores_l * scores_r, 1e-6, None)), 1e6)
    # each candidate pair at its best pair of readings, then one-to-one over the candidates
    best = np.zeros((len(left), len(right)), dtype=np.int64)
    group_cost = np.full((len(left), len(right)), 1e6)
    flat = np.arange(cost.size).reshape(cost.shape)
    for i in range(len(left)):
        rows_i = np.flatnonzero(group_l == i)
        for j in range(len(right)):
            block = flat[np.ix_(rows_i, np.flatnonzero(group_r == j))].ravel()
            k = block[int(np.argmin(cost.ravel()[block]))]
            best[i, j], group_cost[i, j] = k, cost.ravel()[k]
    rows, cols = linear_sum_assignment(group_cost)
    matches = []
    for gi, gj in zip(rows.tolist(), cols.tolist()):
        i, j = np.unravel_index(int(best[gi, gj]), cost.shape)
        if not ok[i, j] or match_score[i, j] < s.min_match_score:
            continue
        matches.append(StereoMatch(gi, gj, float(epi[i, j]), (float(ratio_l[i, j]), float(ratio_r[i, j])),
                                   points[i, j].copy(), float(match_score[i, j]), (int(alt_l[i]), int(alt_r[j]))))
    return matches


def _readings(candidates: list[TipCandidate]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64],
                                                       NDArray[np.float64]]:
    """Per reading of the candidates (each one's own, then its alternatives): its candidate, its
    number (0: the candidate's own), pixel (n, 2) and size in px per mm of the feature."""
    group, alt, pixel, size = [], [], [], []
    for i, c in enumerate(candidates):
        for k, (u, v, size_px) in enumerate([(c.pixel[0], c.pixel[1], c.size_px), *c.alternatives]):
            group.append(i)
            alt.append(k)
            pixel.append((u, v))
            size.append(size_px / c.size_mm)
    return np.array(group), np.array(alt), np.array(pixel, dtype=np.float64), np.array(size, dtype=np.float64)


def _project(rig: StereoRig, T_camera_robot: NDArray[np.float64], point_robot: NDArray[np.float64]
             ) -> dict[str, NDArray[np.float64] | None]:
    p_left = transform_points(T_camera_robot, point_robot[None, :])
    out: dict[str, NDArray[np.float64] | None] = {}
    for side, camera, p in (("left", rig.left, p_left), ("right", rig.right, p_left @ rig.R_right_left.T + rig.T)):
        if p[0, 2] <= 1.0:
            out[side] = None
            continue
        pixel = camera.project(p)[0]
        out[side] = pixel if camera.contains_pixels(pixel[None, :])[0] else None
    return out


def detect_teats(image_left: ArrayLike, image_right: ArrayLike, rig: StereoRig, *,
                 T_robot_camera: ArrayLike | None = None, pattern: TeatPattern | None = None, scene: str = "lab",
                 method: str = "optimal", sigma_px: float = 1.0,
                 settings: DetectionSettings | None = None) -> TeatDetection:
    """The four teats of a stereo pair (module docstring). `rig`: the calibration in use; its
    T_robot_camera unless `T_robot_camera` (4, 4) is given. `pattern`: her stored teat pattern, or
    None. `scene`: "lab", "parlour" (the candidate finder and the tip model), or "auto" (both; the
    answer whose teats score more in total, the lab's on a tie). `settings`: the scene's own
    (SCENE_SETTINGS) when None. `method`, `sigma_px`: the triangulation's, as the selection uses them."""
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
    if scene == "auto":
        answers = [detect_teats(image_left, image_right, rig, T_robot_camera=T_robot_camera, pattern=pattern,
                                scene=kind, method=method, sigma_px=sigma_px, settings=settings)
                   for kind in ("lab", "parlour")]
        return max(answers, key=lambda a: (sum(t.score for t in a.teats), a.scene == "lab"))
    s = settings or SCENE_SETTINGS[scene]
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig: expected a StereoRig, got {type(rig).__name__}")
    T_value = rig.T_robot_camera if T_robot_camera is None else T_robot_camera
    if T_value is None:
        raise ValueError("T_robot_camera: the calibration has none; run the camera→robot procedure first")
    T = as_transform("T_robot_camera", T_value)
    if T_robot_camera is not None:
        rig = rig.with_T_robot_camera(T)
    T_camera_robot = invert_transform(T)
    candidates = {"left": find_candidates(image_left, scene=scene), "right": find_candidates(image_right, scene=scene)}
    notes: list[str] = []
    matches = match_candidates(rig, candidates["left"], candidates["right"], s)
    if scene == "parlour" and s.recover_min_score is not None and len(matches) < 4:
        found = look_again(rig, {"left": image_left, "right": image_right}, candidates, matches, s)
        if found is not None:
            candidates = found
            matches = match_candidates(rig, candidates["left"], candidates["right"], s)
    if scene == "parlour":
        matches, tip_px = parlour_tips(rig, T, candidates, matches)
    else:   # the lab's candidates are the tips
        tip_px = {side: np.array([c.pixel for c in candidates[side]]).reshape(-1, 2) for side in SIDES}
    if len(matches) > MAX_POINTS:
        notes.append(f"{len(matches)} stereo matches: the {MAX_POINTS} best kept")
        matches = sorted(matches, key=lambda m: -m.score * candidates["left"][m.left].score
                         * candidates["right"][m.right].score)[:MAX_POINTS]
    points_robot = transform_points(T, np.array([m.point_camera_mm for m in matches])) if matches else np.zeros((0, 3))
    match_scores = np.array([m.score * math.sqrt(candidates["left"][m.left].score * candidates["right"][m.right].score)
                             for m in matches])
    labelling = label_tips(points_robot, pattern=pattern, scores=match_scores if len(matches) else None)
    index = labelling.index
    T_robot_cluster = labelling.T_robot_cluster if len(matches) >= 2 else None

    pixels = {side: np.full((4, 2), np.nan) for side in SIDES}
    single_score = np.zeros(4)
    for teat in range(4):
        if index[teat] >= 0:
            m = matches[index[teat]]
            if scene == "parlour":   # the 3-D tip's own projections: the selection triangulates them back to it
                where = _project(rig, T_camera_robot, points_robot[index[teat]])
                pixels["left"][teat] = where["left"] if where["left"] is not None else tip_px["left"][m.left]
                pixels["right"][teat] = where["right"] if where["right"] is not None else tip_px["right"][m.right]
            else:
                pixels["left"][teat] = tip_px["left"][m.left]
                pixels["right"][teat] = tip_px["right"][m.right]
    # a teat without a stereo point: with her pattern, its candidate in one image near where the pattern puts it
    if pattern is not None and T_robot_cluster is not None and np.any(index < 0):
        taken = {"left": {matches[i].left for i in index if i >= 0},
                 "right": {matches[i].right for i in index if i >= 0}}
        predicted_tips = pattern.tips_in(T_robot_cluster)
        for teat in np.flatnonzero(index < 0):
            where = _project(rig, T_camera_robot, predicted_tips[teat])
            for side in SIDES:
                if where[side] is None:
                    continue
                best, best_d = None, s.pattern_search_px
                for k, cand in enumerate(candidates[side]):
                    if k in taken[side]:
                        continue
                    d = float(np.hypot(*(tip_px[side][k] - where[side])))
                    if d < best_d:
                        best, best_d = k, d
                if best is not None:
                    taken[side].add(best)
                    pixels[side][teat] = tip_px[side][best]
                    single_score[teat] = max(single_score[teat], candidates[side][best].score
                                             * math.exp(-0.5 * (best_d / (0.5 * s.pattern_search_px)) ** 2))

    teats = _place(rig, T, pixels, index, matches, candidates, labelling.confidence, single_score, pattern,
                   method=method, sigma_px=sigma_px, notes=notes)
    unused = tuple(matches[i] for i in labelling.unused)
    if unused:
        notes.append(f"{len(unused)} stereo match(es) left out as not fitting an udder")
    return TeatDetection(tuple(teats), candidates, tuple(matches), unused, T_robot_cluster, scene, tuple(notes))


def _place(rig: StereoRig, T: NDArray[np.float64], pixels: dict[str, NDArray[np.float64]], index: NDArray[np.int64],
           matches: list[StereoMatch], candidates: dict[str, list[TipCandidate]], confidence: NDArray[np.float64],
           single_score: NDArray[np.float64], pattern: TeatPattern | None, *, method: str, sigma_px: float,
           notes: list[str]) -> list[DetectedTeat]:
    """Positions as the selection computes them from these pixels (server/estimation.py)."""
    both = ~np.isnan(pixels["left"][:, 0]) & ~np.isnan(pixels["right"][:, 0])
    seen = ~np.isnan(pixels["left"][:, 0]) | ~np.isnan(pixels["right"][:, 0])
    R = T[:3, :3]
    robot = np.full((4, 3), np.nan)
    cov = np.full((4, 3, 3), np.nan)
    source = ["missing"] * 4
    if np.any(both):
        tri = triangulate(rig, pixels["left"][both], pixels["right"][both], method=method, sigma_px=sigma_px)
        robot[both] = transform_points(T, tri.points_mm)
        cov[both] = np.einsum("ij,njk,lk->nil", R, tri.covariance_mm2, R)
        for teat in np.flatnonzero(both):
            source[teat] = "stereo"
    if pattern is not None and int(both.sum()) >= 2 and not np.all(both):
        if np.all(seen):
            fit = fit_pattern_to_clicks(rig, pattern, pixels["left"], pixels["right"], sigma_px=sigma_px)
            tips, tip_cov = np.asarray(fit.tips_robot_mm), np.asarray(fit.covariance_robot_mm2)
        else:
            # a teat in neither image: the selection would refuse it; place it from the pattern's 3-D
            # fit to the stereo teats so the console can still show where it should be
            from core.misid.level_fit import fit_yaw_translation  # noqa: PLC0415 - this case only

            Rz, t = fit_yaw_translation(np.asarray(pattern.points_mm)[both], robot[both])
            tips = np.asarray(pattern.points_mm) @ Rz.T + t
            tip_cov = np.zeros((4, 3, 3))
            notes.append("a teat was found in neither image: placed from her pattern; the selection needs it "
                         "clicked in at least one")
        for teat in np.flatnonzero(~both):
            robot[teat] = tips[teat]
            cov[teat] = tip_cov[teat] + PATTERN_SIGMA_MM**2 * np.eye(3)
            source[teat] = "pattern"
    teats = []
    for teat in range(4):
        if source[teat] == "stereo":
            m = matches[index[teat]]
            image_score = math.sqrt(candidates["left"][m.left].score * candidates["right"][m.right].score)
            score = image_score * m.score * float(confidence[teat])
        elif source[teat] == "pattern":
            score = 0.5 * float(single_score[teat]) if seen[teat] else 0.2
        else:
            score = 0.0
        placed = source[teat] != "missing"
        teats.append(DetectedTeat(
            TEAT_IDS[teat],
            None if np.isnan(pixels["left"][teat, 0]) or not placed else pixels["left"][teat].copy(),
            None if np.isnan(pixels["right"][teat, 0]) or not placed else pixels["right"][teat].copy(),
            robot[teat].copy() if placed else None,
            cov[teat].copy() if placed else None,
            np.sqrt(np.diag(cov[teat])) if placed else None,
            float(min(1.0, max(0.0, score))), source[teat]))
    return teats
