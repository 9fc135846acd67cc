"""Shapes of the parlour scene (a cow's teats, udder, legs, tail; drivers/sim/parlour_cow.py builds
them): skin-textured round cones and ellipsoids, each cast by its own float32 kernel.

- `RoundCone`: the convex hull of two spheres (c1, r1) and (c2 = c1 + L·axis, r2) — a tapered
  teat with a rounded end, a leg's segment, the tail. The lateral surface is the cone tangent to
  both spheres (half-angle β, sin β = (r2 − r1)/L); its radius at axial s (from c1) is
  r1/cos β + s·tan β, between s = −r1 sin β and L − r2 sin β. `cap_top` False leaves the top
  open (a teat's root is inside the udder). The lowest point of a teat whose tilt from vertical is
  below 90° − β is c1 − r1·z: on the exposed part of the end sphere (its normal is −z).
- `Ellipsoid`: centre, rotation R (columns: its axes), semi-axes — the udder's quarters and body,
  the belly, hooves, the tail's switch.

Both carry their own lamp (`light`, transformed with the shape into the camera frame; the parlour's
lamps are not the lab's, so the lab's cached background is untouched) and a `SkinTexture` evaluated
in the shape's own frame (c1/centre, e1, axis). Kernels follow drivers/sim/render/kernels.py: rays
(x, y, 1) as float32 planes, per-ray elementwise arithmetic only (the fast path draws the
reference's bits), depth t = Z in mm (inf where missed), grey = 255·albedo·(ambient + diffuse·n·l)
+ specular·albedo·(n·h)^shininess with n·l from the exact lamp position per pixel and h from the
shape's centre. Shading and texture are computed on the rays that hit only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from drivers.sim.render.kernels import AxisRays, axis_rays
from drivers.sim.render.primitives import perpendicular_basis
from drivers.sim.render.shading import power
from drivers.sim.render.skin import SkinTexture

F32 = np.float32
INF = F32(np.inf)


def _xf_point(T: NDArray, p: NDArray) -> NDArray:
    return T[:3, :3] @ p + T[:3, 3]


def _unit(v: NDArray) -> NDArray:
    return v / np.linalg.norm(v)


def _lin(x: NDArray, y: NDArray, v: NDArray) -> NDArray:
    out = x * F32(v[0])
    out += y * F32(v[1])
    out += F32(v[2])
    return out


@dataclass(frozen=True)
class Skin:
    """How a parlour shape is lit (equal by value: an unchanged shape is recognised between frames)."""

    ambient: float = 0.25
    diffuse: float = 0.75
    specular: float = 0.0
    shininess: float = 10.0


def _shade(q: tuple[NDArray, NDArray, NDArray], n: tuple[NDArray, NDArray, NDArray], light_local: NDArray,
           half_local: NDArray, uv: tuple[NDArray, NDArray, NDArray], skin: Skin, texture: SkinTexture
           ) -> NDArray[np.uint8]:
    """Grey levels at hit points q (local frame, mm) with unit normals n (local frame)."""
    lx = F32(light_local[0]) - q[0]
    ly = F32(light_local[1]) - q[1]
    lz = F32(light_local[2]) - q[2]
    norm = lx * lx
    norm += ly * ly
    norm += lz * lz
    np.sqrt(norm, out=norm)
    nl = n[0] * lx
    nl += n[1] * ly
    nl += n[2] * lz
    nl /= norm
    np.maximum(nl, 0, out=nl)
    albedo = texture(*uv)
    value = nl * F32(skin.diffuse)
    value += F32(skin.ambient)
    value *= albedo
    value *= F32(255.0)
    if skin.specular > 0.0:
        nh = n[0] * F32(half_local[0])
        nh += n[1] * F32(half_local[1])
        nh += n[2] * F32(half_local[2])
        np.maximum(nh, 0, out=nh)
        glow = power(nh, skin.shininess)
        glow *= albedo
        glow *= F32(skin.specular)
        value += glow
    np.clip(value, 0, 255, out=value)
    return value.astype(np.uint8)


def _half(centre: NDArray, light: NDArray) -> NDArray:
    """Blinn's half vector at `centre` (camera at the origin), camera frame."""
    return _unit(_unit(light - centre) + _unit(-centre))


@dataclass(frozen=True, eq=False)
class RoundCone:
    """See the module docstring. `e1` (⟂ axis) fixes the texture's frame on the surface."""

    c1: NDArray[np.float64]
    axis: NDArray[np.float64]
    e1: NDArray[np.float64]
    length_mm: float
    r1_mm: float
    r2_mm: float
    light: NDArray[np.float64]
    skin: Skin
    texture: SkinTexture
    cap_top: bool = True
    coarse: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        if not (self.length_mm > abs(self.r2_mm - self.r1_mm) and self.r1_mm > 0 and self.r2_mm > 0):
            raise ValueError(f"{self.name}: a round cone needs radii > 0 and length > |r2 − r1|")

    def transformed(self, T: NDArray[np.float64]) -> RoundCone:
        R = T[:3, :3]
        return replace(self, c1=_xf_point(T, self.c1), axis=R @ self.axis, e1=R @ self.e1,
                       light=_xf_point(T, self.light))

    def corners(self) -> NDArray[np.float64]:
        a, e1 = self.axis, self.e1
        e2 = np.cross(a, e1)
        r = max(self.r1_mm, self.r2_mm)
        lo, hi = -self.r1_mm, self.length_mm + (self.r2_mm if self.cap_top else 0.0)
        ends = np.array([self.c1 + lo * a, self.c1 + hi * a])
        ring = r * np.array([u * e1 + v * e2 for u in (-1.0, 1.0) for v in (-1.0, 1.0)])
        return (ends[:, None, :] + ring[None, :, :]).reshape(8, 3)

    def cast(self, x: NDArray, y: NDArray, rays: AxisRays | None = None) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """(t, grey) of rays (x, y, 1); `rays`: axis_rays(self.axis, x, y) if at hand (read only)."""
        a = self.axis
        ek1, ek2 = perpendicular_basis(a)  # the kernels' frame of the axis (as axis_rays uses)
        p1, p2, dd, A = rays if rays is not None else axis_rays(a, x, y)
        w = -self.c1
        w1, w2, wa = float(w @ ek1), float(w @ ek2), float(w @ a)
        r1, r2, L = float(self.r1_mm), float(self.r2_mm), float(self.length_mm)
        sin_b = (r2 - r1) / L
        cos_b = math.sqrt(1.0 - sin_b * sin_b)
        k0, k1 = r1 / cos_b, sin_b / cos_b
        s_lo, s_hi = -r1 * sin_b, L - r2 * sin_b
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            gp = p1 * F32(w1)
            gp += p2 * F32(w2)                       # d_perp·w_perp
            d2 = dd * dd
            d2 += A                                  # |d|²
            t = self._sphere(gp, dd, d2, wa, w1 * w1 + w2 * w2 + wa * wa - r1 * r1, s_lo, below=True)
            if self.cap_top:
                t2 = self._sphere(gp, dd, d2, wa - L, w1 * w1 + w2 * w2 + (wa - L) ** 2 - r2 * r2, s_hi - L,
                                  below=False)
                np.minimum(t, t2, out=t)
            # the lateral cone: ρ² = (K + k1·dd·t)² with K = k0 + k1·wa
            K = k0 + k1 * wa
            kd = dd * F32(k1)
            Ac = A - kd * kd
            Bh = gp - kd * F32(K)
            Cc = F32(w1 * w1 + w2 * w2 - K * K)
            disc = Bh * Bh
            disc -= Ac * Cc
            np.sqrt(disc, out=disc)                  # NaN where the ray misses the cone
            qq = np.copysign(disc, Bh)
            qq += Bh
            qq = -qq
            for root in (qq / Ac, Cc / qq):
                s = root * dd
                s += F32(wa)
                ok = (root > 0) & (s >= F32(s_lo)) & (s <= F32(s_hi)) & (root < t)
                np.copyto(t, root, where=ok)
        grey = np.zeros(t.shape, np.uint8)
        hit = np.flatnonzero(np.isfinite(t))
        if len(hit) == 0:
            return t, grey
        th = t.ravel()[hit]
        q1 = th * p1.ravel()[hit]
        q1 += F32(w1)
        q2 = th * p2.ravel()[hit]
        q2 += F32(w2)
        qa = th * dd.ravel()[hit]
        qa += F32(wa)
        # normals by the piece the hit lies on (the hull is convex: its axial place says which)
        rho = q1 * q1
        rho += q2 * q2
        np.sqrt(rho, out=rho)
        np.maximum(rho, F32(1e-6), out=rho)
        scale = F32(cos_b) / rho
        n1, n2 = q1 * scale, q2 * scale
        na = np.full(th.shape, F32(-sin_b))
        low = qa < F32(s_lo)
        np.copyto(n1, q1 * F32(1.0 / r1), where=low)
        np.copyto(n2, q2 * F32(1.0 / r1), where=low)
        np.copyto(na, qa * F32(1.0 / r1), where=low)
        if self.cap_top:
            high = qa > F32(s_hi)
            np.copyto(n1, q1 * F32(1.0 / r2), where=high)
            np.copyto(n2, q2 * F32(1.0 / r2), where=high)
            np.copyto(na, (qa - F32(L)) * F32(1.0 / r2), where=high)
        frame = np.stack([ek1, ek2, a])                        # rows: local axes in the camera frame
        light_local = frame @ (self.light - self.c1)
        centre = self.c1 + a * (0.5 * L)
        half_local = frame @ _half(centre, self.light)
        # the texture's frame: the shape's own e1 (the kernels' ek1 depends on the camera)
        c, s = float(self.e1 @ ek1), float(self.e1 @ ek2)
        u1 = q1 * F32(c)
        u1 += q2 * F32(s)
        u2 = q2 * F32(c)
        u2 -= q1 * F32(s)
        grey.ravel()[hit] = _shade((q1, q2, qa), (n1, n2, na), light_local, half_local, (u1, u2, qa), self.skin,
                                   self.texture)
        return t, grey

    @staticmethod
    def _sphere(gp: NDArray, dd: NDArray, d2: NDArray, wa: float, C: float, s_limit: float, *, below: bool
                ) -> NDArray[np.float32]:
        """Near hit of a sphere on the axis (w·a = wa from its centre, C = |w|² − r²), kept only on its
        exposed part (axial place from its centre below / above s_limit)."""
        g = dd * F32(wa)
        g += gp                                     # d·w
        q = g * g
        q -= d2 * F32(C)
        np.sqrt(q, out=q)
        q -= g
        t = np.divide(F32(C), q, out=q)             # the near root, stable (C > 0: the eye is outside)
        s = t * dd
        s += F32(wa)
        ok = (t > 0) & ((s <= F32(s_limit)) if below else (s >= F32(s_limit)))
        return np.where(ok, t, INF)


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """An ellipsoid: centre, R (columns = its axes), semi-axes (3,) mm; textured in its own frame."""

    centre: NDArray[np.float64]
    R: NDArray[np.float64]
    semi_mm: NDArray[np.float64]
    light: NDArray[np.float64]
    skin: Skin
    texture: SkinTexture
    coarse: bool = False
    name: str = ""

    @property
    def axis(self) -> NDArray[np.float64]:
        return self.R[:, 2]

    def transformed(self, T: NDArray[np.float64]) -> Ellipsoid:
        return replace(self, centre=_xf_point(T, self.centre), R=T[:3, :3] @ self.R, light=_xf_point(T, self.light))

    def corners(self) -> NDArray[np.float64]:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return self.centre + (signs * self.semi_mm) @ self.R.T

    def cast(self, x: NDArray, y: NDArray, rays: AxisRays | None = None) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        s = np.asarray(self.semi_mm, float)
        R = self.R
        o = -(R.T @ self.centre) / s                      # the eye in the unit sphere's coordinates
        C = float(o @ o) - 1.0
        d = [_lin(x, y, R[:, k] / s[k]) for k in range(3)]  # each ray in the unit sphere's coordinates
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            b = d[0] * F32(o[0])
            b += d[1] * F32(o[1])
            b += d[2] * F32(o[2])
            a2 = d[0] * d[0]
            a2 += d[1] * d[1]
            a2 += d[2] * d[2]
            q = b * b
            q -= a2 * F32(C)
            np.sqrt(q, out=q)
            q -= b
            t = np.divide(F32(C), q, out=q)
            t[~(t > 0)] = INF                              # NaN (missed) or behind
        grey = np.zeros(t.shape, np.uint8)
        hit = np.flatnonzero(np.isfinite(t))
        if len(hit) == 0 or C <= 0.0:
            return (t if C > 0.0 else np.full(t.shape, INF)), grey
        th = t.ravel()[hit]
        unit = [F32(o[k]) + th * d[k].ravel()[hit] for k in range(3)]   # on the unit sphere
        q_mm = tuple(unit[k] * F32(s[k]) for k in range(3))
        n = [unit[k] * F32(1.0 / s[k]) for k in range(3)]
        norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        n = tuple(v / norm for v in n)
        light_local = R.T @ (self.light - self.centre)
        half_local = R.T @ _half(self.centre, self.light)
        grey.ravel()[hit] = _shade(q_mm, n, light_local, half_local, q_mm, self.skin, self.texture)
        return t, grey
