"""The udder's shift from tips each seen in one image: lines of sight from two cameras fix all three axes.

Why: as the effector comes under the udder each floor camera keeps some of the tips and loses the
others (core/vision/tip_tracking.py). A tip seen in one image gives its pixel's line of sight: two
coordinates, not its depth along the line. Alone, the tracker holds that depth near where the tip
was last seen in both images, so a sway along the line goes unseen (in the executor bench up to
4 mm over the three seconds of an approach, all four tips together). But the udder moves as one
body and the two cameras look from 30° apart: the left camera's lines of sight fix the shift
across them, the right camera's across theirs, and together they fix the shift in all three axes.

`shift_from_lines_of_sight` takes, per tip seen in one image, where it was last seen in both
(its anchor) and its line-of-sight measurement (the point of the line nearest the anchor and that
measurement's covariance, tight across the line, loose along it) and returns the one shift that
best puts every anchor on its line — the information-weighted mean of the tips' displacements,
with only their across-line information counted, and a prior of no shift (σ `prior_sigma_mm`) for
a direction no line fixes (every tip seen by the same camera). Pure: arrays in, a shift out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array

__all__ = ["shift_from_lines_of_sight"]


def shift_from_lines_of_sight(anchors_mm: ArrayLike, points_mm: ArrayLike, covariances_mm2: ArrayLike, *,
                              prior_sigma_mm: float = 5.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(shift (3,), its covariance (3, 3)) of K anchors (K, 3) onto their lines of sight, each given by
    a point on it (K, 3) and that point's covariance (K, 3, 3) whose loosest axis is along the line."""
    anchors = as_array("anchors_mm", anchors_mm, (None, 3))
    k = anchors.shape[0]
    points = as_array("points_mm", points_mm, (k, 3))
    covariances = as_array("covariances_mm2", covariances_mm2, (k, 3, 3))
    if not (np.isfinite(prior_sigma_mm) and prior_sigma_mm > 0):
        raise ValueError(f"prior_sigma_mm: expected a σ > 0 mm, got {prior_sigma_mm!r}")
    information = np.eye(3) / prior_sigma_mm ** 2
    pulled = np.zeros(3)
    for anchor, point, covariance in zip(anchors, points, covariances, strict=True):
        values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
        if not np.all(np.isfinite(values)) or values[0] <= 0:
            raise ValueError("covariances_mm2: expected positive definite covariances")
        # across the line only: its loosest axis (the line itself) carries the anchor's own depth
        across = vectors[:, :2] @ np.diag(1.0 / values[:2]) @ vectors[:, :2].T
        information += across
        pulled += across @ (point - anchor)
    covariance = np.linalg.inv(information)
    return covariance @ pulled, covariance
