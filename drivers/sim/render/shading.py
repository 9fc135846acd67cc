"""Lambert + Blinn-Phong from one point light (no shadows: nothing occludes the lamp).

`shade` lights every hit point from the exact point light (the static lab); the per-primitive
fast paths light a whole teat, box face or quad from its centre's directions (`light_and_half`:
a teat spans < 2° of the lamp's and the eye's directions) and take n·l, n·h per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Lighting:
    """A point light (robot frame, mm) and the shading weights (0..1 of full scale)."""

    light_robot_mm: tuple[float, float, float] = (1500.0, 500.0, 200.0)
    ambient: float = 0.25
    diffuse: float = 0.75


def shade(d: NDArray, t: NDArray, normal: NDArray, albedo: NDArray, emission: NDArray, prim: Any,
          lighting: Lighting, light: NDArray) -> NDArray:
    """Per hit point (float64): a metal's highlight scales with its albedo; emission is added last."""
    points = t[:, None] * d
    to_light = light - points
    to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
    diffuse = np.clip(np.einsum("ij,ij->i", normal, to_light), 0.0, 1.0)
    value = 255.0 * albedo * (lighting.ambient + lighting.diffuse * diffuse)
    specular = getattr(prim, "specular", 0.0)
    if specular > 0.0:
        view = -points / np.linalg.norm(points, axis=1, keepdims=True)
        half = to_light + view
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        value += specular * albedo * np.clip(np.einsum("ij,ij->i", normal, half), 0.0, 1.0) ** prim.shininess
    return value + emission


def light_and_half(centre: NDArray, light: NDArray) -> tuple[NDArray, NDArray]:
    """Unit directions from `centre` to the light and the Blinn half-vector (camera at the origin)."""
    l_dir = light - centre
    l_dir = l_dir / np.linalg.norm(l_dir)
    view = -centre / np.linalg.norm(centre)
    h_dir = l_dir + view
    return l_dir, h_dir / np.linalg.norm(h_dir)


def shade_scalar(nl: NDArray, nh: NDArray, albedo: NDArray, prim: Any, lighting: Lighting) -> NDArray:
    """The same Lambert + Blinn-Phong as `shade`, from precomputed n·l and n·h."""
    value = 255.0 * albedo * (lighting.ambient + lighting.diffuse * np.clip(nl, 0.0, 1.0))
    specular = getattr(prim, "specular", 0.0)
    if specular > 0.0:
        value = value + specular * albedo * np.clip(nh, 0.0, 1.0) ** prim.shininess
    return value


def power(base: NDArray, exponent: float) -> NDArray:
    """base ** exponent; a whole exponent up to 64 by repeated squaring (a few multiplies per pixel
    instead of a pow), else np.power. `base` is ≥ 0 (a clipped n·h)."""
    k = int(exponent)
    if k != exponent or not 1 <= k <= 64:
        return np.power(base, base.dtype.type(exponent))
    result = None
    square = base
    while True:
        if k & 1:
            result = square.copy() if result is None else np.multiply(result, square, out=result)
        k >>= 1
        if not k:
            return result
        square = square * square
