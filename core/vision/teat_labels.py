"""Which measured tip is which teat: labels 1–4 from the robot-frame geometry (issue 17).

Numbering (ARCHITECTURE.md, our reading of thesis Fig. 2.4): 1 and 3 the rear pair (closer to the
robot and the cameras), 2 and 4 the front pair; 1 and 2 on the cow's left (+y), 3 and 4 on her
right. Her cluster frame (core/teat_pattern.py) has x from the rear pair's midpoint to the front
pair's, z up, y to her left; she stands with her head away from the robot, so that x is about the
robot's +x, give or take how she turned in the stall.

The points are labelled by fitting a template of the four tips in her cluster frame to them, as
the stored pattern is fitted elsewhere (core/pattern_fit.py, core/misid/level_fit.py): a yaw about
the vertical and a translation, in closed form (2-D Kabsch on xy, the mean z offset) — for every
way of giving each teat one of the points or none. The template is her stored pattern when there
is one (tight: a few mm), else the herd's typical udder (rear teats ~90 mm apart, front ~180,
130 mm front to rear, front tips ~5 mm higher: drivers/sim/herd.py's means, thesis §2.1.3) with a
wide tolerance. The cost of a labelling is

    Σ |residual|² / σ² over the labelled points + (yaw / σ_yaw)²
      + MISSING_COST per teat left without a point + UNUSED_COST per point left without a teat,

so an extra point (something that passed as a tip and was matched in both images) is left out
when the other four fit better without it, and a teat hidden in one image is left out rather than
given a wrong point. Front/rear comes from the pair widths and the heading, left/right from the
heading: a mirrored labelling is a cow turned 180°, which the yaw prior refuses.

Each teat's confidence is how much worse the best labelling that treats it differently fits:
1 − exp(−Δ/2), Δ the cost difference (a χ²-like margin).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import make_transform, rotation_z
from core.teat_pattern import TeatPattern
from core.validation import as_points

__all__ = ["HERD_TEMPLATE_MM", "Labelling", "label_tips"]

# The herd's typical udder in her cluster frame (teats 1–4), centred.
HERD_TEMPLATE_MM = np.array([[-65.0, 45.0, -1.25], [65.0, 90.0, 3.75], [-65.0, -45.0, -1.25], [65.0, -90.0, 3.75]])
HERD_SIGMA_MM = np.array([22.0, 22.0, 12.0])   # how far a cow's tips lie from the template, per axis
PATTERN_SIGMA_MM = np.array([4.0, 4.0, 4.0])   # ... from her own stored pattern (posture, fill, the fit)
HERD_YAW_SIGMA_RAD = math.radians(20.0)        # how she stands in a stall: facing away from the robot, give or take
PATTERN_YAW_SIGMA_RAD = math.radians(60.0)     # her own shape decides; the heading only breaks ties
MISSING_COST = 9.0
UNUSED_COST = 9.0
MAX_POINTS = 8                                 # the enumeration grows as k⁴; more is not an udder


@dataclass(frozen=True, eq=False)
class Labelling:
    """index (4,): the point given to teats 1–4 (−1: none). confidence (4,): 0..1 per teat (0 for
    none). T_robot_cluster (4, 4): the fitted template's pose (yaw, translation) — with a pattern,
    where it puts her teats. cost: the labelling's cost (module docstring). unused: points left
    without a teat."""

    index: NDArray[np.int64]
    confidence: NDArray[np.float64]
    T_robot_cluster: NDArray[np.float64]
    cost: float
    unused: tuple[int, ...]


@lru_cache(maxsize=16)
def _assignments(count: int) -> NDArray[np.int64]:
    """(A, 4) every way to give teats 1–4 distinct points of `count` or none (−1), ≥ 2 given."""
    rows = []
    choices = [-1, *range(count)]
    for combo in itertools.product(choices, repeat=4):
        used = [c for c in combo if c >= 0]
        if len(used) >= 2 and len(set(used)) == len(used):
            rows.append(combo)
    out = np.array(rows, dtype=np.int64).reshape(-1, 4)
    out.setflags(write=False)
    return out


def _fit_all(template: NDArray[np.float64], points: NDArray[np.float64], assign: NDArray[np.int64]
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per assignment: yaw (A,), translation (A, 3), residuals (A, 4, 3) (zero where no point)."""
    given = assign >= 0                                          # (A, 4)
    w = given.astype(np.float64)
    n = w.sum(axis=1)                                            # (A,)
    dst = points[np.where(given, assign, 0)] * w[:, :, None]     # (A, 4, 3)
    src = template[None, :, :] * w[:, :, None]
    src_mean = src.sum(axis=1) / n[:, None]
    dst_mean = dst.sum(axis=1) / n[:, None]
    a = (template[None] - src_mean[:, None, :]) * w[:, :, None]
    b = (points[np.where(given, assign, 0)] - dst_mean[:, None, :]) * w[:, :, None]
    s = np.sum(a[:, :, 0] * b[:, :, 1] - a[:, :, 1] * b[:, :, 0], axis=1)
    c = np.sum(a[:, :, 0] * b[:, :, 0] + a[:, :, 1] * b[:, :, 1], axis=1)
    yaw = np.arctan2(s, c)
    cos, sin = np.cos(yaw), np.sin(yaw)
    rotated = np.stack([cos[:, None] * template[None, :, 0] - sin[:, None] * template[None, :, 1],
                        sin[:, None] * template[None, :, 0] + cos[:, None] * template[None, :, 1],
                        np.broadcast_to(template[None, :, 2], (len(assign), 4))], axis=2)   # (A, 4, 3)
    rot_mean = (rotated * w[:, :, None]).sum(axis=1) / n[:, None]
    t = dst_mean - rot_mean
    residual = (points[np.where(given, assign, 0)] - rotated - t[:, None, :]) * w[:, :, None]
    return yaw, t, residual


def label_tips(points_robot_mm: ArrayLike, *, pattern: TeatPattern | None = None,
               scores: ArrayLike | None = None) -> Labelling:
    """Label k points (k, 3) in the robot frame as teats 1–4 (module docstring).

    scores (k,): 0..1 per point; a low score makes a point cheaper to leave out. With fewer than
    two points there is nothing to fit: every teat gets none."""
    points = as_points("points_robot_mm", points_robot_mm) if len(np.asarray(points_robot_mm)) else np.zeros((0, 3))
    k = len(points)
    if k > MAX_POINTS:
        raise ValueError(f"points_robot_mm: {k} points; at most {MAX_POINTS} can be labelled (filter the candidates)")
    weights = np.ones(k) if scores is None else np.clip(np.asarray(scores, dtype=np.float64).reshape(k), 1e-3, 1.0)
    if k < 2:
        return Labelling(np.full(4, -1, dtype=np.int64), np.zeros(4), np.eye(4), math.inf, tuple(range(k)))
    if pattern is not None:
        template = np.asarray(pattern.points_mm, dtype=np.float64)
        sigma, yaw_sigma = PATTERN_SIGMA_MM, PATTERN_YAW_SIGMA_RAD
    else:
        template, sigma, yaw_sigma = HERD_TEMPLATE_MM, HERD_SIGMA_MM, HERD_YAW_SIGMA_RAD
    assign = _assignments(k)
    yaw, t, residual = _fit_all(template, points, assign)
    given = assign >= 0
    fit_cost = np.sum((residual / sigma) ** 2, axis=(1, 2))
    # a point left out costs more the more tip-like it looked
    used = np.zeros((len(assign), k), dtype=bool)
    rows, cols = np.nonzero(given)
    used[rows, assign[rows, cols]] = True
    unused_cost = ((~used) * (UNUSED_COST * (0.5 + 0.5 * weights))[None, :]).sum(axis=1)
    # a labelled point that looked less tip-like costs a little (ties go to the better candidates)
    point_cost = ((used * (-np.log(weights)))[:, :]).sum(axis=1)
    cost = fit_cost + (yaw / yaw_sigma) ** 2 + MISSING_COST * (~given).sum(axis=1) + unused_cost + point_cost
    best = int(np.argmin(cost))
    index = assign[best].copy()
    confidence = np.zeros(4)
    for teat in range(4):
        if index[teat] < 0:
            continue
        other = assign[:, teat] != index[teat]
        margin = float(np.min(cost[other]) - cost[best]) if np.any(other) else math.inf
        confidence[teat] = 1.0 - math.exp(-0.5 * max(margin, 0.0))
    T = make_transform(rotation_z(float(yaw[best])), t[best])
    unused = tuple(int(i) for i in range(k) if not used[best, i])
    return Labelling(index, confidence, T, float(cost[best]), unused)
