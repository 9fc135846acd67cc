"""Cows for cow mode: udders drawn from a seeded herd, with sway, sudden movements and a carousel.

Teat geometry per cow (stall frame: origin on the stall deck below the middle of the udder, x
towards the cow's head, y to her left, z up):

- height of the rear tips above the deck: Table 2.1, "floor to lowest rear teat tip" 426 ± 63 mm,
  clipped to the herd's 291–552 mm;
- rear teats closer together than front teats: rear gap N(90, 15) mm clipped 60–120, front gap about
  twice it (× N(2.0, 0.15), clipped 120–220); front–rear distance N(130, 15) clipped 100–160 (inside
  the effector's reach, config/effector.toml);
- front tips a few mm higher than rear ones (§2.1.3: "about 10 mm" at most): N(5, 3) clipped 0–12;
- lengths uniform 40–60 mm, diameters uniform 20–27 mm, tilts N(0, 5°), tips jittered N(0, 4) mm.

Motion (all functions of clock time, evaluated lazily):
- sway: three slow sinusoids per cow (periods 3–7 s, amplitudes ≈ 1.5–3 mm);
- sudden movements: a step (the udder shifts and stays, over ~0.3 s) or a kick (out and back over
  ~0.6 s); scheduled explicitly or drawn at a Poisson rate; `moving_at(t)` is true while one lasts
  (the world sets the robot's `cow_movement` input from it);
- carousel: the stall turns about a vertical axis R mm ahead of the udder at ω rad/s (the cow
  faces the platform's centre; the robot works from outside, between her hind legs). It turns
  continuously: the stall comes in from upstream, passes its origin at the carousel's
  `reference_time_s` and goes on downstream (`Carousel.angle_rad` is negative before it).

Each cow's record also carries her width at the hocks (Table 2.1: 184 ± 40 mm, 115–256 mm), what
a parlour's herd records know and the planner uses for the band between her hind legs.

Heights beyond Table 2.1 (gaps, distances, sizes) are plausible values, not thesis data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import rotation_z
from core.validation import as_array
from drivers.sim.teat_rig import TeatGeometry, vertical_axes

TABLE_2_1_REAR_TIP_HEIGHT_MM = (426.0, 63.0, 291.0, 552.0)  # mean, σ, min, max


def _clipped_normal(rng: np.random.Generator, mean: float, sigma: float, low: float, high: float) -> float:
    return float(np.clip(rng.normal(mean, sigma), low, high))


def draw_udder(rng: np.random.Generator) -> TeatGeometry:
    """One cow's four teats in her stall frame (see the module docstring for the distributions)."""
    mean, sigma, low, high = TABLE_2_1_REAR_TIP_HEIGHT_MM
    rear_height = _clipped_normal(rng, mean, sigma, low, high)
    rear_gap = _clipped_normal(rng, 90.0, 15.0, 60.0, 120.0)
    front_gap = float(np.clip(rear_gap * rng.normal(2.0, 0.15), 120.0, 220.0))
    front_rear = _clipped_normal(rng, 130.0, 15.0, 100.0, 160.0)
    front_higher = _clipped_normal(rng, 5.0, 3.0, 0.0, 12.0)
    x_rear, x_front = -front_rear / 2.0, front_rear / 2.0
    tips = np.array([
        [x_rear, rear_gap / 2.0, rear_height],          # 1 rear left
        [x_front, front_gap / 2.0, rear_height + front_higher],  # 2 front left
        [x_rear, -rear_gap / 2.0, rear_height],         # 3 rear right
        [x_front, -front_gap / 2.0, rear_height + front_higher],  # 4 front right
    ])
    tips[:, :2] += rng.normal(0.0, 4.0, size=(4, 2))
    tips[:, 2] += rng.normal(0.0, 1.0, size=4)
    # "lowest rear teat tip" is the Table 2.1 trait: keep the lower rear tip at the drawn height
    tips[:, 2] += rear_height - min(tips[0, 2], tips[2, 2])
    lengths = rng.uniform(40.0, 60.0, size=4)
    diameters = rng.uniform(20.0, 27.0, size=4)
    axes = vertical_axes(rng.normal(0.0, 5.0, size=(4, 2)))
    return TeatGeometry(tips, axes, lengths, diameters, hole_diameter_mm=2.0)


TABLE_2_1_HOCK_WIDTH_MM = (184.0, 40.0, 115.0, 256.0)  # mean, σ, min, max


def draw_hock_width_mm(seed: int, index: int) -> float:
    """Cow `index`'s width at the hocks (Table 2.1: 184 ± 40 mm, clipped to the herd's 115–256 mm).

    Her own stream (seed, index, 2): drawing it does not change her udder, sway or movements."""
    mean, sigma, low, high = TABLE_2_1_HOCK_WIDTH_MM
    return _clipped_normal(np.random.default_rng([int(seed), int(index), 2]), mean, sigma, low, high)


@dataclass(frozen=True)
class CowMovement:
    """A sudden movement: kind "step" (shift and stay) or "kick" (out and back), starting at t_s."""

    t_s: float
    kind: str
    displacement_mm: tuple[float, float, float]
    duration_s: float

    def __post_init__(self) -> None:
        if self.kind not in ("step", "kick"):
            raise ValueError(f"kind: expected 'step' or 'kick', got {self.kind!r}")
        if not self.duration_s > 0:
            raise ValueError(f"duration_s: must be > 0, got {self.duration_s}")

    def offset_mm(self, t_s: float) -> NDArray[np.float64]:
        u = (t_s - self.t_s) / self.duration_s
        d = np.asarray(self.displacement_mm, float)
        if u <= 0.0:
            return np.zeros(3)
        if self.kind == "step":
            u = min(u, 1.0)
            return d * (u * u * (3.0 - 2.0 * u))  # smoothstep: no jump in position
        if u >= 1.0:
            return np.zeros(3)
        return d * 0.5 * (1.0 - math.cos(2.0 * math.pi * u))

    def active_at(self, t_s: float) -> bool:
        return self.t_s <= t_s <= self.t_s + self.duration_s


@dataclass(frozen=True)
class Carousel:
    """The rotary platform: radius_mm from its axis to the udder, omega_rad_s (0 = standing still).

    A carousel turns continuously: the stall passes its origin (`stall_origin_robot_mm`, angle 0) at
    clock time `reference_time_s`, so at t < reference_time_s the angle is negative and the stall is
    still UPSTREAM, coming in (towards +y for ω > 0 with the centre ahead of the udder at +x: the
    stall moves at −ω·R along y), and at t > reference_time_s it has gone on downstream. A stall
    that waited at its origin and then left would make the robot chase it.
    """

    radius_mm: float = 0.0
    omega_rad_s: float = 0.0
    reference_time_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("radius_mm", "omega_rad_s", "reference_time_s"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"{name}: must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.radius_mm < 0.0:
            raise ValueError(f"radius_mm: must be >= 0 (0 = the stall stands still), got {self.radius_mm}")

    @property
    def stall_speed_mm_s(self) -> float:
        """Speed of the udder on its circle (|ω|·R)."""
        return abs(self.omega_rad_s) * self.radius_mm

    def angle_rad(self, t_s: float) -> float:
        """Angle turned since the stall passed its origin: defined for every t, negative before."""
        return self.omega_rad_s * (float(t_s) - self.reference_time_s)

    def arriving(self, upstream_mm: float, at_s: float) -> "Carousel":
        """The same platform timed so that at clock time `at_s` the stall is `upstream_mm` of arc
        upstream of its origin (it reaches the origin upstream_mm / (ω R) seconds later)."""
        if self.stall_speed_mm_s <= 0.0:
            raise ValueError("arriving: the carousel stands still (radius_mm or omega_rad_s is 0)")
        return Carousel(self.radius_mm, self.omega_rad_s, float(at_s) + float(upstream_mm) / self.stall_speed_mm_s)


@dataclass
class Cow:
    """One cow standing in the stall. `udder` is in the stall frame; `stall_origin_robot_mm` places it."""

    udder: TeatGeometry
    stall_origin_robot_mm: NDArray[np.float64]
    sway_amplitude_mm: NDArray[np.float64] = field(default_factory=lambda: np.array([2.0, 3.0, 1.5]))
    sway_period_s: NDArray[np.float64] = field(default_factory=lambda: np.array([4.1, 5.3, 3.7]))
    sway_phase_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    movements: list[CowMovement] = field(default_factory=list)
    carousel: Carousel = field(default_factory=Carousel)
    seed: int | None = None
    # Her record's width at the hocks (Table 2.1: 184 ± 40 mm, 115–256 mm); None: not recorded.
    hock_width_mm: float | None = None

    def __post_init__(self) -> None:
        self.stall_origin_robot_mm = as_array("stall_origin_robot_mm", self.stall_origin_robot_mm, (3,))
        for name in ("sway_amplitude_mm", "sway_period_s", "sway_phase_rad"):
            setattr(self, name, as_array(name, getattr(self, name), (3,)))
        if np.any(self.sway_period_s <= 0):
            raise ValueError(f"sway_period_s: must be > 0, got {self.sway_period_s}")

    def sway_mm(self, t_s: float) -> NDArray[np.float64]:
        return self.sway_amplitude_mm * np.sin(2.0 * math.pi * t_s / self.sway_period_s + self.sway_phase_rad)

    def movement_mm(self, t_s: float) -> NDArray[np.float64]:
        total = np.zeros(3)
        for movement in self.movements:
            total += movement.offset_mm(t_s)
        return total

    def moving_at(self, t_s: float) -> bool:
        """True while a sudden movement lasts (what the cow-movement sensor reports)."""
        return any(m.active_at(t_s) for m in self.movements)

    def moving_between(self, t0_s: float, t1_s: float) -> bool:
        """True if a sudden movement lasted at any time in [t0_s, t1_s] (so none is missed between updates)."""
        return any(m.t_s <= t1_s and m.t_s + m.duration_s >= t0_s for m in self.movements)

    def geometry_at(self, t_s: float) -> TeatGeometry:
        """The four teats in the robot frame at clock time t_s."""
        offset = self.stall_origin_robot_mm + self.sway_mm(t_s) + self.movement_mm(t_s)
        teats = self.udder.moved(offset)
        angle = self.carousel.angle_rad(t_s)
        if self.carousel.radius_mm > 0.0 and angle != 0.0:
            centre = self.stall_origin_robot_mm + np.array([self.carousel.radius_mm, 0.0, 0.0])
            teats = teats.moved(np.zeros(3), rotation_z(angle), centre)
        return teats


class Herd:
    """A seeded herd: `cow(i)` is the same cow for the same (seed, i), on any machine."""

    def __init__(self, seed: int = 0, *, stall_origin_robot_mm: ArrayLike = (1660.0, 57.0, 250.0),
                 movement_rate_per_min: float = 0.0, carousel: Carousel | None = None,
                 sway_scale: float = 1.0) -> None:
        self.seed = int(seed)
        self.stall_origin_robot_mm = as_array("stall_origin_robot_mm", stall_origin_robot_mm, (3,))
        if movement_rate_per_min < 0:
            raise ValueError(f"movement_rate_per_min: must be ≥ 0, got {movement_rate_per_min}")
        self.movement_rate_per_min = float(movement_rate_per_min)
        self.carousel = carousel or Carousel()
        self.sway_scale = float(sway_scale)

    def cow(self, index: int, *, horizon_s: float = 3600.0) -> Cow:
        rng = np.random.default_rng([self.seed, int(index)])
        udder = draw_udder(rng)
        amplitude = rng.uniform([1.0, 2.0, 0.5], [3.0, 4.0, 2.0]) * self.sway_scale
        period = rng.uniform(3.0, 7.0, size=3)
        phase = rng.uniform(0.0, 2.0 * math.pi, size=3)
        movements = self._draw_movements(rng, horizon_s)
        return Cow(udder, self.stall_origin_robot_mm.copy(), amplitude, period, phase, movements,
                   self.carousel, seed=int(index), hock_width_mm=draw_hock_width_mm(self.seed, int(index)))

    def _draw_movements(self, rng: np.random.Generator, horizon_s: float) -> list[CowMovement]:
        if self.movement_rate_per_min <= 0:
            return []
        movements, t = [], 0.0
        while True:
            t += rng.exponential(60.0 / self.movement_rate_per_min)
            if t > horizon_s:
                return movements
            if rng.random() < 0.5:
                d = rng.normal(0.0, [15.0, 20.0, 5.0])
                movements.append(CowMovement(t, "step", tuple(d), 0.3))
            else:
                d = rng.normal(0.0, [40.0, 60.0, 30.0])
                movements.append(CowMovement(t, "kick", tuple(d), 0.6))
