"""Snap a click to the centre of the dark 2 mm hole at a teat tip (thesis §2.1.6, §5.2).

The thesis's operators clicked the hole by eye at full-image scale and §5.2 shows a one-pixel
mismatch moves the point by about a millimetre. The hole is a small dark blob on the bright,
shaded tip, so inside a window around the click we take the connected dark region nearest the
click (threshold halfway between the window's darkest values and its typical brightness) and
return its darkness-weighted centroid: sub-pixel, and independent of where inside the hole the
click landed. A glint on the rim (Fig. 5.2b) is bright and so is ignored by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array


@dataclass(frozen=True)
class SnapResult:
    """pixel (2,): the refined (u, v); found: whether a hole was found (else pixel = the click);
    moved_px: distance from the click; contrast: hole darkness relative to its surroundings (0..1);
    area_px: the blob's size; reason: why nothing was found, if so."""

    pixel: NDArray[np.float64]
    found: bool
    moved_px: float
    contrast: float
    area_px: int
    reason: str = ""


def snap_to_hole(image: ArrayLike, pixel: ArrayLike, *, search_radius_px: float = 12.0,
                 min_area_px: int = 3, max_area_px: int = 400, min_contrast: float = 0.15,
                 exclude_border: bool = False, min_fill: float = 0.0, max_aspect: float = float("inf")
                 ) -> SnapResult:
    """Refine `pixel` (u, v) in `image` (H, W) or (H, W, 3) uint8 to the nearest dark hole's centroid.

    exclude_border: ignore dark regions that touch the search window's edge (a dark background cut
    by the window is not a hole; the calibration marker's snap uses this with a wide window).
    min_fill, max_aspect: a dot seen at an angle is an ellipse — it fills π/4 of its bounding box
    and is not much longer than wide; a dark edge or shadow band is neither."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image: expected a (H, W) or (H, W, 3) image, got shape {np.shape(image)}")
    click = as_array("pixel", pixel, (2,))
    if not search_radius_px > 1:
        raise ValueError(f"search_radius_px: must be > 1, got {search_radius_px}")
    height, width = img.shape
    if not (0 <= click[0] <= width - 1 and 0 <= click[1] <= height - 1):
        raise ValueError(f"pixel: ({click[0]:.1f}, {click[1]:.1f}) is outside the {width}×{height} image")

    r = int(np.ceil(search_radius_px))
    u0, v0 = int(round(click[0])), int(round(click[1]))
    left, top = max(0, u0 - r), max(0, v0 - r)
    right, bottom = min(width, u0 + r + 1), min(height, v0 + r + 1)
    window = cv2.GaussianBlur(img[top:bottom, left:right].astype(np.float32), (3, 3), 0.7)

    dark = float(np.percentile(window, 2))
    typical = float(np.percentile(window, 60))
    contrast = (typical - dark) / max(typical, 1.0)
    if contrast < min_contrast:
        return SnapResult(click.copy(), False, 0.0, contrast, 0, "no dark hole near the click (too little contrast)")
    mask = (window < 0.5 * (dark + typical)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    yy, xx = np.mgrid[top:bottom, left:right]
    best: tuple[float, int] | None = None
    for label in range(1, count):
        area = int(stats[label, cv2.CC_STAT_AREA])
        if not min_area_px <= area <= max_area_px:
            continue
        x, y, w, h = (int(stats[label, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                   cv2.CC_STAT_HEIGHT))
        if exclude_border and (x == 0 or y == 0 or x + w >= mask.shape[1] or y + h >= mask.shape[0]):
            continue
        if area < min_fill * w * h or max(w, h) > max_aspect * min(w, h):
            continue
        in_blob = labels == label
        distance = float(np.min(np.hypot(xx[in_blob] - click[0], yy[in_blob] - click[1])))
        if distance <= search_radius_px and (best is None or distance < best[0]):
            best = (distance, label)
    if best is None:
        return SnapResult(click.copy(), False, 0.0, contrast, 0, "no hole-sized dark blob within the search radius")
    blob = (labels == best[1]).astype(np.uint8)
    # The threshold cuts the hole's anti-aliased rim unevenly; weighting the darkness over the blob
    # grown by two pixels takes the rim in whole, so the centroid is unbiased to ~0.01 px.
    region = cv2.dilate(blob, np.ones((5, 5), np.uint8)).astype(bool)
    raw = img[top:bottom, left:right].astype(np.float64)
    weights = (typical - raw[region]).clip(min=0.0) + 1e-9
    refined = np.array([np.sum(xx[region] * weights), np.sum(yy[region] * weights)]) / weights.sum()
    return SnapResult(refined, True, float(np.hypot(*(refined - click))), contrast, int(blob.sum()))
