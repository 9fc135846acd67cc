"""Per-primitive casters on a rectangle of the ray map: (depth, grey level) of every sample ray.

Each kernel takes the rays' undistorted (x, y) as 2-D float32 arrays — contiguous rows of the
ray map, no gathers — and returns `t` (float32, inf where the ray misses; t is the depth Z in mm
since rays are (x, y, 1)) and the 8-bit grey level there. Every value is a per-ray function of
(x, y) and the primitive alone (elementwise numpy arithmetic, no reductions), so a pixel gets the
same result whatever rectangle it is cast in — the whole frame or a primitive's bounds.

- Cylinder (teats, cups, the marker, pipes): every dot product reduced to per-ray scalars in the
  frame (e1, e2, axis) of the cylinder; the near root of the side's quadratic in the stable form
  C/(b + √q); lit by the directional light from the teat's centre (it spans < 2° of the lamp's and
  the eye's directions). Also returns which rays hit the tip face (for the hole's supersampling).
  The per-ray terms that depend on the axis alone (`AxisRays`) can be handed in: the renderer keeps
  them for a cylinder that moves without turning (a swaying cow's teat).
- Box (chassis, plates, clutter): each face turned to the camera by its plane and its two local
  coordinates, one grey level per face.
- Quad (checkerboard, walls): the plane, surface (u, v) and the texture with its pixel footprint.
- GlintPatch: the bright sector of the ring round a tip's hole, on the tip face's plane.
- Anything else, or a box or quad reaching behind the camera: the primitive's own `hit` with the
  exact per-pixel point light (shading.shade).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.sim.render.primitives import Box, Cylinder, GlintPatch, Quad, perpendicular_basis
from drivers.sim.render.shading import Lighting, light_and_half, power, shade, shade_scalar

F32 = np.float32
INF = F32(np.inf)
FACE_TOLERANCE_MM = 1e-4  # box faces meet without a crack of rounding between them

Cast = tuple[NDArray[np.float32], NDArray[np.uint8]]


def _lin(x: NDArray, y: NDArray, v: NDArray) -> NDArray:
    """v·(x, y, 1) per ray, float32."""
    out = x * F32(v[0])
    out += y * F32(v[1])
    out += F32(v[2])
    return out


class TipFace(NamedTuple):
    """Where a holed cylinder's cast shows its tip face, each ray's squared distance from the hole's
    centre there (mm²), and the face's and the hole's shades (for holes.supersample)."""

    on_cap: NDArray[np.bool_]
    rho2: NDArray[np.float32]
    cap_level: float
    hole_level: float


class AxisRays(NamedTuple):
    """Per ray, what depends on a cylinder's axis only: d·e1, d·e2, d·a and |d_perp|² = (d·e1)² + (d·e2)²
    (the same for the cylinder wherever it moves without turning — a swaying cow's teat)."""

    p1: NDArray[np.float32]
    p2: NDArray[np.float32]
    dd: NDArray[np.float32]
    A: NDArray[np.float32]


def axis_rays(axis: NDArray, x: NDArray, y: NDArray) -> AxisRays:
    e1, e2 = perpendicular_basis(axis)
    p1, p2 = _lin(x, y, e1), _lin(x, y, e2)
    A = p1 * p1
    A += p2 * p2
    return AxisRays(p1, p2, _lin(x, y, axis), A)


def cylinder(prim: Cylinder, x: NDArray, y: NDArray, centre: NDArray, lighting: Lighting, light: NDArray,
             rays: AxisRays | None = None) -> tuple[NDArray[np.float32], NDArray[np.uint8], TipFace | None]:
    """(t, grey, the tip face if it has a hole and is seen) of a capped cylinder (the far end is open);
    `rays`: axis_rays(prim.axis, x, y) if already at hand (they are only read)."""
    a, p0, r = prim.axis, prim.base, float(prim.radius_mm)
    e1, e2 = perpendicular_basis(a)
    w = -p0
    w1, w2, wa = float(w @ e1), float(w @ e2), float(w @ a)
    C = w1 * w1 + w2 * w2 - r * r
    half_length = 0.5 * float(prim.length_mm)
    p1, p2, dd, A = rays if rays is not None else axis_rays(a, x, y)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        b = p1 * F32(-w1)
        b -= p2 * F32(w2)                                         # b = −(d_perp·w_perp)
        q = b * b
        q -= A * F32(C)
        np.sqrt(q, out=q)                                         # NaN where the ray misses the side
        q += b
        t_side = np.divide(F32(C), q, out=q)                      # the near root of A t² − 2b t + C
        s = t_side * dd                                           # along the axis, from mid-length
        s += F32(wa - half_length)
        np.abs(s, out=s)
        side = (t_side > 0) & (s <= F32(half_length))
        t = np.where(side, t_side, INF)
        # the capped end faces −axis: seen from the front only (wa < 0), by rays with d·a > 0
        use_cap = rho2 = None
        if wa < 0.0:
            tc = np.divide(F32(-wa), dd)
            q1 = tc * p1
            q1 += F32(w1)
            q2 = tc * p2
            q2 += F32(w2)
            rho2 = np.multiply(q1, q1, out=q1)
            rho2 += np.multiply(q2, q2, out=q2)
            use_cap = (tc > 0) & (rho2 <= F32(r * r)) & (tc < t)
            np.copyto(t, tc, where=use_cap)
        # side normal n = ((t p1 + w1) e1 + (t p2 + w2) e2) / r: n·l and n·h from two per-ray scalars;
        # grey = 255·albedo·(ambient + diffuse·max(n·l, 0)) + specular·albedo·max(n·h, 0)^shininess,
        # the constant factors folded into the coefficients
        l_dir, h_dir = light_and_half(centre, light)
        n1 = t_side * p1
        n1 += F32(w1)
        n2 = t_side * p2
        n2 += F32(w2)
        k = 255.0 * prim.albedo * lighting.diffuse / r
        value = n1 * F32(k * (e1 @ l_dir))
        value += n2 * F32(k * (e2 @ l_dir))
        np.maximum(value, 0, out=value)
        value += F32(255.0 * prim.albedo * lighting.ambient)
        specular = float(getattr(prim, "specular", 0.0))
        if specular > 0.0:
            g = (specular * prim.albedo) ** (1.0 / prim.shininess) / r
            nh = np.multiply(n1, F32(g * (e1 @ h_dir)), out=n1)
            nh += np.multiply(n2, F32(g * (e2 @ h_dir)), out=n2)
            np.maximum(nh, 0, out=nh)
            value += power(nh, prim.shininess)
        np.minimum(value, 255, out=value)
        grey = value.astype(np.uint8)                             # garbage where t is inf: never drawn
    if use_cap is None or not np.any(use_cap):
        return t, grey, None
    cap_albedo = prim.albedo if prim.cap_albedo is None else prim.cap_albedo
    levels = shade_scalar(np.full(2, -a @ l_dir), np.full(2, -a @ h_dir), np.array([cap_albedo, prim.hole_albedo]),
                          prim, lighting)
    holed = prim.hole_radius_mm > 0.0
    # a holed face is rounded like the supersampled rim pixels it surrounds (holes.py)
    face = np.clip(np.round(levels) if holed else levels, 0, 255).astype(np.uint8)
    np.copyto(grey, face[0], where=use_cap)
    if not holed:
        return t, grey, None
    np.copyto(grey, face[1], where=use_cap & (rho2 < F32(prim.hole_radius_mm ** 2)))
    return t, grey, TipFace(use_cap, rho2, float(levels[0]), float(levels[1]))


def box_face(corners: NDArray, normal: NDArray, box: Box, axes: tuple[int, int], x: NDArray, y: NDArray
             ) -> NDArray[np.float32]:
    """t of one face of `box` (inf off the face): its plane, and both local coordinates within the half sizes."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = np.divide(F32(corners[0] @ normal), _lin(x, y, normal))
        inside = t > 0
        for k in axes:
            e = box.R[:, k]
            local = _lin(x, y, e)
            local *= t
            local -= F32(box.centre @ e)
            np.abs(local, out=local)
            inside &= local <= F32(box.half_mm[k] + FACE_TOLERANCE_MM)
    t[~inside] = INF
    return t


def face_grey(corners: NDArray, normal: NDArray, box: Box, lighting: Lighting, light: NDArray) -> np.uint8:
    """One grey level per face: the directional light from the face's centre."""
    l_dir, h_dir = light_and_half(corners.mean(axis=0), light)
    level = shade_scalar(np.array([normal @ l_dir]), np.array([normal @ h_dir]), np.array([box.albedo]), box,
                         lighting)[0]
    return np.uint8(np.clip(level, 0, 255))


def quad(prim: Quad, x: NDArray, y: NDArray, lighting: Lighting, light: NDArray) -> Cast:
    """A flat (textured) rectangle: plane depth and surface (u, v) in a few multiply-adds per ray."""
    n = np.cross(prim.e_u, prim.e_v)
    dn = _lin(x, y, n)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = np.divide(F32(prim.origin @ n), dn)
        u = _lin(x, y, prim.e_u)
        u *= t
        u -= F32(prim.origin @ prim.e_u)
        v = _lin(x, y, prim.e_v)
        v *= t
        v -= F32(prim.origin @ prim.e_v)
        ea, eb, fa, fb = prim.extent_mm
        inside = (t > 0) & (u >= F32(ea)) & (u <= F32(eb)) & (v >= F32(fa)) & (v <= F32(fb))
    t[~inside] = INF
    grey = np.zeros(t.shape, np.uint8)
    if not np.any(inside):
        return t, grey
    corners = prim.corners()
    centre = corners.mean(axis=0)
    normal = n if float(centre @ n) < 0.0 else -n  # the side facing the camera
    l_dir, h_dir = light_and_half(centre, light)
    if prim.texture is None:
        albedo = np.full(1, prim.albedo)
    else:
        xi, yi, ti = x[inside], y[inside], t[inside]
        d2 = xi * xi + yi * yi + F32(1.0)
        footprint = ti * d2 / (F32(prim.focal_px) * np.maximum(np.abs(dn[inside]), F32(0.05) * np.sqrt(d2)))
        albedo = prim.texture(u[inside], v[inside], footprint)
    level = shade_scalar(np.full(len(albedo), normal @ l_dir), np.full(len(albedo), normal @ h_dir), albedo, prim,
                         lighting)
    grey[inside] = np.clip(level, 0, 255).astype(np.uint8)
    return t, grey


def glint(prim: GlintPatch, x: NDArray, y: NDArray) -> Cast:
    """A glint: the sector of the ring on the tip face's plane, emitting 250 (it has no albedo, so
    that is all `shade` gives it). float64 — it is a few dozen pixels."""
    x, y = x.astype(np.float64), y.astype(np.float64)
    a, tip = prim.axis, prim.tip
    e1, e2 = perpendicular_basis(a)
    dd = x * a[0] + y * a[1] + a[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dd > 1e-12, float(tip @ a) / dd, np.inf)
        q1 = t * (x * e1[0] + y * e1[1] + e1[2]) - float(tip @ e1)
        q2 = t * (x * e2[0] + y * e2[1] + e2[2]) - float(tip @ e2)
        rho = np.hypot(q1, q2)
        dpsi = np.abs(np.mod(np.arctan2(q2, q1) - prim.angle_rad + np.pi, 2.0 * np.pi) - np.pi)
        r = prim.hole_radius_mm
        inside = np.isfinite(t) & (t > 0) & (rho > 0.55 * r) & (rho < 1.6 * r) & (dpsi < prim.half_width_rad)
    return np.where(inside, t, np.inf).astype(np.float32), np.where(inside, 250, 0).astype(np.uint8)


def generic(prim: Any, d: NDArray[np.float64], lighting: Lighting, light: NDArray
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(t, shade) float64 of rays d (N, 3) by the primitive's own `hit` and the exact point light;
    shade is 0 where the ray misses."""
    t, normal, albedo, emission = prim.hit(d)
    value = np.zeros(len(d))
    hit = np.isfinite(t)
    if np.any(hit):
        value[hit] = shade(d[hit], t[hit], normal[hit], albedo[hit], emission[hit], prim, lighting, light)
    return t, value


def generic_grid(prim: Any, x: NDArray, y: NDArray, lighting: Lighting, light: NDArray) -> Cast:
    shape = x.shape
    d = np.empty((x.size, 3))
    d[:, 0], d[:, 1], d[:, 2] = x.ravel(), y.ravel(), 1.0
    t, value = generic(prim, d, lighting, light)
    return t.astype(np.float32).reshape(shape), np.clip(value, 0, 255).astype(np.uint8).reshape(shape)
