"""Find a parlour teat's rounded end near where its tip is predicted, score it, and refuse a doubtful
one: the parlour's counterpart of core/vision/hole_match.py for the live tracker (issue 17).

A parlour teat has no hole (drivers/sim/parlour_cow.py): its tip is the lowest point of the end
sphere, inside the end's outline as the floor cameras look up at it. The detector
(core/vision/teat_detect.py) finds the end's outline circle (centre = the sphere's centre as seen,
radius R px) and puts the tip at C − r·ẑ (core/vision/parlour_stereo.py). Here, with the tip
predicted at a pixel and the end's radius expected at R px:

1. the outline circle the predicted tip belongs to is seeded where its centre must be: the tip's
   line of sight moved up (the robot's ẑ seen from this camera) by R/f — the inverse of
   parlour_stereo.tip_pixels — so the finder looks in the right place whatever the camera's tilt;
2. the finder's own rounding of an end from a seed (core/vision/parlour_candidates.py
   `find_parlour_candidates_near`, its RANSAC of circles on sharp edges, the U fit, the parallel
   readings, the "no hole" check) is run on a window around that seed only: the gradients of a
   ~250 px window instead of the 1.4 Mpx image, so a tip costs a few milliseconds. A tracker that
   measured the end in the previous frame gives its U instead (`outline`, moved to the
   prediction): the finder fits it again from there (`find_parlour_ends_from`), skipping the
   RANSAC — whose random circles, drawn afresh from a seed that moves with the prediction, may
   settle on an outline a few pixels along the teat from last frame's on the very same image —
   and searches from the seed only when that U no longer fits or no longer has the expected size
   (`OUTLINE_SIZE_TOL`: refitted frame after frame, it may creep onto a nearby edge);
3. the end found is refused when it is doubtful: its tip pixel (`tip_pixels`: depth-independent)
   beyond `search_radius_px` of the prediction (an end next to where it should be is another
   teat's, or the tracker is lost), its radius beyond `SIZE_TOL` (log) of the expected one, or its
   outline's score below `min_score`.

The stereo pair (tip_tracking.py) then matches the two images' ends as the detector does
(`match_candidates`, which takes each image's reading — outline or its dark rim's inner edge —
that the other agrees with, and checks the epipolar distance and the two sizes) and places the tip
as the detector does (`parlour_tips`). So the tracker measures the point the selection was made
of, and `EndMatch.pixel` is that tip as seen in this image (for a tip seen in one image only, its
line of sight: tip_tracking.py `ray_constraint`).

Pure computation on its inputs: no I/O, no truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.stereo_rig import StereoRig
from core.validation import as_array, as_finite_scalar
from core.vision.parlour_candidates import (ParlourCandidateSettings, find_parlour_candidates_near,
                                            find_parlour_ends_from)
from core.vision.parlour_stereo import tip_pixels
from core.vision.teat_candidates import TipCandidate, as_gray

__all__ = ["END_RADIUS_MM", "EndMatch", "SIZE_TOL", "at_known_radius", "end_seed_px", "match_end"]

END_RADIUS_MM = ParlourCandidateSettings().end_radius_mm   # the finder's nominal end radius (a teat's is 5–14 mm)
MIN_SCORE = 0.4            # the finder's own min_score: an outline scored below is not an end
# |log| of the found radius over the expected one: the detector's size_tol (an end's radius is
# known to 4–16 mm before it is measured; once measured, its readings differ by one edge: ~20 %)
SIZE_TOL = 0.7
WINDOW_MARGIN_PX = 12      # beyond the finder's reach: its gradients' blur and the parallels' outward reach
OUTLINE_SIZE_TOL = 0.1     # |log| of a refitted U's radius over the expected one beyond which it is searched for again


@dataclass(frozen=True)
class EndMatch:
    """pixel (2,): the tip (the end sphere's lowest point) as seen in this image, or the prediction
    when not found; score 0..1 (0 when not found); moved_px: from the prediction; candidates: ends
    the finder rounded near the seed; reason: why not found. candidate: the end's outline circle
    (image coordinates, its other readings as alternatives; None when not found), for the stereo
    matching; reading: which of its readings `pixel` is the tip of (TipCandidate.reading)."""

    pixel: NDArray[np.float64]
    found: bool
    score: float
    moved_px: float
    candidates: int
    reason: str = ""
    candidate: TipCandidate | None = None
    reading: int = 0

    @property
    def radius_px(self) -> float:
        """The end's apparent radius at `reading` (NaN when not found)."""
        return math.nan if self.candidate is None else float(self.candidate.reading(self.reading)[1])

    def outline(self) -> NDArray[np.float64] | None:
        """(6,) the end's U at `reading` (u, v, R, axis, taper_l, taper_r: end_outline.py; the axis and
        tapers are its own reading's), image coordinates, for the next frame's first guess
        (`match_end(outline=)`); None when not found."""
        if self.candidate is None:
            return None
        (u, v), radius = self.candidate.reading(self.reading)
        f = self.candidate.features
        return np.array([u, v, radius, f.get("axis", 0.0), f.get("taper_l", 0.1), f.get("taper_r", 0.1)])


def _not_found(predicted: NDArray[np.float64], reason: str, candidates: int = 0) -> EndMatch:
    return EndMatch(predicted.copy(), False, 0.0, 0.0, candidates, reason)


def _camera(rig: StereoRig, side: str):  # noqa: ANN202 - the rig's camera model
    if side not in ("left", "right"):
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
    return rig.left if side == "left" else rig.right


def end_seed_px(rig: StereoRig, side: str, tip_px: ArrayLike, radius_px: float, up_camera: ArrayLike
                ) -> NDArray[np.float64]:
    """(2,) where the centre of the end whose tip is seen at `tip_px` is seen, for an end of apparent
    radius `radius_px`: the inverse of parlour_stereo.tip_pixels. With τ the tip's ray (z = 1) and
    k = R/f, the centre's ray d (z = 1) satisfies d − k·ẑ ∥ τ, so d = (1 − k·ẑ_z)·τ + k·ẑ."""
    camera = _camera(rig, side)
    tau = np.append(camera.undistort_pixels(as_array("tip_px", tip_px, (2,))[None, :])[0], 1.0)
    up = as_array("up_camera", up_camera, (3,))
    k = float(radius_px) / float(np.mean(camera.fc))
    d = (1.0 - k * up[2]) * tau + k * up
    return camera.project(d[None, :])[0]


def _tips(rig: StereoRig, side: str, candidate: TipCandidate, up_camera: NDArray[np.float64]) -> NDArray[np.float64]:
    """(readings, 2) the tip pixel of each reading of the candidate (its own first)."""
    readings = [TipCandidate(pixel, candidate.score, size_px, candidate.size_mm)
                for pixel, size_px in (candidate.reading(k) for k in range(1 + len(candidate.alternatives)))]
    return tip_pixels(rig, side, readings, up_camera)


def at_known_radius(match: EndMatch, radius_px: float, *, rig: StereoRig, side: str, up_camera: ArrayLike
                    ) -> EndMatch:
    """`match` at its reading whose radius is nearest (in log) `radius_px`, the end's apparent radius
    from the radius the stereo pairs measured: a tip seen in one image only has no other image to
    pick the reading that agrees, so it is taken at the one that agreed before."""
    if match.candidate is None:
        return match
    c = match.candidate
    sizes = [c.reading(k)[1] for k in range(1 + len(c.alternatives))]
    k = int(np.argmin([abs(math.log(max(size, 1e-6) / radius_px)) for size in sizes]))
    tip = _tips(rig, side, c, as_array("up_camera", up_camera, (3,)))[k]
    return replace(match, pixel=tip, reading=k)


def match_end(image: ArrayLike, predicted_px: ArrayLike, *, rig: StereoRig, side: str, up_camera: ArrayLike,
              expected_radius_px: float, search_radius_px: float, min_score: float = MIN_SCORE,
              outline: ArrayLike | None = None, settings: ParlourCandidateSettings | None = None) -> EndMatch:
    """The rounded end whose tip is nearest `predicted_px` (u, v) in `image` (H, W) of the `side`
    camera of `rig`, for an end expected `expected_radius_px` in radius, its tip within
    `search_radius_px`; `up_camera` (3,): the robot's up in that camera's frame. `outline` (6,), if
    given: the end's U as the previous frame had it, moved to the prediction (`EndMatch.outline`),
    fitted again from there rather than searched for from a seed (module docstring, step 2), the
    search only if it no longer fits. `settings`: the finder's (its defaults, the detector's, when None)."""
    gray = as_gray(image)
    predicted = as_array("predicted_px", predicted_px, (2,))
    radius = as_finite_scalar("expected_radius_px", expected_radius_px, positive=True)
    search = as_finite_scalar("search_radius_px", search_radius_px, positive=True)
    up = as_array("up_camera", up_camera, (3,))
    s = settings or ParlourCandidateSettings()
    height, width = gray.shape
    if not (0 <= predicted[0] <= width - 1 and 0 <= predicted[1] <= height - 1):
        return _not_found(predicted, "predicted outside the image")
    # the finder's radii only: an end expected smaller or larger is looked for at the nearest it can find
    radius = float(np.clip(radius, *s.radius_px))
    seed = end_seed_px(rig, side, predicted, radius, up)
    # The window: the finder's reach from its seed (its RANSAC's rays reach max(2.5 R, R + 30) px,
    # its fit's 2.4 R), plus the search and a margin; an even corner keeps its half-resolution
    # gradients on the image's own grid.
    half = int(math.ceil(max(2.5 * radius, radius + 30.0) + search + WINDOW_MARGIN_PX))
    u0, v0 = int(round(seed[0])), int(round(seed[1]))
    left, top = max(0, u0 - half) & ~1, max(0, v0 - half) & ~1
    right, bottom = min(width, u0 + half + 1), min(height, v0 + half + 1)
    if right - left < 16 or bottom - top < 16:
        return _not_found(predicted, "the end's window is outside the image")
    offset = np.array([left, top], dtype=np.float64)
    window = gray[top:bottom, left:right]
    found = []
    if outline is not None:
        guess = as_array("outline", outline, (6,)).copy()
        guess[:2] -= offset
        found = find_parlour_ends_from(window, [guess], s)
        # fitted again frame after frame, a U may creep onto a nearby edge (a fold of the udder, the
        # background's): one whose radius no reading keeps near the expected is searched for afresh
        if found and min(abs(math.log(found[0].reading(k)[1] / radius))
                         for k in range(1 + len(found[0].alternatives))) > OUTLINE_SIZE_TOL:
            found = []
    if not found:
        found = find_parlour_candidates_near(window, [(seed[0] - left, seed[1] - top, radius)], s)
    if not found:
        return _not_found(predicted, "no rounded end near the prediction")
    # in image coordinates (the window's corner added to the circle and each of its readings)
    ends = [replace(c, pixel=c.pixel + offset,
                    alternatives=tuple((u + left, v + top, r) for u, v, r in c.alternatives)) for c in found]
    best: tuple[float, int, int, NDArray[np.float64]] | None = None    # (distance, end, reading, tip px)
    for j, end in enumerate(ends):
        tips = _tips(rig, side, end, up)
        for k, tip in enumerate(tips):
            distance = float(np.hypot(*(tip - predicted)))
            if best is None or distance < best[0]:
                best = (distance, j, k, tip)
    assert best is not None
    distance, j, k, tip = best
    end = ends[j]
    if distance > search:
        return _not_found(predicted, f"the end found has its tip {distance:.1f} px from the prediction "
                                     f"> {search:.1f} px", len(ends))
    size = float(end.reading(k)[1])
    if abs(math.log(size / float(expected_radius_px))) > SIZE_TOL:
        return _not_found(predicted, f"the end found is {size:.1f} px in radius, not the expected "
                                     f"{float(expected_radius_px):.1f} px", len(ends))
    if end.score < min_score:
        return _not_found(predicted, f"the end's outline scored {end.score:.2f} < {min_score:g}", len(ends))
    return EndMatch(tip.copy(), True, float(end.score), distance, len(ends), "", end, k)
