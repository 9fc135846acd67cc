"""A cow's skin as an albedo over a shape's own surface coordinates (mm): tone, blotches, pigment
patches, dirt speckle and hair (drivers/sim/render/parlour.py shades its shapes with it).

The pattern is a function of the point in the shape's own frame (it moves with the skin and both
cameras see the same pattern) and is made of exact float32 and uint32 arithmetic only — an integer
hash per cell, piecewise-parabolic waves instead of sines — so a pixel gets the same bits whatever rectangle
it is cast in (the renderer's fast path is checked against its reference bit for bit).

- blotch: the skin's uneven tone, three smooth waves of 15–90 mm (± `blotch` of the base);
- pigment: Holstein black patches, three long waves (150–400 mm) above a threshold;
- dirt: one dark speck at most per `dirt_cell_mm` cell (a ball cut by the surface: a disc);
- hair: one short dark hair at most per cell elongated along the shape's own axis (a thin
  vertical cylinder cut by the surface: a streak on the sides, a dot where the surface is level).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F32 = np.float32
Waves = tuple[tuple[float, float, float, float], ...]  # (k1, k2, ka cycles/mm, phase) per wave


def _hash(i: NDArray, j: NDArray, k: NDArray, seed: int) -> NDArray[np.uint32]:
    """A well-mixed uint32 per integer cell (i, j, k) (int32 arrays; wraps modulo 2³²)."""
    h = i.astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= j.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= k.astype(np.uint32) * np.uint32(0xCB1AB31F)
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h


def _byte(h: NDArray[np.uint32], shift: int) -> NDArray[np.float32]:
    """One byte of the hash as a float in [0, 1)."""
    return ((h >> np.uint32(shift)) & np.uint32(0xFF)).astype(F32) * F32(1.0 / 256.0)


def _wave_sum(u1: NDArray, u2: NDArray, ua: NDArray, waves: Waves) -> NDArray[np.float32]:
    """Mean of sine-like waves (each in −1..1): per half period f ∈ [0, 1) the parabola ±4f(1 − f),
    smooth where the halves meet (so level sets are curves, not the polygons of triangle waves)."""
    total = np.zeros(u1.shape, F32)
    for k1, k2, ka, phase in waves:
        s = u1 * F32(2.0 * k1)
        s += u2 * F32(2.0 * k2)
        s += ua * F32(2.0 * ka)
        s += F32(2.0 * phase)                       # in half periods
        half = np.floor(s)
        s -= half                                   # f
        value = F32(1.0) - s
        value *= s
        half *= F32(0.5)
        half -= np.floor(half)                      # 0 on a positive half, ½ on a negative one
        value *= F32(4.0) - F32(16.0) * half        # ±4f(1 − f)
        total += value
    total *= F32(1.0 / max(1, len(waves)))
    return total


def random_waves(rng: np.random.Generator, count: int, wavelength_mm: tuple[float, float]) -> Waves:
    """`count` waves of random direction and wavelength in the range, for SkinTexture."""
    out = []
    for _ in range(count):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        k = 1.0 / rng.uniform(*wavelength_mm)
        out.append((float(direction[0] * k), float(direction[1] * k), float(direction[2] * k),
                    float(rng.uniform(0.0, 1.0))))
    return tuple(out)


@dataclass(frozen=True)
class SkinTexture:
    """Albedo of skin at surface points given in the shape's own frame (u1, u2 across, ua along its
    axis; mm). Equal by value, so an unchanged shape is recognised from frame to frame."""

    base: float = 0.6
    seed: int = 0
    blotch: float = 0.08
    blotch_waves: Waves = ()
    pigment_threshold: float = 2.0      # > 1: no pigment patches
    pigment_albedo: float = 0.12
    pigment_waves: Waves = ()
    dirt_density: float = 0.0           # chance of a speck per cell
    dirt_cell_mm: float = 4.0
    dirt_dark: float = 0.5              # a speck's centre is this much darker
    hair_density: float = 0.0
    hair_cell_mm: float = 0.9
    hair_length_mm: float = 6.0
    hair_width_mm: float = 0.2
    hair_dark: float = 0.45

    def __call__(self, u1: NDArray[np.float32], u2: NDArray[np.float32], ua: NDArray[np.float32]
                 ) -> NDArray[np.float32]:
        albedo = np.full(u1.shape, F32(self.base))
        if self.blotch > 0.0 and self.blotch_waves:
            tone = _wave_sum(u1, u2, ua, self.blotch_waves)
            tone *= F32(self.blotch)
            tone += F32(1.0)
            albedo *= tone
        if self.pigment_threshold < 1.0 and self.pigment_waves:
            patch = _wave_sum(u1, u2, ua, self.pigment_waves)
            patch -= F32(self.pigment_threshold)
            patch *= F32(1.0 / 0.08)  # soft over a little of the wave
            np.clip(patch, 0, 1, out=patch)
            albedo += (F32(self.pigment_albedo) - albedo) * patch
        if self.dirt_density > 0.0:
            albedo *= self._dirt(u1, u2, ua)
        if self.hair_density > 0.0:
            albedo *= self._hair(u1, u2, ua)
        return albedo

    def _dirt(self, u1: NDArray, u2: NDArray, ua: NDArray) -> NDArray[np.float32]:
        inv = F32(1.0 / self.dirt_cell_mm)
        f = [u * inv for u in (u1, u2, ua)]
        cells = [np.floor(v) for v in f]
        h = _hash(*(c.astype(np.int32) for c in cells), self.seed)
        present = _byte(h, 0) < F32(self.dirt_density)
        radius = F32(0.12) + F32(0.16) * _byte(h, 24)  # ≤ 0.28 of a cell, centred in 0.3..0.7: inside it
        dist2 = np.zeros(u1.shape, F32)
        for v, c, shift in zip(f, cells, (8, 16, 20)):
            e = v - c
            e -= F32(0.3) + F32(0.4) * _byte(h, shift)
            dist2 += e * e
        r2 = radius * radius
        spot = (r2 - dist2) / (F32(0.6) * r2)
        np.clip(spot, 0, 1, out=spot)
        spot *= present
        return F32(1.0) - F32(self.dirt_dark) * spot

    def _hair(self, u1: NDArray, u2: NDArray, ua: NDArray) -> NDArray[np.float32]:
        inv = F32(1.0 / self.hair_cell_mm)
        f1, f2, fa = u1 * inv, u2 * inv, ua * F32(1.0 / self.hair_length_mm)
        c1, c2, ca = np.floor(f1), np.floor(f2), np.floor(fa)
        h = _hash(c1.astype(np.int32), c2.astype(np.int32), ca.astype(np.int32), self.seed + 1)
        present = _byte(h, 0) < F32(self.hair_density)
        e1 = f1 - c1
        e1 -= F32(0.2) + F32(0.6) * _byte(h, 8)
        e2 = f2 - c2
        e2 -= F32(0.2) + F32(0.6) * _byte(h, 16)
        lat2 = e1 * e1
        lat2 += e2 * e2
        width = F32(self.hair_width_mm * inv)
        line = F32(1.0) - lat2 / (width * width)
        np.clip(line, 0, 1, out=line)
        line *= present
        return F32(1.0) - F32(self.hair_dark) * line
