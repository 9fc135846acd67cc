"""The outline of a teat's rounded end hanging down, as a camera sees it: the "U" of an end circle
(centre, radius R) and the two sides of the teat, each a line tangent to the circle, opened outward
by its taper — what core/vision/parlour_candidates.py looks for and fits in one image.

- `Gradients`: the image's fine (σ = 1 px) and coarse (σ ≈ 2.4 px) gradients, sampled at sub-pixel
  points; an outline is where the fine one is well above the coarse one (a rendered or real
  silhouette is a step, the shading inside a teat a ramp);
- `ray_edges`: sharp edges along rays from a centre; `snap`: the strongest edge along each ray
  near a given U;
- `u_scores`: how much of a U's arc and sides lie on edges whose gradient follows its normal;
- `u_fit`: the U fitted by least squares to edge points; `parallels`: outlines parallel to a
  fitted one (the dark rim's inner edge and the true outline a few pixels apart).

A U is th = (u, v, R, axis, taper_l, taper_r): the circle's centre and radius (px), the angle of
its axis-down direction from image-down towards +u, and each side's taper (rad, outward positive).
Pure computation on numpy images.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from core.vision.parlour_candidates import ParlourCandidateSettings

__all__ = ["DIRS", "N_RAYS", "THETA", "Gradients", "outline", "parallels", "ray_edges", "side_offsets", "snap",
           "u_fit", "u_residuals", "u_scores"]


N_RAYS = 72
THETA = (np.arange(N_RAYS) + 0.5) * (2.0 * np.pi / N_RAYS) - np.pi   # from image-down (+v) towards +u
DIRS = np.stack([np.sin(THETA), np.cos(THETA)], axis=1)
_ARC = np.radians(np.linspace(-70.0, 70.0, 15))
_EVIDENCE_OFFSETS = np.array([-1.5, -0.5, 0.5, 1.5])


def remap(image: NDArray, points: NDArray) -> NDArray:
    """Bilinear samples of `image` (H, W) or (H, W, C) at points (..., 2) (u, v): (...) or (..., C),
    of the image's type; 0 outside."""
    shape = points.shape[:-1]
    channels = () if image.ndim == 2 else (image.shape[2],)
    n = math.prod(shape)
    if n == 0:
        return np.zeros(shape + channels, image.dtype)
    flat = points.reshape(-1, 2).astype(np.float32)
    if n >= 32000:  # remap's maps are at most 32767 on a side
        flat = np.concatenate([flat, np.zeros((-n % 1024, 2), np.float32)])
    out = cv2.remap(image, flat.reshape(-1, 1 if n < 32000 else 1024, 2), None, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape((-1,) + channels)[:n].reshape(shape + channels)


class Gradients:
    """The image's fine gradient (σ = 1 px) and coarse gradient (σ ≈ 2.4 px, at half resolution),
    DN per full-resolution pixel, sampled at sub-pixel points. Kept as OpenCV's 3×3 Sobel in int16
    (8× the derivative: a sample is good to 1/16 DN/px; float32 maps cost 4× the time to make)."""

    def __init__(self, gray: NDArray[np.uint8]) -> None:
        self.g = cv2.merge(cv2.spatialGradient(cv2.GaussianBlur(gray, (7, 7), 1.0)))
        self.c = cv2.merge(cv2.spatialGradient(cv2.GaussianBlur(cv2.pyrDown(gray), (7, 7), 1.1)))

    def fine(self, points: NDArray[np.float64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(gx, gy) at points (..., 2) (u, v)."""
        g = remap(self.g, points).astype(np.float32) * np.float32(0.125)
        return g[..., 0], g[..., 1]

    def coarse(self, points: NDArray[np.float64]) -> NDArray[np.float32]:
        """The coarse gradient's magnitude at points (..., 2), at least 0.5 (a floor for ratios)."""
        c = remap(self.c, (points - 0.5) * 0.5).astype(np.float32) * np.float32(0.0625)   # half-resolution px
        return np.maximum(np.sqrt(c[..., 0] ** 2 + c[..., 1] ** 2), np.float32(0.5))


def ray_edges(g: Gradients, centre: NDArray[np.float64], rho: NDArray[np.float64], rays: NDArray[np.int64],
              s: ParlourCandidateSettings, per_ray: int = 4) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Sharp radial step edges along `rays` from `centre` at distances `rho`: points (n, 2), ray (n,)."""
    d = DIRS[rays]
    pts = centre[None, None, :] + rho[None, :, None] * d[:, None, :]
    gx, gy = g.fine(pts)
    a = np.abs(gx * d[:, None, 0] + gy * d[:, None, 1])
    core = a[:, 1:-1]
    peak = (core >= a[:, :-2]) & (core > a[:, 2:]) & (core >= s.min_grad_dn)
    # a step, not a ramp: the fine gradient well above the coarse one there (sampled at the peaks only)
    pr, pc = np.nonzero(peak)
    mag = np.sqrt(gx[pr, pc + 1] ** 2 + gy[pr, pc + 1] ** 2)
    peak[pr, pc] = mag >= s.min_step * g.coarse(pts[pr, pc + 1])
    value = np.where(peak, core, 0.0)
    if per_ray < value.shape[1]:
        order = np.argpartition(-value, per_ray - 1, axis=1)[:, :per_ray]
    else:
        order = np.broadcast_to(np.arange(value.shape[1]), value.shape)
    row, col = np.nonzero(np.take_along_axis(value, order, axis=1) > 0.0)
    j = order[row, col] + 1
    r = rho[j] + peak_offsets(a, row, j) * (rho[1] - rho[0])
    return centre[None, :] + r[:, None] * d[row], rays[row]


def peak_offsets(a: NDArray, row: NDArray[np.int64], j: NDArray[np.int64]) -> NDArray[np.float64]:
    """Sub-sample offsets of the peaks at (row, j) of profiles a: the vertex of the parabola through
    the peak and its two neighbours."""
    y0, y1, y2 = a[row, j - 1], a[row, j], a[row, j + 1]
    den = y0 - 2.0 * y1 + y2
    return np.where(den < 0.0, 0.5 * (y0 - y2) / np.where(den < 0.0, den, -1.0), 0.0)


# --- the U: an end circle and its two tangent sides -------------------------------------------


def outline(c: NDArray, R: NDArray, axis: NDArray, taper_l: NDArray, taper_r: NDArray, side_reach: float
            ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Samples (and unit normals) of H U's: arc (H, A, 2) about the axis-down direction, sides
    (H, 2, S, 2) from each tangent point up to side_reach radii, opened outward by its taper.
    axis: the angle of axis-down from image-down towards +u (rad)."""
    along_s = np.linspace(0.15, side_reach, 8)
    down = np.stack([np.sin(axis), np.cos(axis)], axis=-1)
    perp = np.stack([down[:, 1], -down[:, 0]], axis=-1)
    arc_n = np.cos(_ARC)[None, :, None] * down[:, None, :] + np.sin(_ARC)[None, :, None] * perp[:, None, :]
    arc = c[:, None, :] + R[:, None, None] * arc_n
    sides, side_n = [], []
    for sign, taper in ((1.0, taper_r), (-1.0, taper_l)):
        omega = sign * (0.5 * np.pi - taper)
        n = np.cos(omega)[:, None] * down + np.sin(omega)[:, None] * perp
        t0 = c + R[:, None] * n
        along = -np.cos(taper)[:, None] * down + sign * np.sin(taper)[:, None] * perp
        pts = t0[:, None, :] + (along_s[None, :, None] * R[:, None, None]) * along[:, None, :]
        sides.append(pts)
        side_n.append(np.broadcast_to(n[:, None, :], pts.shape))
    return arc, arc_n, np.stack(sides, axis=1), np.stack(side_n, axis=1)


def on_edge(g: Gradients, pts: NDArray, normals: NDArray, s: ParlourCandidateSettings) -> NDArray[np.bool_]:
    """Per sample: a sharp edge whose gradient follows the normal within ±1.5 px of it."""
    p = pts[..., None, :] + _EVIDENCE_OFFSETS[:, None] * normals[..., None, :]
    gx, gy = g.fine(p)
    along = np.abs(gx * normals[..., None, 0] + gy * normals[..., None, 1])
    mag = np.sqrt(gx * gx + gy * gy)
    coarse = g.coarse(pts)[..., None]            # smooth: once per sample
    good = (mag >= s.min_step * coarse) & (along >= s.align * mag) & (along >= s.min_grad_dn)
    return good.any(axis=-1)


def u_scores(g: Gradients, c: NDArray, R: NDArray, axis: NDArray, taper_l: NDArray, taper_r: NDArray,
              s: ParlourCandidateSettings) -> tuple[NDArray, NDArray, NDArray]:
    """(score, arc coverage, side coverage (H, 2)) of H U's: the arc's coverage, times more the
    better both sides are covered."""
    arc, arc_n, side, side_n = outline(c, R, axis, taper_l, taper_r, s.side_reach)
    arc_cov = on_edge(g, arc, arc_n, s).mean(axis=1)
    side_cov = on_edge(g, side, side_n, s).mean(axis=2)
    score = arc_cov * (0.4 + 0.6 * np.sqrt(0.5 * side_cov.max(axis=1) + 0.5 * side_cov.min(axis=1)))
    return score, arc_cov, side_cov


def u_residuals(p: NDArray[np.float64], th: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Signed distances of points (n, 2) from the U th = (u, v, R, axis, taper_l, taper_r): each to
    the part it faces (0 arc, 1 left side, 2 right side); its height y along axis-down; ∂/∂th."""
    cu, cv, R, axis, tl, tr = th
    sa, ca = math.sin(axis), math.cos(axis)
    qx, qy = p[:, 0] - cu, p[:, 1] - cv
    x = qx * ca - qy * sa                     # across the axis (towards the right side)
    y = qx * sa + qy * ca                     # along axis-down
    omega = np.arctan2(x, y)
    part = np.where(omega > 0.5 * np.pi - tr, 2, np.where(omega < -(0.5 * np.pi - tl), 1, 0))
    rr = np.hypot(x, y) + 1e-9
    ctr, strr, ctl, stl = math.cos(tr), math.sin(tr), math.cos(tl), math.sin(tl)
    res = np.where(part == 0, rr - R, np.where(part == 2, x * ctr + y * strr - R, -x * ctl + y * stl - R))
    rx = np.where(part == 0, x / rr, np.where(part == 2, ctr, -ctl))
    ry = np.where(part == 0, y / rr, np.where(part == 2, strr, stl))
    J = np.empty((len(p), 6))
    J[:, 0] = -rx * ca - ry * sa
    J[:, 1] = rx * sa - ry * ca
    J[:, 2] = -1.0
    J[:, 3] = -rx * y + ry * x
    J[:, 4] = np.where(part == 1, x * stl + y * ctl, 0.0)
    J[:, 5] = np.where(part == 2, -x * strr + y * ctr, 0.0)
    return res, part, y, J


_TAPER_PRIOR = np.diag([1e-3, 1e-3, 1e-3, 0.3, 3.0, 3.0])   # damping, and a pull to equal tapers (see u_fit)


def u_fit(p: NDArray[np.float64], th: NDArray[np.float64], s: ParlourCandidateSettings,
           bands: tuple[float, ...] = (3.0, 2.0, 1.5, 1.2)) -> tuple[NDArray[np.float64], NDArray[np.bool_],
                                                                    NDArray[np.int64]] | None:
    """Gauss–Newton fit of the U to edge points within a shrinking band of it (Huber weights; the
    axis and the two tapers are one direction too many: a weak pull to equal tapers fixes the
    axis as the sides' bisector). (th, inliers, part) or None when it loses its points."""
    th = np.array(th, dtype=np.float64)
    r_min, r_max = s.radius_px
    for band in bands:
        res, part, y, J = u_residuals(p, th)
        sel = (np.abs(res) < band) & (y > -1.6 * th[2])
        if sel.sum() < 10:
            return None
        r0 = res[sel]
        w = np.sqrt(np.minimum(1.0, 1.0 / np.maximum(np.abs(r0), 1e-9)))
        Jw = J[sel] * w[:, None]
        normal = Jw.T @ Jw + _TAPER_PRIOR.T @ _TAPER_PRIOR
        rhs = Jw.T @ (-r0 * w) + _TAPER_PRIOR.T @ np.array([0.0, 0.0, 0.0, 0.0, -3.0 * (th[4] - 0.1),
                                                             -3.0 * (th[5] - 0.1)])
        try:
            th = th + np.linalg.solve(normal, rhs)
        except np.linalg.LinAlgError:
            return None
        th[4:] = np.clip(th[4:], -0.1, 0.45)
        if not 0.7 * r_min < th[2] < 1.3 * r_max:
            return None
    res, part, y, _ = u_residuals(p, th)
    return th, (np.abs(res) < 1.2) & (y > -1.6 * th[2]), part


def snap(g: Gradients, th: NDArray[np.float64], s: ParlourCandidateSettings, band: float = 3.5
          ) -> NDArray[np.float64]:
    """Edge points (n, 2) on the U th: along each ray from its centre, the strongest sharp edge
    within ±band px of where the ray crosses the U's outline (arc or side, up to 1.6 R)."""
    cu, cv, R, axis, tl, tr = th
    sa, ca = math.sin(axis), math.cos(axis)
    # each ray's direction in the U's frame (x across, y along axis-down)
    x, y = DIRS[:, 0] * ca - DIRS[:, 1] * sa, DIRS[:, 0] * sa + DIRS[:, 1] * ca
    omega = np.arctan2(x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        right = R / (x * math.cos(tr) + y * math.sin(tr))
        left = R / (-x * math.cos(tl) + y * math.sin(tl))
    reach = np.where(omega > 0.5 * np.pi - tr, right, np.where(omega < -(0.5 * np.pi - tl), left, R))
    ok = np.isfinite(reach) & (reach > 0) & (reach * y > -1.6 * R) & (reach < 2.4 * R)
    rays = np.flatnonzero(ok)
    if len(rays) == 0:
        return np.zeros((0, 2))
    offsets = np.arange(-band, band + 0.01, 0.5)
    rho = reach[rays][:, None] + offsets[None, :]
    d = DIRS[rays]
    pts = np.array([cu, cv])[None, None, :] + rho[:, :, None] * d[:, None, :]
    gx, gy = g.fine(pts)
    a = np.abs(gx * d[:, None, 0] + gy * d[:, None, 1])
    j = np.clip(np.argmax(a[:, 1:-1], axis=1) + 1, 1, len(offsets) - 2)
    row = np.arange(len(rays))
    keep = (a[row, j] >= a[row, j - 1]) & (a[row, j] >= a[row, j + 1]) & (a[row, j] >= s.min_grad_dn)
    r = reach[rays] + offsets[j] + peak_offsets(a, row, j) * 0.5
    return (np.array([cu, cv])[None, :] + r[:, None] * d)[keep]


def parallels(g: Gradients, th: NDArray[np.float64], s: ParlourCandidateSettings) -> list[float]:
    """Offsets (px, out positive) of the outlines parallel to the fitted U on its arc: peaks of the
    mean |∂I/∂n| over the arc's normals 2..reach px in or out, at least `outward_fraction` of the
    fitted outline's own."""
    cu, cv, R, axis, tl, tr = th
    omega = np.linspace(-(0.5 * np.pi - tl) + 0.2, 0.5 * np.pi - tr - 0.2, 25)
    down = np.array([math.sin(axis), math.cos(axis)])
    perp = np.array([down[1], -down[0]])
    n = np.cos(omega)[:, None] * down + np.sin(omega)[:, None] * perp
    reach = min(s.outward_reach_px, 0.5 * R)
    offsets = np.arange(-reach - 1.0, s.outward_reach_px + 1.01, 0.5)
    pts = np.array([cu, cv])[None, None, :] + (R + offsets)[None, :, None] * n[:, None, :]
    gx, gy = g.fine(pts)
    profile = np.abs(gx * n[:, None, 0] + gy * n[:, None, 1]).mean(axis=0)
    i0 = int(np.argmin(np.abs(offsets)))
    base = float(profile[max(0, i0 - 2):i0 + 3].max())
    return [float(offsets[i]) for i in range(1, len(offsets) - 1)
            if abs(offsets[i]) >= 2.0 and profile[i] >= profile[i - 1] and profile[i] >= profile[i + 1]
            and profile[i] >= s.outward_fraction * base]


def side_offsets(g: Gradients, th: NDArray[np.float64], s: ParlourCandidateSettings) -> tuple[float, float]:
    """(left, right): how far (px) the outermost parallel outline lies out of the fitted U on each
    half of its arc (0: none), each half on its own — the dark rim may be wide on the side turned
    from the lamp and none on the other, so the outline is one edge out on one side only."""
    cu, cv, R, axis, tl, tr = th
    down = np.array([math.sin(axis), math.cos(axis)])
    perp = np.array([down[1], -down[0]])
    offsets = np.arange(-1.0, s.outward_reach_px + 1.01, 0.5)
    out = []
    for omega in (np.linspace(-(0.5 * np.pi - tl) + 0.1, -0.15, 13), np.linspace(0.15, 0.5 * np.pi - tr - 0.1, 13)):
        n = np.cos(omega)[:, None] * down + np.sin(omega)[:, None] * perp
        pts = np.array([cu, cv])[None, None, :] + (R + offsets)[None, :, None] * n[:, None, :]
        gx, gy = g.fine(pts)
        profile = np.abs(gx * n[:, None, 0] + gy * n[:, None, 1]).mean(axis=0)
        base = float(profile[:5].max())
        peaks = [float(offsets[i]) for i in range(1, len(offsets) - 1)
                 if offsets[i] >= 2.0 and profile[i] >= profile[i - 1] and profile[i] >= profile[i + 1]
                 and profile[i] >= s.outward_fraction * base]
        out.append(max(peaks) if peaks else 0.0)
    return out[0], out[1]
