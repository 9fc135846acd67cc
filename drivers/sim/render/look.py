"""What a parlour camera adds to the image: the exposure (a gain), light falling off across the view
(a vignette and a gradient, different per cow), and motion smear of parts that moved while the
shutter was open (a line blur along their image motion).

`ImageLook` is part of the Scene (a frozen value, so it pickles to the render worker); the lab's
scenes have none, so their images are what they were. The renderer (drivers/sim/render/renderer.py)
uses it in two places:

- the gain is applied to what is drawn, where it is drawn: once to the slowly changing layer
  (background, udder, legs) when that is cast, and to each dynamic primitive's patch when it is
  cast — so the renderer's incremental compositing and blurring work as in the lab, and a frame
  costs no full-image pass (the lens blur then acts on the exposed image: the gain map is smooth,
  so the order makes no visible difference);
- the smear is applied to the blurred image before the noise, per camera (it needs the camera's
  projection), and only where a part moved half a pixel or more during the exposure.

The gain map is kept per (image size, look) in 1.7 fixed point (≤ 2×) and applied in uint16.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.camera import CameraModel

MIN_SMEAR_PX = 0.5   # a part that moved less than this during the exposure is left sharp
MAX_SMEAR_PX = 40.0


@dataclass(frozen=True)
class Smear:
    """A part that moved during the exposure: a ball (centre, radius; robot frame, mm) around it and
    how far it moved while the shutter was open (robot frame, mm)."""

    centre_mm: tuple[float, float, float]
    radius_mm: float
    shift_mm: tuple[float, float, float]


@dataclass(frozen=True)
class ImageLook:
    exposure: float = 1.0                       # gain on the whole image (≤ 2)
    vignette: float = 0.0                       # the corners are this much darker (0..1)
    gradient: tuple[float, float] = (0.0, 0.0)  # gain change across the image's width, height
    smears: tuple[Smear, ...] = ()

    @property
    def gain_key(self) -> tuple:
        """What the gain depends on (cached layers and patches drawn under another gain are not reused)."""
        return (self.exposure, self.vignette, self.gradient)

    def expose(self, grey: NDArray[np.uint8], origin: tuple[int, int], shape: tuple[int, int]) -> None:
        """Apply the gain, in place, to `grey`: the part of an image of `shape` at origin (v0, u0)."""
        gain = _gain_map(shape, self.exposure, self.vignette, self.gradient)
        v0, u0 = origin
        h, w = grey.shape
        wide = grey.astype(np.uint16)
        wide *= gain[v0:v0 + h, u0:u0 + w]
        wide >>= np.uint16(7)
        np.minimum(wide, 255, out=wide)
        grey[...] = wide

    def smear(self, image: NDArray[np.uint8], camera: CameraModel, T_camera_robot: NDArray[np.float64]
              ) -> NDArray[np.uint8]:
        """`image` with the moving parts smeared (a new image), or `image` itself if nothing moved enough."""
        out = None
        for smear in self.smears:
            box = _smear_box(smear, camera, T_camera_robot, image.shape)
            if box is not None:
                out = image.copy() if out is None else out
                _line_blur(out, image, *box)
        return image if out is None else out


_GAINS: dict[tuple, NDArray[np.uint16]] = {}
_GAINS_LOCK = threading.Lock()


def _gain_map(shape: tuple[int, ...], exposure: float, vignette: float, gradient: tuple[float, float]
              ) -> NDArray[np.uint16]:
    key = (tuple(shape[:2]), exposure, vignette, gradient)
    with _GAINS_LOCK:
        gain = _GAINS.get(key)
    if gain is not None:
        return gain
    h, w = shape[:2]
    u = (np.arange(w) + 0.5) / w - 0.5
    v = (np.arange(h) + 0.5) / h - 0.5
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / 0.5
    field = exposure * (1.0 + gradient[0] * u[None, :] + gradient[1] * v[:, None]) * (1.0 - vignette * r2)
    gain = np.clip(np.round(field * 128.0), 0, 256).astype(np.uint16)
    gain.setflags(write=False)
    with _GAINS_LOCK:
        if len(_GAINS) >= 8:
            _GAINS.pop(next(iter(_GAINS)))
        _GAINS[key] = gain
    return gain


def _smear_box(smear: Smear, camera: CameraModel, T_camera_robot: NDArray[np.float64], shape: tuple[int, ...]
               ) -> tuple[int, int, int, int, NDArray[np.float64]] | None:
    """(v0, v1, u0, u1, motion (du, dv) px) of a part that moved ≥ MIN_SMEAR_PX in this camera, else None."""
    R, t = T_camera_robot[:3, :3], T_camera_robot[:3, 3]
    centre = R @ np.asarray(smear.centre_mm, float) + t
    if centre[2] <= smear.radius_mm + 1.0:
        return None
    shift = R @ np.asarray(smear.shift_mm, float)
    ends = camera.project(np.array([centre - shift / 2.0, centre + shift / 2.0]))
    motion = ends[1] - ends[0]
    length = float(np.hypot(*motion))
    if not np.isfinite(length) or length < MIN_SMEAR_PX:
        return None
    if length > MAX_SMEAR_PX:
        motion = motion * (MAX_SMEAR_PX / length)
        length = MAX_SMEAR_PX
    u, v = camera.project(centre[None, :])[0]
    reach = float(camera.fc.mean()) * smear.radius_mm / centre[2] + length
    h, w = shape[:2]
    v0, v1 = max(0, int(v - reach)), min(h, int(v + reach) + 1)
    u0, u1 = max(0, int(u - reach)), min(w, int(u + reach) + 1)
    if v0 >= v1 or u0 >= u1:
        return None
    return v0, v1, u0, u1, motion


def _line_blur(out: NDArray[np.uint8], image: NDArray[np.uint8], v0: int, v1: int, u0: int, u1: int,
               motion: NDArray[np.float64]) -> None:
    """out[box] = the mean of `image` shifted along the segment ±motion/2 (whole-pixel taps)."""
    h, w = image.shape[:2]
    taps = max(2, int(math.ceil(float(np.hypot(*motion)))) + 1)
    total = np.zeros((v1 - v0, u1 - u0), np.uint32)
    for k in range(taps):
        f = k / (taps - 1) - 0.5
        du, dv = int(round(f * motion[0])), int(round(f * motion[1]))
        rows = np.clip(np.arange(v0, v1) - dv, 0, h - 1)
        cols = np.clip(np.arange(u0, u1) - du, 0, w - 1)
        total += image[rows[:, None], cols[None, :]]
    out[v0:v1, u0:u1] = ((total + taps // 2) // taps).astype(np.uint8)
