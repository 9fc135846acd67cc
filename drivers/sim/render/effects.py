"""What the optics and the sensor add to a clean render: depth of field, a little blur, noise.

- Depth of field (optional, thesis §5.4: at 1200 mm the teats were out of focus, at the floor
  rig's 650–875 mm they were sharp): thin-lens circle of confusion
  c = A·f·|Z − Z_f| / (Z·(Z_f − f)) on the sensor, in pixels c·fc/f, with aperture diameter
  A = f/N. The Prosilica EC1350's 4.65 µm pixels and fc ≈ 2590 px give f ≈ 12 mm. The image is
  blurred in a few depth bands (σ = c/2 each) and each pixel takes its own band.
- Blur: a Gaussian of `blur_sigma_px` (lens and demosaic softness).
- Noise: additive Gaussian of `noise_sigma_dn` grey levels, clipped to 0..255. Drawing 1.4 M
  normal numbers costs ~6 ms a frame, so a bank of noise (four frames' worth plus a margin, drawn
  once per σ and shape, kept as its positive and negative parts in 8 bits so that adding it is a
  few uint8 passes) is sliced at a random offset for each frame: every frame's noise is
  Gaussian with the right σ, and consecutive frames' noise is uncorrelated unless the same bank
  and offset come up (1 in ~16 000).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import CameraModel


@dataclass(frozen=True)
class Effects:
    noise_sigma_dn: float = 2.0
    blur_sigma_px: float = 0.6
    depth_of_field: bool = False
    focus_distance_mm: float = 760.0
    focal_length_mm: float = 12.0
    f_number: float = 4.0

    @classmethod
    def clean(cls) -> Effects:
        """No noise, no blur, no depth of field (for exact geometric tests)."""
        return cls(noise_sigma_dn=0.0, blur_sigma_px=0.0, depth_of_field=False)


def circle_of_confusion_px(depth_mm: NDArray | float, camera: CameraModel, effects: Effects) -> NDArray:
    f = effects.focal_length_mm
    aperture = f / effects.f_number
    z = np.maximum(np.asarray(depth_mm, dtype=np.float64), f * 1.01)
    zf = effects.focus_distance_mm
    c_mm = aperture * f * np.abs(z - zf) / (z * (zf - f))
    return c_mm * float(camera.fc.mean()) / f


def blur_by_depth(image: NDArray[np.uint8], depth: NDArray[np.float32], camera: CameraModel,
                  effects: Effects, bands: tuple[float, ...] = (0.5, 1.0, 2.0, 3.5, 6.0)) -> NDArray[np.uint8]:
    """Depth of field: each pixel from the band image whose blur σ is nearest its own c/2."""
    finite = np.where(np.isfinite(depth), depth, 1e5)
    sigma = 0.5 * circle_of_confusion_px(finite, camera, effects)
    out = image.copy()
    levels = np.asarray(bands)
    band = np.digitize(sigma, (levels[:-1] + levels[1:]) / 2.0)  # 0 .. len-1
    sharp = sigma < levels[0] * 0.5
    for k, level in enumerate(levels):
        mask = (band == k) & ~sharp
        if not np.any(mask):
            continue
        blurred = cv2.GaussianBlur(image, (0, 0), float(level))
        out[mask] = blurred[mask]
    return out


def apply_effects(image: NDArray[np.uint8], effects: Effects, rng: np.random.Generator | None = None
                  ) -> NDArray[np.uint8]:
    """Blur, then noise (`image` itself if neither is on)."""
    out = image
    if effects.blur_sigma_px > 0.0:
        out = cv2.GaussianBlur(out, (0, 0), effects.blur_sigma_px)
    return add_noise(out, effects, rng)


def add_noise(image: NDArray[np.uint8], effects: Effects, rng: np.random.Generator | None = None
              ) -> NDArray[np.uint8]:
    """The sensor noise of `effects` added (a new image), or `image` itself if there is none."""
    out = image
    if effects.noise_sigma_dn > 0.0:
        rng = rng or np.random.default_rng()
        room, down = _noise_bank(out.shape, float(effects.noise_sigma_dn))
        k = int(rng.integers(0, room.shape[0]))
        dv, du = (int(x) for x in rng.integers(0, _BANK_MARGIN, size=2))
        h, w = out.shape[:2]
        part = (k, slice(dv, dv + h), slice(du, du + w))
        # clip(image + n) in 8 bits, each pixel's noise n = u − d with u = max(n, 0) = 255 − room and
        # d = max(−n, 0): min(a, room) − room + 255 = min(a + u, 255) (exact modulo 256), then
        # max(b, d) − d = max(b − d, 0). (In numpy: OpenCV's thread pool, woken for this, would keep
        # a core spinning after every frame.)
        headroom, below = room[part], down[part]
        out = np.minimum(out, headroom)
        out -= headroom
        out += np.uint8(255)
        np.maximum(out, below, out=out)
        out -= below
    return out


_BANK_MARGIN = 64
_BANKS: dict[tuple, tuple[NDArray[np.uint8], NDArray[np.uint8]]] = {}
_BANKS_LOCK = threading.Lock()


def _noise_bank(shape: tuple[int, ...], sigma: float) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Four frames' worth of rounded Gaussian noise n (and a margin) in 8 bits: 255 − max(n, 0) and
    max(−n, 0) (adding it is a few uint8 operations that cannot overflow)."""
    key = (shape, sigma)
    with _BANKS_LOCK:
        bank = _BANKS.get(key)
        if bank is None:
            rng = np.random.default_rng(12345)
            full = (4, shape[0] + _BANK_MARGIN, shape[1] + _BANK_MARGIN) + tuple(shape[2:])
            noise = np.round(rng.normal(0.0, sigma, size=full))
            bank = (255 - np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8))
            if len(_BANKS) > 4:
                _BANKS.clear()
            _BANKS[key] = bank
    return bank
