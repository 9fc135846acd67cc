"""The tip's dark hole, supersampled 4×4 per pixel: its disc's centroid sits on the true projection
of the tip to a few hundredths of a pixel (tests/drivers/sim/test_render.py).

A tip-face pixel shows the mean of its 16 sub-rays' shades (cap or hole), rounded. Only pixels on
the hole's rim need the sub-rays: one whose centre ray meets the face plane farther than `margin`
from the rim has all 16 sub-rays on the same side, so its mean is the plain cap or hole shade,
which the cylinder's own cast already gives it (rounded the same way, kernels.cylinder). The margin
bounds how far a sub-ray's hit can be from its pixel centre's: sub-rays are within 0.375 px of the
centre in u and v, bilinear in the pixel-centre ray map (as rays.rays_at), so their rays are within
0.375·(|∂d/∂u| + |∂d/∂v|) ≤ 0.75·`max_step` of the centre ray (at the image's border the
neighbours are clamped, as rays_at clamps the position), and a ray change Δd moves the hit on
a plane with normal a by t·(Δd − d (a·Δd)/(a·d)) (to first order), at most t·|Δd|·|d|/|d·a|
(the norm of that oblique projection). Whatever is nearer than the face is left
to the depth test when the cylinder's patch is composited.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.sim.render.primitives import Cylinder, perpendicular_basis

SUPERSAMPLE = 4
OFFSETS = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5  # −0.375 … 0.375 px
RHO_SLACK_MM = 0.01  # the cast's float32 distance from the hole's centre is good to ~1e-4 mm


def _weights() -> NDArray[np.float64]:
    """(16, 9): sub-ray s of a pixel is bilinear in the pixel's 3×3 neighbourhood (row-major), between
    neighbours k and k + 1 (k = 0: left of / above the pixel, 1: the pixel) at fraction f in u and v."""
    k = (OFFSETS > 0).astype(int)
    f = np.where(OFFSETS < 0, OFFSETS + 1.0, OFFSETS)
    weights = np.zeros((SUPERSAMPLE, SUPERSAMPLE, 3, 3))
    for i in range(SUPERSAMPLE):
        for j in range(SUPERSAMPLE):
            for di, wv in ((0, 1.0 - f[i]), (1, f[i])):
                for dj, wu in ((0, 1.0 - f[j]), (1, f[j])):
                    weights[i, j, k[i] + di, k[j] + dj] = wv * wu
    return weights.reshape(SUPERSAMPLE * SUPERSAMPLE, 9)


_WEIGHTS_T = np.ascontiguousarray(_weights().T)  # (9, 16)
_WEIGHTS_2 = np.kron(np.eye(2), _WEIGHTS_T)        # (18, 32): (x9, y9) → (x, y) of the 16 sub-rays


class Hole(NamedTuple):
    """A holed cylinder's patch to finish: `grey` (its pixel (0, 0) is image pixel `origin` = (v, u)),
    where the patch shows the tip face (`on_cap`), the squared distance of each pixel centre's hit from
    the hole's centre (`rho2`, mm²), and the face's and the hole's shades."""

    prim: Cylinder
    origin: tuple[int, int]
    grey: NDArray[np.uint8]
    on_cap: NDArray[np.bool_]
    rho2: NDArray[np.float32]
    cap_level: float
    hole_level: float


def supersample(holes: list[Hole], x_map: NDArray[np.float32], y_map: NDArray[np.float32], max_step: float) -> None:
    """Re-shade the rim pixels of every hole in its `grey` as the mean of its pixels' 4×4 sub-rays
    (all the holes' sub-rays cast together)."""
    jobs = []
    for hole in holes:
        rim = _rim(hole, max_step)
        if rim is not None:
            jobs.append((hole, *rim))
    if not jobs:
        return
    h, w = x_map.shape
    v = np.concatenate([hole.origin[0] + vv for hole, vv, _ in jobs])
    u = np.concatenate([hole.origin[1] + uu for hole, _, uu in jobs])
    job = np.repeat(np.arange(len(jobs)), [len(vv) for _, vv, _ in jobs])
    counts = _hole_counts([hole.prim for hole, _, _ in jobs], job, x_map, y_map, v, u,
                          interior=bool(v.min() >= 1 and u.min() >= 1 and v.max() <= h - 2 and u.max() <= w - 2))
    n = SUPERSAMPLE * SUPERSAMPLE
    k = np.arange(n + 1)
    start = 0
    for hole, vv, uu in jobs:
        levels = np.clip(np.round(((n - k) * hole.cap_level + k * hole.hole_level) / n), 0, 255).astype(np.uint8)
        hole.grey[vv, uu] = levels[counts[start:start + len(vv)]]
        start += len(vv)


def _rim(hole: Hole, max_step: float) -> tuple[NDArray, NDArray] | None:
    """Patch rows and columns of the pixels within `margin` of the hole's rim on the tip face."""
    base, a = hole.prim.base, hole.prim.axis
    if base[2] <= 1.0 or float(a @ base) <= 0.0:
        return None  # behind the camera, or the tip face turned away from it
    bx, by, bz = (float(c) for c in base)
    d_norm = math.sqrt((bx / bz) ** 2 + (by / bz) ** 2 + 1.0)
    reach = 0.75 * max_step * bz * d_norm / abs(float(a @ base) / bz)
    margin = 1.1 * reach + RHO_SLACK_MM  # 10 %: the depth varies a little over the rim
    r = hole.prim.hole_radius_mm
    inner, outer = max(r - margin, 0.0) ** 2, (r + margin) ** 2
    rim = hole.on_cap & (hole.rho2 >= np.float32(inner)) & (hole.rho2 <= np.float32(outer))  # NaN: False
    index = np.flatnonzero(rim)
    if len(index) == 0:
        return None
    return np.divmod(index, rim.shape[1])


def _hole_counts(prims: list[Cylinder], job: NDArray, x_map: NDArray[np.float32], y_map: NDArray[np.float32],
                 v: NDArray, u: NDArray, *, interior: bool) -> NDArray:
    """(N,) how many of pixel (v, u)'s 4×4 sub-rays meet the tip-face plane of prims[job] inside its
    hole (`interior`: no pixel is on the image's border)."""
    h, w = x_map.shape
    if interior:
        flat = (v * w + u)[:, None] + (np.arange(-1, 2)[:, None] * w + np.arange(-1, 2)[None, :]).ravel()
    else:  # at the image's border, the neighbourhood is clamped
        rows = np.clip(v[:, None] + np.arange(-1, 2), 0, h - 1)
        cols = np.clip(u[:, None] + np.arange(-1, 2), 0, w - 1)
        flat = (rows[:, :, None] * w + cols[:, None, :]).reshape(len(v), 9)  # the 3×3 neighbourhoods
    neighbours = np.concatenate([np.take(x_map, flat), np.take(y_map, flat)], axis=1).astype(np.float64)
    sub = neighbours @ _WEIGHTS_2                                            # (N, 32): x then y of 16
    x, y = sub[:, :SUPERSAMPLE ** 2], sub[:, SUPERSAMPLE ** 2:]
    # per job: the face's frame (e1, e2, a) and base·a, base·e1, base·e2, hole radius²; each sub-ray
    # d = (x, y, 1) meets the plane at in-plane coordinates q_e = (base·a) (d·e)/(d·a) − base·e
    frames = np.array([np.stack([*perpendicular_basis(p.axis), p.axis]) for p in prims])  # (J, 3, 3)
    consts = np.array([[p.base @ p.axis, p.base @ f[0], p.base @ f[1], p.hole_radius_mm ** 2]
                       for p, f in zip(prims, frames)])
    F, K = frames[job], consts[job]                                          # per pixel
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = K[:, 0:1] / (x * F[:, 2, 0:1] + y * F[:, 2, 1:2] + F[:, 2, 2:3])
    q1 = (x * F[:, 0, 0:1] + y * F[:, 0, 1:2] + F[:, 0, 2:3]) * scale - K[:, 1:2]
    q2 = (x * F[:, 1, 0:1] + y * F[:, 1, 1:2] + F[:, 1, 2:3]) * scale - K[:, 2:3]
    q1 *= q1
    q2 *= q2
    q1 += q2
    return (q1 < K[:, 3:4]).sum(axis=1)
