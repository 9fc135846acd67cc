"""Find a teat tip's dark 2 mm hole near where it is predicted, score it, and refuse a poor match.

The live tracker (core/vision/tip_tracking.py) knows, from the filter, where each tip should be in
each image and how big its hole should look there (2 mm at the tip's depth). So unlike the snap of
a click (core/vision/snap_to_tip.py), which takes the nearest dark blob of any plausible size,
this looks only at blobs of the expected size and shape, scores each, and answers "not found"
rather than take a doubtful one:

- size: the blob's area against the expected disc's (a shadow band or the dark doorframe is far
  bigger; sensor noise far smaller);
- shape: the blob fills π/4 of its bounding box and is nearly round (a hole seen at an angle is an
  ellipse, not a streak);
- darkness: the hole against the tip face around it;
- place: within the search radius of the prediction; nearer breaks a near tie.

Two candidates scoring nearly alike (another dark feature of the same size beside the tip) are
ambiguous: refused, because taking the wrong one would make the measurement worse than the
prediction it started from. The centroid is the darkness-weighted one of snap_to_tip, whose
accuracy on the rendered holes is a few hundredths of a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array, as_finite_scalar

__all__ = ["HoleMatch", "match_hole"]

MIN_SCORE = 0.35          # below this a candidate is not taken (scores are 0..1)
AMBIGUITY_RATIO = 0.8     # a runner-up scoring at least this fraction of the best: ambiguous
MIN_CONTRAST = 0.15       # the window's darkest against its typical brightness


@dataclass(frozen=True)
class HoleMatch:
    """pixel (2,): the hole's centroid, or the prediction when not found; score 0..1 (0 when not
    found); moved_px: from the prediction; candidates: blobs of plausible size seen; reason: why
    not found."""

    pixel: NDArray[np.float64]
    found: bool
    score: float
    moved_px: float
    candidates: int
    reason: str = ""


def _percentiles(values: NDArray[np.floating], *q_percent: float) -> tuple[float, ...]:
    """np.percentile(values, q) for each q (its default linear method), from one np.partition: the same
    numbers (to float rounding) at a fraction of the cost — np.percentile's generality costs ~0.2 ms
    a call, several times the partition, and the tracker asks eight windows a pair."""
    flat = values.ravel()
    n = flat.size
    spots = []
    for q in q_percent:
        virtual = (q / 100.0) * (n - 1)
        below = min(int(math.floor(virtual)), n - 1)
        spots.append((below, min(below + 1, n - 1), virtual - below))
    ordered = np.partition(flat, sorted({k for below, above, _ in spots for k in (below, above)}))
    out = []
    for below, above, gamma in spots:
        a, b = float(ordered[below]), float(ordered[above])
        # numpy's _lerp: from the nearer end, so a run of equal values gives exactly that value
        out.append(a + (b - a) * gamma if gamma < 0.5 else b - (b - a) * (1.0 - gamma))
    return tuple(out)


def _not_found(predicted: NDArray[np.float64], reason: str, candidates: int = 0) -> HoleMatch:
    return HoleMatch(predicted.copy(), False, 0.0, 0.0, candidates, reason)


def match_hole(image: ArrayLike, predicted_px: ArrayLike, *, expected_radius_px: float, search_radius_px: float,
               min_score: float = MIN_SCORE) -> HoleMatch:
    """The hole nearest `predicted_px` (u, v) in `image` (H, W) uint8 whose size fits a disc of
    `expected_radius_px`, within `search_radius_px`; see the module docstring for the score."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image: expected a (H, W) or (H, W, 3) image, got shape {np.shape(image)}")
    predicted = as_array("predicted_px", predicted_px, (2,))
    radius = as_finite_scalar("expected_radius_px", expected_radius_px, positive=True)
    search = as_finite_scalar("search_radius_px", search_radius_px, positive=True)
    height, width = img.shape
    if not (0 <= predicted[0] <= width - 1 and 0 <= predicted[1] <= height - 1):
        return _not_found(predicted, "predicted outside the image")

    half = int(math.ceil(search + 2.0 * radius + 3.0))
    u0, v0 = int(round(predicted[0])), int(round(predicted[1]))
    left, top = max(0, u0 - half), max(0, v0 - half)
    right, bottom = min(width, u0 + half + 1), min(height, v0 + half + 1)
    raw = img[top:bottom, left:right].astype(np.float32)
    window = cv2.GaussianBlur(raw, (3, 3), 0.7)
    dark, typical = _percentiles(window, 0.2, 60.0)  # a small hole is ~1 % of the window
    contrast = (typical - dark) / max(typical, 1.0)
    if contrast < MIN_CONTRAST:
        return _not_found(predicted, "no dark hole near the prediction (too little contrast)")
    mask = (window < 0.5 * (dark + typical)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    expected_area = math.pi * radius * radius
    # the threshold at half depth cuts a small, blurred disc inside its rim: accept a wide band
    low_area, high_area = max(2.0, 0.2 * expected_area), max(6.0, 3.0 * expected_area)
    scored: list[tuple[float, int, float]] = []   # (score, label, distance)
    plausible = 0
    for label in range(1, count):
        area = float(stats[label, cv2.CC_STAT_AREA])
        if not low_area <= area <= high_area:
            continue
        x, y, w, h = (int(stats[label, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                   cv2.CC_STAT_HEIGHT))
        if x == 0 or y == 0 or x + w >= mask.shape[1] or y + h >= mask.shape[0]:
            continue  # cut by the window: part of something bigger
        plausible += 1
        blob = labels[y:y + h, x:x + w] == label
        ys, xs = np.nonzero(blob)
        centre = np.array([xs.mean() + x + left, ys.mean() + y + top])
        distance = float(np.hypot(*(centre - predicted)))
        if distance > search:
            continue
        fill = area / float(w * h)
        aspect = max(w, h) / max(1.0, min(w, h))
        size_term = math.exp(-abs(math.log(area / (0.55 * expected_area))))  # the half-depth cut is ~0.55 of it
        shape_term = min(1.0, fill / 0.6) * (1.0 if aspect <= 1.6 else math.exp(-(aspect - 1.6)))
        darkness = (typical - float(window[y:y + h, x:x + w][blob].min())) / max(typical, 1.0)
        dark_term = min(1.0, darkness / 0.3)
        place_term = math.exp(-0.5 * (distance / max(0.5 * search, 1.0)) ** 2)
        scored.append((size_term * shape_term * dark_term * (0.75 + 0.25 * place_term), label, distance))
    if not scored:
        return _not_found(predicted, "no hole-sized dark blob within the search radius", plausible)
    scored.sort(reverse=True)
    best_score, best_label, _ = scored[0]
    if best_score < min_score:
        return _not_found(predicted, f"best candidate scored {best_score:.2f} < {min_score:g}", plausible)
    if len(scored) > 1 and scored[1][0] >= AMBIGUITY_RATIO * best_score:
        return _not_found(predicted, f"ambiguous: two hole-like blobs scored {best_score:.2f} and {scored[1][0]:.2f}",
                          plausible)
    blob = (labels == best_label).astype(np.uint8)
    # Darkness-weighted over the blob grown by two pixels (the whole anti-aliased rim), the darkness
    # counted from the face right around the hole (the median of a ring beyond that): the window's
    # typical brightness may be the background, darker than the face, which would cut the rim.
    region = cv2.dilate(blob, np.ones((5, 5), np.uint8)).astype(bool)
    ring = cv2.dilate(blob, np.ones((9, 9), np.uint8)).astype(bool) & ~region
    face = _percentiles(raw[ring], 50.0)[0] if ring.any() else typical
    yy, xx = np.nonzero(region)
    weights = (face - raw[region].astype(np.float64)).clip(min=0.0) + 1e-9
    refined = np.array([np.sum((xx + left) * weights), np.sum((yy + top) * weights)]) / weights.sum()
    return HoleMatch(refined, True, float(best_score), float(np.hypot(*(refined - predicted))), plausible)
