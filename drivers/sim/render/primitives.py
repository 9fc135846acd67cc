"""Shapes the renderer casts rays at: capped cylinders (teats, cups, pipes), boxes, textured quads.

`coarse` cylinders are cast at every second pixel (2×2 blocks at even pixel coordinates): cups,
rods and hoses are big, near and never measured, and this quarters their cost. (Boxes — the
effector's chassis, plates — are flat-shaded and cast at every pixel whatever `coarse` says.)

Each primitive is defined in some frame (the robot frame, as the world describes it) and
`transformed(T_cam_frame)` re-expresses it in a camera's optical frame, where rays start at the
origin with direction d = (x, y, 1) — so a hit's ray parameter t is its depth Z (mm).

`hit(d)` → (t (N,) with inf where missed, normal (N, 3) facing the camera, albedo (N,) 0..1,
emission (N,) ≥ 0 added after shading, e.g. a glint). `corners()` are points bounding the shape,
projected to find the pixels worth casting.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

Hit = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
Texture = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def _xf_point(T: NDArray, p: NDArray) -> NDArray:
    return T[:3, :3] @ p + T[:3, 3]


def _xf_dir(T: NDArray, v: NDArray) -> NDArray:
    return T[:3, :3] @ v


def _cross(a: NDArray, b: NDArray) -> NDArray:
    """a × b of two 3-vectors (np.cross's arithmetic, without its per-call overhead)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def perpendicular_basis(a: NDArray) -> tuple[NDArray, NDArray]:
    """Unit e1, e2 with (e1, e2, a) right-handed and orthonormal for a unit axis a."""
    helper = (1.0, 0.0, 0.0) if abs(a[0]) < 0.9 else (0.0, 1.0, 0.0)
    e1 = _cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, _cross(a, e1)


_perpendicular_basis = perpendicular_basis


@dataclass(frozen=True, eq=False)
class Cylinder:
    """A cylinder from `base` (its capped end) along unit `axis` for `length_mm`, radius `radius_mm`.

    The cap at `base` is drawn (a teat's tip face, a cup's bottom); the far end is open (it joins
    the plate, the udder or the effector). A dark hole of `hole_radius_mm` at the cap's centre
    (a glint on its rim is a separate `GlintPatch`, drawn per frame).
    """

    base: NDArray[np.float64]
    axis: NDArray[np.float64]
    length_mm: float
    radius_mm: float
    albedo: float = 0.75
    cap_albedo: float | None = None
    hole_radius_mm: float = 0.0
    hole_albedo: float = 0.04
    specular: float = 60.0
    shininess: float = 12.0
    coarse: bool = False
    name: str = ""

    def transformed(self, T: NDArray[np.float64]) -> Cylinder:
        return replace(self, base=_xf_point(T, self.base), axis=_xf_dir(T, self.axis))

    def corners(self) -> NDArray[np.float64]:
        e1, e2 = _perpendicular_basis(self.axis)
        r = self.radius_mm
        ring = np.array([s1 * r * e1 + s2 * r * e2 for s1 in (-1, 1) for s2 in (-1, 1)])
        return np.vstack([self.base + ring, self.base + self.axis * self.length_mm + ring])

    def hit(self, d: NDArray[np.float64]) -> Hit:
        p0, a, r = self.base, self.axis, self.radius_mm
        n = len(d)
        dd = d @ a
        wa = -float(p0 @ a)
        d_perp = d - dd[:, None] * a
        w_perp = -p0 - wa * a
        A = np.einsum("ij,ij->i", d_perp, d_perp)
        B = 2.0 * (d_perp @ w_perp)
        C = float(w_perp @ w_perp) - r * r
        disc = B * B - 4.0 * A * C
        ok = (disc >= 0.0) & (A > 1e-18)
        t_side = np.full(n, np.inf)
        root = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t_near = (-B - root) / (2.0 * A)
        s_side = wa + t_near * dd
        side = ok & (t_near > 0.0) & (s_side >= 0.0) & (s_side <= self.length_mm)
        t_side[side] = t_near[side]
        t_cap = np.full(n, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.where(dd > 1e-12, -wa / dd, np.inf)
        q = tc[:, None] * d - p0
        q_r2 = np.einsum("ij,ij->i", q, q)
        cap = np.isfinite(tc) & (tc > 0.0) & (q_r2 <= r * r)
        t_cap[cap] = tc[cap]
        use_cap = t_cap < t_side
        t = np.minimum(t_side, t_cap)
        hit = np.isfinite(t)
        normal = np.zeros((n, 3))
        pts = t_side[:, None] * d - p0 - s_side[:, None] * a
        with np.errstate(invalid="ignore"):
            normal[hit & ~use_cap] = (pts / r)[hit & ~use_cap]
        normal[use_cap] = -a
        albedo = np.full(n, self.albedo)
        emission = np.zeros(n)
        if np.any(use_cap):
            albedo[use_cap] = self.albedo if self.cap_albedo is None else self.cap_albedo
            if self.hole_radius_mm > 0.0:
                in_hole = use_cap & (q_r2 < self.hole_radius_mm ** 2)
                albedo[in_hole] = self.hole_albedo
        return t, normal, albedo, emission

    def hit_lit(self, d: NDArray[np.float64], l_dir: NDArray[np.float64], h_dir: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The fast path: (t, n·l, n·h, albedo) for directional light l and half-vector h, with no
        (N, 3) temporaries — every dot product reduced to the three per-ray scalars d·a, d·w, |d|²."""
        p0, a, r = self.base, self.axis, self.radius_mm
        w = -p0
        wa = float(w @ a)
        dd = d @ a
        dw = d @ w
        d2 = np.einsum("ij,ij->i", d, d)
        A = d2 - dd * dd
        B = 2.0 * (dw - dd * wa)
        C = float(w @ w) - wa * wa - r * r
        disc = B * B - 4.0 * A * C
        ok = (disc >= 0.0) & (A > 1e-18)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_near = np.where(ok, (-B - np.sqrt(np.where(ok, disc, 0.0))) / (2.0 * A), np.inf)
            s_side = wa + t_near * dd
            side = ok & (t_near > 0.0) & (s_side >= 0.0) & (s_side <= self.length_mm)
            tc = np.where(dd > 1e-12, -wa / dd, np.inf)
            q2 = tc * tc * d2 + 2.0 * tc * dw + float(w @ w)  # |tc·d − p0|²
        cap = np.isfinite(tc) & (tc > 0.0) & (q2 <= r * r)
        t_side = np.where(side, t_near, np.inf)
        t_cap = np.where(cap, tc, np.inf)
        use_cap = t_cap < t_side
        t = np.minimum(t_side, t_cap)
        # side normal n = (t·d − p0 − s·a)/r, so n·v = (t·(d·v) − p0·v − s·(a·v))/r for v = l, h
        with np.errstate(invalid="ignore"):
            nl = (t_near * (d @ l_dir) - float(p0 @ l_dir) - s_side * float(a @ l_dir)) / r
            nh = (t_near * (d @ h_dir) - float(p0 @ h_dir) - s_side * float(a @ h_dir)) / r
        nl = np.where(use_cap, -float(a @ l_dir), nl)
        nh = np.where(use_cap, -float(a @ h_dir), nh)
        cap_albedo = self.albedo if self.cap_albedo is None else self.cap_albedo
        albedo = np.where(use_cap, cap_albedo, self.albedo)
        if self.hole_radius_mm > 0.0:
            albedo = np.where(use_cap & (q2 < self.hole_radius_mm ** 2), self.hole_albedo, albedo)
        return t, nl, nh, albedo

    def cap_plane_hit(self, d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(t, albedo) of rays on the plane of the capped end (for sampling inside the cap only)."""
        a = self.axis
        with np.errstate(divide="ignore", invalid="ignore"):
            t = float(self.base @ a) / (d @ a)
        q = t[:, None] * d - self.base
        rho2 = np.einsum("ij,ij->i", q, q)
        cap = self.albedo if self.cap_albedo is None else self.cap_albedo
        albedo = np.where(rho2 < self.hole_radius_mm ** 2, self.hole_albedo, cap)
        return t, albedo


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box: centre, rotation R (columns = the box's axes), half sizes (3,) mm."""

    centre: NDArray[np.float64]
    R: NDArray[np.float64]
    half_mm: NDArray[np.float64]
    albedo: float = 0.5
    specular: float = 0.0
    shininess: float = 8.0
    coarse: bool = False
    name: str = ""

    def transformed(self, T: NDArray[np.float64]) -> Box:
        return replace(self, centre=_xf_point(T, self.centre), R=T[:3, :3] @ self.R)

    def corners(self) -> NDArray[np.float64]:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return self.centre + (signs * self.half_mm) @ self.R.T

    def faces(self) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """(corners (4, 3) in order around the face, outward unit normal (3,)) for the six faces."""
        out = []
        for axis in range(3):
            a, b = (axis + 1) % 3, (axis + 2) % 3
            for sign in (-1.0, 1.0):
                normal = self.R[:, axis] * sign
                centre = self.centre + normal * self.half_mm[axis]
                ea, eb = self.R[:, a] * self.half_mm[a], self.R[:, b] * self.half_mm[b]
                out.append((np.array([centre - ea - eb, centre + ea - eb, centre + ea + eb, centre - ea + eb]), normal))
        return out

    def hit(self, d: NDArray[np.float64]) -> Hit:
        n = len(d)
        d_l = d @ self.R
        o_l = -(self.R.T @ self.centre)
        safe = np.where(np.abs(d_l) < 1e-12, 1e-12, d_l)
        t1 = (-self.half_mm - o_l) / safe
        t2 = (self.half_mm - o_l) / safe
        t_low = np.minimum(t1, t2)
        t_high = np.maximum(t1, t2)
        t_min = t_low.max(axis=1)
        t_max = t_high.min(axis=1)
        hit = (t_max >= t_min) & (t_min > 0.0)
        t = np.where(hit, t_min, np.inf)
        face = t_low.argmax(axis=1)
        normal_l = np.zeros((n, 3))
        normal_l[np.arange(n), face] = -np.sign(d_l[np.arange(n), face])
        normal = normal_l @ self.R.T
        return t, normal, np.full(n, self.albedo), np.zeros(n)


@dataclass(frozen=True, eq=False)
class Quad:
    """A flat rectangle: origin, in-plane unit axes e_u, e_v, extents (u0, u1, v0, v1) in mm.

    `texture(u_mm, v_mm, footprint_mm)` → albedo; footprint is the size of a pixel on the surface
    (for anti-aliased patterns such as the checkerboard). Two-sided.
    """

    origin: NDArray[np.float64]
    e_u: NDArray[np.float64]
    e_v: NDArray[np.float64]
    extent_mm: tuple[float, float, float, float]
    texture: Texture | None = None
    albedo: float = 0.5
    specular: float = 0.0
    shininess: float = 8.0
    focal_px: float = 2590.0
    coarse: bool = False
    name: str = ""

    def transformed(self, T: NDArray[np.float64]) -> Quad:
        return replace(self, origin=_xf_point(T, self.origin), e_u=_xf_dir(T, self.e_u), e_v=_xf_dir(T, self.e_v))

    def corners(self) -> NDArray[np.float64]:
        u0, u1, v0, v1 = self.extent_mm
        return np.array([self.origin + u * self.e_u + v * self.e_v for u in (u0, u1) for v in (v0, v1)])

    def hit(self, d: NDArray[np.float64]) -> Hit:
        n_vec = np.cross(self.e_u, self.e_v)
        dn = d @ n_vec
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(dn) > 1e-12, float(self.origin @ n_vec) / dn, np.inf)
        p = t[:, None] * d - self.origin
        u, v = p @ self.e_u, p @ self.e_v
        u0, u1, v0, v1 = self.extent_mm
        hit = np.isfinite(t) & (t > 0.0) & (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
        t = np.where(hit, t, np.inf)
        normal = np.where((dn > 0.0)[:, None], -n_vec, n_vec)
        if self.texture is None:
            albedo = np.full(len(d), self.albedo)
        else:
            ray_len = np.linalg.norm(d, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                cos_incidence = np.abs(dn) / ray_len
                footprint = np.where(hit, t * ray_len / self.focal_px / np.maximum(cos_incidence, 0.05), 1.0)
            albedo = np.where(hit, self.texture(np.where(hit, u, 0.0), np.where(hit, v, 0.0), footprint), 0.0)
        return t, normal, albedo, np.zeros(len(d))


# --- textures -----------------------------------------------------------------------------
# Each texture is a frozen dataclass, equal by value: a board placed at the same pose again is the
# same primitive, so the renderer can keep what it cast of it (renderer.CameraRenderer's patches).

def checker_texture(square_mm: float, squares: tuple[int, int], *, dark: float = 0.08, light: float = 0.92
                    ) -> Texture:
    """An anti-aliased checkerboard of squares[0] × squares[1] squares starting at (0, 0); the margin
    around it (the rest of the quad) is white. Edges are soft over one pixel footprint."""
    return CheckerTexture(float(square_mm), (int(squares[0]), int(squares[1])), float(dark), float(light))


@dataclass(frozen=True)
class CheckerTexture:
    square_mm: float
    squares: tuple[int, int]
    dark: float = 0.08
    light: float = 0.92

    def __call__(self, u: NDArray, v: NDArray, footprint: NDArray) -> NDArray:
        square_mm, (nu, nv), dark, light = self.square_mm, self.squares, self.dark, self.light
        su, sv = u / square_mm, v / square_mm
        w = np.maximum(footprint / square_mm, 1e-6)
        value = _soft_square_wave(su, w, nu) * _soft_square_wave(sv, w, nv)
        # outside the pattern the board is white: soft-clip the pattern's own extent too
        inside = _soft_box(su, w, nu) * _soft_box(sv, w, nv)
        s = inside * value + (1.0 - inside) * 1.0
        return dark + (light - dark) * 0.5 * (1.0 + s)


def _soft_square_wave(s: NDArray, w: NDArray, count: int) -> NDArray:
    """+1/−1 alternating per unit cell ((−1)^floor(s)), blended linearly over width w at each line."""
    m = np.round(s)
    e = s - m
    sign = np.where(np.mod(m, 2.0) == 0.0, 1.0, -1.0)
    return sign * np.clip(e / (0.5 * w), -1.0, 1.0)


def _soft_box(s: NDArray, w: NDArray, count: int) -> NDArray:
    return np.clip(np.minimum(s, count - s) / (0.5 * w) + 0.5, 0.0, 1.0)


def tiles_texture(tile_mm: float, *, base: float = 0.45, grout: float = 0.3, grout_mm: float = 6.0) -> Texture:
    return TilesTexture(float(tile_mm), float(base), float(grout), float(grout_mm))


@dataclass(frozen=True)
class TilesTexture:
    tile_mm: float
    base: float = 0.45
    grout: float = 0.3
    grout_mm: float = 6.0

    def __call__(self, u: NDArray, v: NDArray, footprint: NDArray) -> NDArray:
        tile_mm = self.tile_mm
        fu = np.abs(((u / tile_mm) + 0.5) % 1.0 - 0.5) * tile_mm
        fv = np.abs(((v / tile_mm) + 0.5) % 1.0 - 0.5) * tile_mm
        line = (np.minimum(fu, fv) < self.grout_mm / 2.0)
        shade = self.base + 0.04 * np.sin(u * 0.013) * np.cos(v * 0.017)
        return np.where(line, self.grout, shade)


def blotch_texture(base: float, *, amplitude: float = 0.08, seed: int = 0) -> Texture:
    """A wall's uneven paint: a few sinusoids of random direction and wavelength 80–600 mm."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(2 * math.pi / 600.0, 2 * math.pi / 80.0, size=6)
    theta = rng.uniform(0.0, math.pi, size=6)
    phase = rng.uniform(0.0, 2 * math.pi, size=6)
    return BlotchTexture(float(base), float(amplitude), tuple(k), tuple(theta), tuple(phase))


@dataclass(frozen=True)
class BlotchTexture:
    base: float
    amplitude: float
    k: tuple
    theta: tuple
    phase: tuple

    def __call__(self, u: NDArray, v: NDArray, footprint: NDArray) -> NDArray:
        total = np.zeros_like(u)
        for ki, th, ph in zip(self.k, self.theta, self.phase):
            total += np.sin(ki * (u * math.cos(th) + v * math.sin(th)) + ph)
        return self.base + self.amplitude * total / 3.0


@dataclass(frozen=True, eq=False)
class GlintPatch:
    """A specular glint on the rim of a tip's hole (thesis §5.2, Fig. 5.2b): a bright sector of the
    ring hole_radius·(0.55..1.6) on the tip face around `angle_rad`. Drawn over the face it lies on
    (`depth_bias_mm` lets it win the depth test against its own face), so the dark hole looks
    misshapen and its apparent centre moves, as it did for the thesis's operator."""

    tip: NDArray[np.float64]
    axis: NDArray[np.float64]
    hole_radius_mm: float
    angle_rad: float
    half_width_rad: float = 0.5
    depth_bias_mm: float = 0.05
    name: str = "glint"

    def transformed(self, T: NDArray[np.float64]) -> GlintPatch:
        return replace(self, tip=_xf_point(T, self.tip), axis=_xf_dir(T, self.axis))

    def corners(self) -> NDArray[np.float64]:
        e1, e2 = _perpendicular_basis(self.axis)
        r = 1.6 * self.hole_radius_mm
        return np.array([self.tip + s1 * r * e1 + s2 * r * e2 for s1 in (-1, 1) for s2 in (-1, 1)])

    def hit(self, d: NDArray[np.float64]) -> Hit:
        n = len(d)
        dd = d @ self.axis
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dd > 1e-12, float(self.tip @ self.axis) / dd, np.inf)
        q = t[:, None] * d - self.tip
        e1, e2 = _perpendicular_basis(self.axis)
        with np.errstate(invalid="ignore"):  # rays parallel to the face: t = inf
            rho = np.linalg.norm(q, axis=1)
            psi = np.arctan2(q @ e2, q @ e1)
            dpsi = np.angle(np.exp(1j * (psi - self.angle_rad)))
            inside = (np.isfinite(t) & (t > 0) & (rho > 0.55 * self.hole_radius_mm)
                      & (rho < 1.6 * self.hole_radius_mm) & (np.abs(dpsi) < self.half_width_rad))
        t = np.where(inside, t, np.inf)
        return t, np.tile(-self.axis, (n, 1)), np.zeros(n), np.where(inside, 250.0, 0.0)
