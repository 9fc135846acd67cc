"""Compositing patches by depth, and redrawing only what changed since the previous frame.

A patch is one primitive's cast over its screen-space box: depth t (inf where it misses) and grey
level. Compositing draws it where t − bias is nearer than what is there (strictly: of two equally
near, the first drawn stays), in the scene's order.

`FrameCompositor` keeps the last frame. A pixel's value depends only on the base layer and the
sequence of patches covering it, so a pixel covered by no patch that appeared, disappeared or
changed since the last frame — the same primitives in the same order, compared by value — keeps
its value. Only the boxes of those patches (the *dirty* boxes) are restored from the base and
composited again, with every patch that reaches into them, in order; the result is the same as
compositing the whole frame anew. `blur` does the same for the lens blur: a Gaussian of radius k
changes only within k pixels of a dirty box, and is computed there from the pixels around it
(OpenCV's 8-bit Gaussian is exact integer arithmetic, so a part of the image blurs to the same
values as the whole; gauss.blur_part computes it in numpy, bit for bit,
tests/drivers/sim/test_render_fast_path.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.sim.render.bounds import Region
from drivers.sim.render.gauss import blur_part

Box = tuple[int, int, int, int]  # v0, v1, u0, u1


class Patch(NamedTuple):
    """One primitive's cast: depth (inf where it misses) and grey level over `region` (full res)."""

    region: Region
    t: NDArray[np.float32]
    grey: NDArray[np.uint8]
    bias: float


def composite(image: NDArray[np.uint8], depth: NDArray[np.float32], patch: Patch, box: Box | None = None) -> None:
    """Draw `patch` (only inside `box`, if given) where it is nearer than `depth`."""
    r = patch.region
    v0, v1, u0, u1 = (r.v0, r.v1, r.u0, r.u1) if box is None else _intersect((r.v0, r.v1, r.u0, r.u1), box)
    if v0 >= v1 or u0 >= u1:
        return
    t = patch.t[v0 - r.v0:v1 - r.v0, u0 - r.u0:u1 - r.u0]
    behind = depth[v0:v1, u0:u1]
    front = (t - np.float32(patch.bias)) < behind if patch.bias else t < behind
    np.copyto(image[v0:v1, u0:u1], patch.grey[v0 - r.v0:v1 - r.v0, u0 - r.u0:u1 - r.u0], where=front)
    np.copyto(behind, t, where=front)


def expand(samples: NDArray, shape: tuple[int, int]) -> NDArray:
    """Each sample of a step-2 grid over its 2×2 block of pixels, cropped to `shape`."""
    h, w = shape
    out = np.empty(shape, samples.dtype)
    for dv in (0, 1):
        for du in (0, 1):
            out[dv::2, du::2] = samples[:(h - dv + 1) // 2, :(w - du + 1) // 2]
    return out


def prim_key(prim: Any, context: tuple) -> tuple | None:
    """A primitive's value (every field, arrays by their bytes) for recognising it in the next frame;
    None if a field has no value equality (e.g. a texture given as a plain function)."""
    if not dataclasses.is_dataclass(prim):
        return None
    parts: list = [type(prim), context]
    for f in dataclasses.fields(prim):
        value = getattr(prim, f.name)
        if isinstance(value, np.ndarray):
            parts.append((value.dtype.str, value.shape, value.tobytes()))
        elif value is None or isinstance(value, (bool, int, float, str, tuple)):
            parts.append(value)
        elif (dataclasses.is_dataclass(value) and value.__dataclass_params__.frozen
              and value.__dataclass_params__.eq):
            parts.append(value)
        else:
            return None
    return tuple(parts)


class FrameCompositor:
    """The last frame composited onto a base layer: its image and depth buffers and its patches."""

    def __init__(self) -> None:
        self.image: NDArray[np.uint8] | None = None
        self.depth: NDArray[np.float32] | None = None
        self._base: Any = None
        self._entries: list[tuple[tuple | None, Patch | None]] = []
        self._by_key: dict[tuple, Patch | None] = {}
        self._serial = 0           # frames composited
        self._blurred: tuple[int, float, NDArray[np.uint8]] | None = None  # (serial, sigma, image)
        self._dirty: list[Box] | None = None  # of the last frame; None: all of it

    def cached(self, key: tuple | None) -> tuple[bool, Patch | None]:
        """(whether the last frame had the primitive with this key, its patch — None if off-screen)."""
        if key is None or key not in self._by_key:
            return False, None
        return True, self._by_key[key]

    def compose(self, base: tuple[NDArray[np.uint8], NDArray[np.float32]], base_key: Any,
                entries: Sequence[tuple[tuple | None, Patch | None]]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """This frame: `entries` (key, patch) in drawing order over `base` (image, depth), identified
        by `base_key`. Returns the compositor's own buffers (valid until the next call)."""
        base_image, base_depth = base
        self._serial += 1
        dirty = None if (self.image is None or self._base != base_key) else self._changed(entries)
        if self.image is None:
            self.image, self.depth = np.empty_like(base_image), np.empty_like(base_depth)
        if dirty is None:
            np.copyto(self.image, base_image)
            np.copyto(self.depth, base_depth)
            for _, patch in entries:
                if patch is not None:
                    composite(self.image, self.depth, patch)
        else:
            for box in dirty:
                v0, v1, u0, u1 = box
                self.image[v0:v1, u0:u1] = base_image[v0:v1, u0:u1]
                self.depth[v0:v1, u0:u1] = base_depth[v0:v1, u0:u1]
                for _, patch in entries:
                    if patch is not None:
                        composite(self.image, self.depth, patch, box)
        self._base = base_key
        self._entries = list(entries)
        self._by_key = {k: p for k, p in entries if k is not None}
        self._dirty = dirty
        return self.image, self.depth

    def owns(self, array: NDArray) -> bool:
        """Whether `array` is one of the compositor's buffers (to be copied before it is handed out)."""
        return array is self.image or array is self.depth or (self._blurred is not None and array is self._blurred[2])

    def blur(self, sigma: float) -> NDArray[np.uint8]:
        """The Gaussian blur of the last composed image (the compositor's own buffer)."""
        previous = self._blurred
        if previous is None or previous[0] != self._serial - 1 or previous[1] != sigma or self._dirty is None:
            blurred = cv2.GaussianBlur(self.image, (0, 0), sigma)
        else:
            blurred = previous[2]
            h, w = self.image.shape
            k = int(np.ceil(4.0 * sigma)) + 1  # ≥ the radius of OpenCV's kernel for this σ
            for v0, v1, u0, u1 in self._dirty:
                o = (max(0, v0 - k), min(h, v1 + k), max(0, u0 - k), min(w, u1 + k))
                blurred[o[0]:o[1], o[2]:o[3]] = blur_part(self.image, o, sigma)  # no thread pool woken
        self._blurred = (self._serial, sigma, blurred)
        return blurred

    def _changed(self, entries: Sequence[tuple[tuple | None, Patch | None]]) -> list[Box] | None:
        """Dirty boxes between the last frame's patches and these; None if everything must be redrawn
        (a primitive without a key, or the unchanged ones drawn in another order)."""
        old = [(k, p) for k, p in self._entries if p is not None]
        new = [(k, p) for k, p in entries if p is not None]
        if any(k is None for k, _ in old) or any(k is None for k, _ in new):
            return None
        old_keys, new_keys = _occurrences(old), _occurrences(new)
        old_set, new_set = set(old_keys), set(new_keys)
        if [k for k in old_keys if k in new_set] != [k for k in new_keys if k in old_set]:
            return None
        boxes: list[Box] = []
        for items, keys, others in ((old, old_keys, new_set), (new, new_keys, old_set)):
            for (_, patch), key in zip(items, keys):
                if key not in others:
                    r = patch.region
                    _add_box(boxes, (r.v0, r.v1, r.u0, r.u1))
        return boxes


def _occurrences(items: list[tuple[tuple, Patch]]) -> list[tuple[tuple, int]]:
    """Each item's key and how many equal keys come before it (so duplicates stay distinct)."""
    seen: dict[tuple, int] = {}
    out = []
    for key, _ in items:
        n = seen.get(key, 0)
        seen[key] = n + 1
        out.append((key, n))
    return out


def _intersect(a: Box, b: Box) -> Box:
    return max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3])


def _area(b: Box) -> int:
    return max(0, b[1] - b[0]) * max(0, b[3] - b[2])


def _add_box(boxes: list[Box], box: Box) -> None:
    """Add `box`, merged with any box it mostly overlaps (when their union costs no more to redraw
    than both, the overlap twice)."""
    if _area(box) == 0:
        return
    for j, other in enumerate(boxes):
        union = (min(box[0], other[0]), max(box[1], other[1]), min(box[2], other[2]), max(box[3], other[3]))
        if _area(union) <= _area(box) + _area(other):
            boxes.pop(j)
            _add_box(boxes, union)
            return
    boxes.append(box)
