"""Boundary checks shared by every core function: shapes and finite values.

Each raises ValueError naming the argument and the expected shape, so an error from
deep inside numpy never reaches a user.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray


def as_array(name: str, value: ArrayLike, shape: Sequence[int | None]) -> NDArray[np.float64]:
    """Return `value` as a finite float64 array of `shape` (None = any length on that axis)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected numbers of shape {_shape_text(shape)}, got {value!r:.80}") from error
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        raise ValueError(f"{name}: expected shape {_shape_text(shape)}, got {array.shape}")
    if not np.isfinite(array).all():  # the method: np.all's dispatch costs more than the test on small arrays
        raise ValueError(f"{name}: contains NaN or infinity; every value must be finite")
    return array


def as_points(name: str, value: ArrayLike, count: int | None = None, dim: int = 3) -> NDArray[np.float64]:
    """An (N, dim) array of finite points; a single point of shape (dim,) is accepted as (1, dim)."""
    array = np.asarray(value, dtype=np.float64) if not isinstance(value, np.ndarray) else value
    if getattr(array, "ndim", None) == 1 and len(array) == dim and count in (None, 1):
        array = np.asarray(array, dtype=np.float64).reshape(1, dim)
    return as_array(name, array, (count, dim))


def as_transform(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """A finite 4×4 homogeneous transform with bottom row [0, 0, 0, 1]."""
    T = as_array(name, value, (4, 4))
    # np.allclose(T[3], [0, 0, 0, 1], atol=1e-12) written out: this runs at every simulated pose sample
    r0, r1, r2, r3 = T[3].tolist()
    if not (abs(r0) <= 1e-12 and abs(r1) <= 1e-12 and abs(r2) <= 1e-12 and abs(r3 - 1.0) <= 1e-12 + 1e-5):
        raise ValueError(f"{name}: the bottom row of a homogeneous transform must be [0, 0, 0, 1], got {T[3]}")
    return T


def as_finite_scalar(name: str, value: float, *, positive: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected a number, got {value!r}") from error
    if not math.isfinite(number):  # a Python float: math's test, not numpy's ufunc dispatch
        raise ValueError(f"{name}: must be finite, got {number}")
    if positive and number <= 0:
        raise ValueError(f"{name}: must be > 0, got {number}")
    return number


def _shape_text(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
