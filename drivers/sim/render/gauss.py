"""OpenCV's 8-bit Gaussian blur, bit for bit, in numpy — for the small parts of a frame re-blurred.

Each call into OpenCV wakes its thread pool, and the pool's workers keep spinning for a while after
the call returns: for a few small blurs a frame that costs more CPU than the blurs themselves
(about a millisecond per call on an idle core). For 8-bit images cv2.GaussianBlur is exact integer
arithmetic — a symmetric kernel of ksize = round(6σ + 1) | 1 taps in 8-bit fixed point summing to
256, a horizontal pass into 16 bits, a vertical pass into 32 bits rounded back to 8 bits, borders
reflected without repeating the edge (BORDER_REFLECT_101) — so `blur_u8` and `blur_part` (the
blur of a box of an image, from the pixels around it) can do the same here.
Its kernel is made the way OpenCV makes it (the Gaussian's taps, normalised, then to fixed point
with the rounding error carried from tap to tap) and checked once per σ against cv2.GaussianBlur
on a random image; if they ever differ, `blur_u8` calls OpenCV instead (a right image either way).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
from numpy.typing import NDArray

ONE = 256  # 1.0 in the kernel's fixed point


@functools.lru_cache(maxsize=16)
def kernel(sigma: float) -> tuple[int, ...] | None:
    """The fixed-point taps OpenCV uses for σ (ksize taps), or None if they do not reproduce cv2."""
    size = int(np.rint(sigma * 6.0 + 1.0)) | 1
    half = size // 2
    if sigma <= 0.0 or size < 3:
        return None
    taps = [math.exp(-((i - half) ** 2) / (2.0 * sigma * sigma)) for i in range(half)]
    total = 2.0 * sum(taps) + 1.0
    fixed, carried = [], 0.0
    for tap in taps:
        exact = tap / total * ONE + carried
        value = int(np.rint(exact))
        carried = exact - value
        fixed.append(value)
    result = (*fixed, ONE - 2 * sum(fixed), *reversed(fixed))
    if min(result) < 0:
        return None
    probe = np.random.default_rng(size).integers(0, 256, size=(37, 53)).astype(np.uint8)
    probe[:5], probe[-4:, :9] = 255, 0
    if not np.array_equal(_blur(np.pad(probe, half, mode="reflect"), result), cv2.GaussianBlur(probe, (0, 0), sigma)):
        return None
    return result


def blur_u8(image: NDArray[np.uint8], sigma: float) -> NDArray[np.uint8]:
    """cv2.GaussianBlur(image, (0, 0), sigma) for a 2-D uint8 image (its borders reflected)."""
    taps = kernel(float(sigma))
    if taps is None or min(image.shape) <= len(taps) // 2:
        return cv2.GaussianBlur(image, (0, 0), sigma)
    r = len(taps) // 2
    return _blur(np.pad(image, r, mode="reflect"), taps)


def blur_part(image: NDArray[np.uint8], box: tuple[int, int, int, int], sigma: float) -> NDArray[np.uint8]:
    """cv2.GaussianBlur(image, (0, 0), sigma)[v0:v1, u0:u1] for box = (v0, v1, u0, u1), computed from
    the pixels around the box only."""
    v0, v1, u0, u1 = box
    h, w = image.shape
    taps = kernel(float(sigma))
    r = 0 if taps is None else len(taps) // 2
    if taps is None or min(h, w) <= r:
        k = int(np.ceil(4.0 * sigma)) + 1  # ≥ OpenCV's kernel radius
        a0, a1, b0, b1 = max(0, v0 - k), min(h, v1 + k), max(0, u0 - k), min(w, u1 + k)
        return cv2.GaussianBlur(image[a0:a1, b0:b1], (0, 0), sigma)[v0 - a0:v1 - a0, u0 - b0:u1 - b0]
    a0, a1, b0, b1 = max(0, v0 - r), min(h, v1 + r), max(0, u0 - r), min(w, u1 + r)
    part = image[a0:a1, b0:b1]
    pads = ((a0 - (v0 - r), (v1 + r) - a1), (b0 - (u0 - r), (u1 + r) - b1))
    if any(pads[0]) or any(pads[1]):  # at the image's border: reflected there, as OpenCV does
        part = np.pad(part, pads, mode="reflect")
    return _blur(part, taps)


def _blur(padded: NDArray[np.uint8], taps: tuple[int, ...]) -> NDArray[np.uint8]:
    """The blur of the interior of `padded` (an image with len(taps) // 2 pixels of border around)."""
    r = len(taps) // 2
    h, w = padded.shape[0] - 2 * r, padded.shape[1] - 2 * r
    padded = padded.astype(np.uint16)
    # horizontal: ≤ 255·256 in 16 bits (every partial sum too: the taps are ≥ 0 and sum to 256)
    across = padded[:, r:r + w] * np.uint16(taps[r])
    for i in range(r):
        pair = padded[:, i:i + w] + padded[:, 2 * r - i:2 * r - i + w]
        pair *= np.uint16(taps[i])
        across += pair
    across = across.astype(np.uint32)
    down = across[r:r + h] * np.uint32(taps[r])
    for i in range(r):
        pair = across[i:i + h] + across[2 * r - i:2 * r - i + h]
        pair *= np.uint32(taps[i])
        down += pair
    down += np.uint32(1 << 15)
    down >>= np.uint32(16)
    return down.astype(np.uint8)
