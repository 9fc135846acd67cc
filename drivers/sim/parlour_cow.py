"""A cow as the parlour scene draws her: real-looking teats (no hole) under an udder, hind legs, a
tail, skin with dirt and hair, and her own lighting and exposure — drawn once per cow from her
seed (the same cow looks the same every time) and turned into render shapes
(drivers/sim/render/parlour.py) at each instant.

Teats. The herd (drivers/sim/herd.py) gives each tip's position; for this scene each teat's
length (30–70 mm from its end to the udder), width (15–30 mm across at the root, tapering by
10–30 % to its rounded end) and tilt (up to 25° from vertical, its root mostly outward of its tip,
never into a neighbour) are drawn here and replace the herd's, so the world's truth, the cups and
the renderer agree. Each teat is a round cone whose end sphere (radius r) is centred r above the
tip: the tip — what the truth readers return — is the lowest point of the rounded end (robot z),
exactly on the drawn surface. Seen from cameras below looking up (~45° on the floor mount), that
point is inside the teat's silhouette, a few pixels above its outline's bottom.

Around them (stall frame: origin on the deck below the udder, x to her head, y to her left, z up):
four udder quarters over the teat roots under the udder's body, the belly beyond, the rear udder
between the thighs; each hind leg (hoof, cannon up to the hock, thigh up to the stifle) with the
hocks `hock_width_mm` apart on the inside (her Table 2.1 record, drivers/sim/herd.py); the tail
behind, its switch hanging forward into view for some cows (it can hide a teat, as in a parlour).

Light and camera: a lamp somewhere behind and below her (a different place, strength and ambient
level per cow), exposure 0.75–1.3, a vignette and a gradient across the view (ImageLook), and the
teats' motion during a 4–20 ms exposure as a smear along their image motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from core.frames import make_transform, rotation_z
from drivers.sim.herd import Cow
from drivers.sim.render.look import ImageLook, Smear
from drivers.sim.render.parlour import Ellipsoid, RoundCone, Skin
from drivers.sim.render.primitives import perpendicular_basis
from drivers.sim.render.skin import SkinTexture, random_waves
from drivers.sim.teat_rig import TeatGeometry

Z = np.array([0.0, 0.0, 1.0])
TEAT_LENGTH_MM = (30.0, 70.0)
TEAT_DIAMETER_MM = (15.0, 30.0)
TEAT_TILT_MAX_DEG = 25.0
ROOT_EMBED_MM = 25.0      # each teat goes on this far into its quarter (it sways; the udder does not)
# The hind legs stand back, the hocks 300 mm and the hooves 385 mm behind the rear teats: the floor
# cameras (config/world.toml: in the pit, 140 mm below the deck, ~500 mm behind the udder) look up
# past the hooves at the deck's edge; nearer, a hoof at the hock width stands in the left camera's view.
HOCK_BEHIND_MM = 300.0
HOOF_BEHIND_MM = 385.0
QUARTER_INWARD_MM = 20.0  # each quarter's centre is this far inward of its teat's root (the quarters merge)
PARLOUR_STREAM = 17       # her appearance's own random stream (seed, index, 17): her udder, sway and
#                           movements (seed, index) and hock width (seed, index, 2) are not changed


@dataclass(frozen=True, eq=False)
class ParlourCow:
    """One cow's drawn appearance. `udder` is her teats in the stall frame (tips: the herd's)."""

    udder: TeatGeometry
    end_radius_mm: NDArray[np.float64]
    root_radius_mm: NDArray[np.float64]
    hock_width_mm: float
    teat_skin: Skin
    teat_textures: tuple[SkinTexture, ...]
    shapes: tuple            # udder, belly, legs, tail: stall frame, lamp not yet set
    lamp_offset_mm: NDArray[np.float64]   # from the herd's stall origin (robot axes)
    exposure: float
    vignette: float
    gradient: tuple[float, float]
    exposure_s: float
    tail_in_view: bool

    def teat_primitives(self, teats: TeatGeometry, lamp_mm: NDArray[np.float64]) -> list[RoundCone]:
        """The four teats of `teats` (robot frame, this instant) as round cones."""
        prims = []
        for i in range(4):
            a = teats.axes[i]
            r1, r_root = float(self.end_radius_mm[i]), float(self.root_radius_mm[i])
            length = float(teats.lengths_mm[i])
            cone = length - r1 + ROOT_EMBED_MM     # end sphere's centre to the top, inside the udder
            r2 = r_root + (r_root - r1) * ROOT_EMBED_MM / max(length - r1, 1.0)
            prims.append(RoundCone(teats.tips_mm[i] + r1 * Z, a, perpendicular_basis(a)[0], cone, r1, r2, lamp_mm,
                                   self.teat_skin, self.teat_textures[i], cap_top=False, name=f"teat {i + 1}"))
        return prims

    def static_primitives(self, T_robot_stall: NDArray[np.float64], lamp_mm: NDArray[np.float64]) -> list:
        """Udder, belly, legs and tail at the stall pose T_robot_stall, lit by the lamp."""
        return [replace(shape.transformed(T_robot_stall), light=lamp_mm) for shape in self.shapes]

    def look(self, teats: TeatGeometry, shift_mm: NDArray[np.float64]) -> ImageLook:
        """The camera's look with each teat's smear (shift_mm (4, 3): its move during the exposure)."""
        smears = tuple(Smear(tuple(float(v) for v in teats.tips_mm[i] + teats.axes[i] * teats.lengths_mm[i] / 2.0),
                             float(teats.lengths_mm[i] / 2.0 + self.root_radius_mm[i] + 4.0),
                             tuple(float(v) for v in shift_mm[i])) for i in range(4))
        return ImageLook(self.exposure, self.vignette, self.gradient, smears)


def stall_pose(cow: Cow, t_s: float) -> NDArray[np.float64]:
    """T_robot_stall at t_s without the sway (where the world draws her udder: its mean place)."""
    offset = cow.stall_origin_robot_mm + cow.movement_mm(t_s)
    angle = cow.carousel.angle_rad(t_s)
    if cow.carousel.radius_mm > 0.0 and angle != 0.0:
        centre = cow.stall_origin_robot_mm + np.array([cow.carousel.radius_mm, 0.0, 0.0])
        R = rotation_z(angle)
        return make_transform(R, R @ (offset - centre) + centre)
    return make_transform(np.eye(3), offset)


# --- drawing a cow ----------------------------------------------------------------------------


def draw_parlour_cow(herd_seed: int, cow: Cow) -> ParlourCow:
    """Cow `cow` (of the herd with `herd_seed`) as the parlour scene draws her: deterministic."""
    index = 0 if cow.seed is None else int(cow.seed)
    rng = np.random.default_rng([int(herd_seed), index, PARLOUR_STREAM])
    tips = cow.udder.tips_mm
    # teats: a cow's four are alike, each a little different
    length = np.clip(rng.uniform(*TEAT_LENGTH_MM) * rng.uniform(0.88, 1.12, 4), *TEAT_LENGTH_MM)
    diameter = np.clip(rng.uniform(*TEAT_DIAMETER_MM) * rng.uniform(0.9, 1.1, 4), *TEAT_DIAMETER_MM)
    root_r = diameter / 2.0
    end_r = root_r * (1.0 - rng.uniform(0.1, 0.3))
    axes = _draw_axes(rng, tips, length, root_r)
    udder = TeatGeometry(tips, axes, length, diameter, hole_diameter_mm=cow.udder.hole_diameter_mm)
    apex = tips + end_r[:, None] * Z - end_r[:, None] * axes
    roots = apex + axes * length[:, None]

    tone = rng.uniform(0.45, 0.72)                                    # her skin, in this grey camera
    teat_textures = tuple(SkinTexture(base=float(tone * rng.uniform(0.95, 1.08)), seed=int(rng.integers(2**31)),
                                      blotch=0.06, blotch_waves=random_waves(rng, 3, (15.0, 45.0)),
                                      dirt_density=float(rng.uniform(0.02, 0.15)), dirt_cell_mm=3.0,
                                      dirt_dark=float(rng.uniform(0.2, 0.45))) for _ in range(4))
    ambient, diffuse = rng.uniform(0.10, 0.30), rng.uniform(0.55, 0.90)
    teat_skin = Skin(ambient=float(ambient), diffuse=float(diffuse), specular=float(rng.uniform(10.0, 45.0)),
                     shininess=float(rng.integers(8, 21)))  # whole: shading.power squares
    hide_skin = Skin(ambient=float(ambient), diffuse=float(diffuse))
    udder_texture = SkinTexture(base=float(tone * rng.uniform(0.88, 1.0)), seed=int(rng.integers(2**31)),
                                blotch=0.08, blotch_waves=random_waves(rng, 3, (30.0, 90.0)),
                                pigment_threshold=float(rng.uniform(0.1, 0.4)) if rng.random() < 0.5 else 2.0,
                                pigment_albedo=0.12, pigment_waves=random_waves(rng, 5, (150.0, 400.0)),
                                dirt_density=float(rng.uniform(0.05, 0.25)), dirt_cell_mm=4.0,
                                dirt_dark=float(rng.uniform(0.25, 0.5)),
                                hair_density=float(rng.uniform(0.2, 0.5)), hair_dark=0.35)
    hide_texture = SkinTexture(base=float(rng.uniform(0.6, 0.85)), seed=int(rng.integers(2**31)), blotch=0.05,
                               blotch_waves=random_waves(rng, 3, (40.0, 120.0)),
                               pigment_threshold=float(rng.uniform(0.0, 0.3)), pigment_albedo=0.08,
                               pigment_waves=random_waves(rng, 5, (250.0, 700.0)),
                               dirt_density=float(rng.uniform(0.1, 0.35)), dirt_cell_mm=6.0, dirt_dark=0.5,
                               hair_density=0.6, hair_cell_mm=1.2, hair_length_mm=10.0, hair_dark=0.3)
    switch_texture = replace(hide_texture, base=0.14, pigment_threshold=2.0, hair_density=0.8, hair_dark=0.6)
    hock = float(cow.hock_width_mm if cow.hock_width_mm is not None else 184.0)
    shapes = (_udder_shapes(rng, roots, hide_skin, udder_texture)
              + _leg_shapes(tips, hock, hide_skin, hide_texture)
              + _belly_shapes(roots, hide_skin, hide_texture))
    tail_in_view = bool(rng.random() < 0.45)
    shapes += _tail_shapes(rng, tips, tail_in_view, hide_skin, hide_texture, switch_texture)
    lamp = np.array([rng.uniform(-700.0, -250.0), rng.uniform(-450.0, 450.0), rng.uniform(-250.0, 100.0)])
    gradient = (float(rng.uniform(-0.35, 0.35)), float(rng.uniform(-0.35, 0.35)))
    return ParlourCow(udder, end_r, root_r, hock, teat_skin, teat_textures, tuple(shapes), lamp,
                      float(rng.uniform(0.75, 1.3)), float(rng.uniform(0.05, 0.45)), gradient,
                      float(rng.uniform(0.004, 0.020)), tail_in_view)


def _draw_axes(rng: np.random.Generator, tips: NDArray, length: NDArray, radius: NDArray) -> NDArray[np.float64]:
    """Teat axes tilted up to 25°, the roots mostly outward of the tips, halved while two teats come
    closer than their radii and 3 mm."""
    centre = tips.mean(axis=0)
    outward = np.arctan2(tips[:, 1] - centre[1], tips[:, 0] - centre[0])
    base = rng.uniform(0.0, 18.0)
    tilt = np.radians(np.clip(base + rng.normal(0.0, 5.0, 4), 0.0, TEAT_TILT_MAX_DEG))
    azimuth = outward + np.radians(rng.normal(0.0, 50.0, 4))
    for _ in range(8):
        axes = np.column_stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        close = [(i, j) for i in range(4) for j in range(i + 1, 4)
                 if _segment_distance(tips[i], tips[i] + axes[i] * length[i], tips[j], tips[j] + axes[j] * length[j])
                 < radius[i] + radius[j] + 3.0]
        if not close:
            break
        for i, j in close:
            tilt[i] *= 0.5
            tilt[j] *= 0.5
    return axes


def _segment_distance(p0: NDArray, p1: NDArray, q0: NDArray, q1: NDArray) -> float:
    """Shortest distance between segments p0–p1 and q0–q1 (sampled finely: teats are short)."""
    s = np.linspace(0.0, 1.0, 15)
    a = p0 + s[:, None] * (p1 - p0)
    b = q0 + s[:, None] * (q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


def _ellipsoid(centre, semi, skin, texture, name, *, yaw_deg: float = 0.0, coarse: bool = True) -> Ellipsoid:
    R = rotation_z(math.radians(yaw_deg))
    return Ellipsoid(np.asarray(centre, float), R, np.asarray(semi, float), np.zeros(3), skin, texture,
                     coarse=coarse, name=name)


def _cone(bottom, top, r_bottom, r_top, skin, texture, name, *, coarse: bool = True) -> RoundCone:
    bottom, top = np.asarray(bottom, float), np.asarray(top, float)
    axis = (top - bottom) / np.linalg.norm(top - bottom)
    return RoundCone(bottom, axis, perpendicular_basis(axis)[0], float(np.linalg.norm(top - bottom)),
                     float(r_bottom), float(r_top), np.zeros(3), skin, texture, coarse=coarse, name=name)


def _udder_shapes(rng, roots: NDArray, skin: Skin, texture: SkinTexture) -> list:
    """Four quarters whose bottoms take the teat roots, the udder's body above, the rear udder."""
    shapes = []
    mid = roots.mean(axis=0)
    for i in range(4):
        semi = np.array([rng.uniform(70.0, 90.0), rng.uniform(60.0, 75.0), rng.uniform(65.0, 85.0)])
        inward = (mid - roots[i]) * np.array([1.0, 1.0, 0.0])
        inward *= QUARTER_INWARD_MM / max(np.linalg.norm(inward), 1e-9)
        # the teat hangs from her quarter's outer underside (its bottom ~3 mm below the root, there)
        centre = roots[i] + inward + Z * (semi[2] - 6.0)
        shapes.append(_ellipsoid(centre, semi, skin, texture, f"udder quarter {i + 1}"))
    top = float(roots[:, 2].max())
    body = np.array([np.ptp(roots[:, 0]) / 2.0 + 95.0, np.ptp(roots[:, 1]) / 2.0 + 85.0, 130.0])
    shapes.append(_ellipsoid([mid[0], mid[1], top + 5.0 + body[2]], body, skin, texture, "udder"))
    rear = float(min(roots[0, 0], roots[2, 0]))
    shapes.append(_ellipsoid([rear - 20.0, mid[1], top + 230.0], [80.0, 105.0, 210.0], skin, texture, "rear udder"))
    return shapes


def _leg_shapes(tips: NDArray, hock_width_mm: float, skin: Skin, texture: SkinTexture) -> list:
    """Each hind leg: hoof, cannon from the fetlock up to the hock (the hocks hock_width_mm apart on
    their insides), gaskin from the hock up and forward into the thigh, whose inside runs beside the
    udder (what the floor cameras see of the legs: the hooves stand behind their view)."""
    x_rear = float(min(tips[0, 0], tips[2, 0]))
    mid_y = float(tips[:, 1].mean())
    hoof = replace(texture, base=0.1, pigment_threshold=2.0, hair_density=0.0)
    shapes = []
    for side, name in ((1.0, "left"), (-1.0, "right")):
        half = hock_width_mm / 2.0
        hock = np.array([x_rear - HOCK_BEHIND_MM, mid_y + side * (half + 50.0), 520.0])
        fetlock = np.array([x_rear - HOOF_BEHIND_MM, mid_y + side * (half + 45.0), 100.0])
        gaskin = np.array([x_rear - 170.0, mid_y + side * (half + 110.0), 760.0])
        shapes += [_ellipsoid([fetlock[0], fetlock[1], 45.0], [60.0, 45.0, 45.0], skin, hoof, f"{name} hind hoof"),
                   _cone(fetlock, hock, 36.0, 50.0, skin, texture, f"{name} hind cannon"),
                   _cone(hock, gaskin, 50.0, 95.0, skin, texture, f"{name} gaskin"),
                   _ellipsoid([x_rear - 90.0, mid_y + side * (half + 140.0), 720.0], [170.0, 100.0, 260.0], skin,
                              texture, f"{name} thigh")]
    return shapes


def _belly_shapes(roots: NDArray, skin: Skin, texture: SkinTexture) -> list:
    mid = roots.mean(axis=0)
    top = float(roots[:, 2].max())
    return [_ellipsoid([mid[0] + 450.0, mid[1], top + 400.0], [750.0, 310.0, 290.0], skin, texture, "belly")]


def _tail_shapes(rng, tips: NDArray, in_view: bool, skin: Skin, texture: SkinTexture, switch: SkinTexture) -> list:
    """The tail from its head down to the switch (a tuft 220 mm long); for some cows the switch
    hangs forward, just behind the rear teats, into the cameras' view."""
    x_rear = float(min(tips[0, 0], tips[2, 0]))
    y0 = float(tips[:, 1].mean() + rng.uniform(-25.0, 25.0))
    z_tip = float(tips[:, 2].min())
    head = np.array([x_rear - 330.0, y0, 1250.0])
    mid = np.array([x_rear - 300.0, y0, 820.0])
    if in_view:
        bottom = np.array([x_rear - rng.uniform(90.0, 150.0), y0 + rng.uniform(-60.0, 60.0),
                           z_tip - rng.uniform(40.0, 100.0)])
    else:
        bottom = np.array([x_rear - 340.0, y0, 380.0])
    end = bottom + Z * 200.0
    return [_cone(mid, head, 22.0, 32.0, skin, texture, "tail"),
            _cone(end, mid, 15.0, 22.0, skin, texture, "tail, lower"),
            _ellipsoid(bottom + Z * 110.0, [35.0, 35.0, 110.0], skin, switch, "tail switch")]
