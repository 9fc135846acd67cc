"""Filter consistency: the normalised innovation squared (NIS) and its chi-square bounds.

For a filter whose noise model is right, each innovation ν (dim m) with covariance S gives
NIS = νᵀ S⁻¹ ν ~ χ²(m), and the sum over a window of N independent steps ~ χ²(N·m)
(Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking*, §5.4).
The window mean above its upper bound says the filter is over-confident (process or
measurement noise too small, or a model error such as unmodelled platform motion); below the
lower bound says the noise is set too large (the filter is sluggish for no reason).
This is what lets the console flag a wrong noise model — the thesis could only compare with
the Microscribe after the fact.
"""

from __future__ import annotations

import functools

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import chi2

from core.validation import as_array, as_finite_scalar

__all__ = ["nis", "nis_bounds", "NisStatus", "NisMonitor"]


def nis(innovation: ArrayLike, innovation_cov: ArrayLike) -> float:
    """νᵀ S⁻¹ ν for an (m,) or (m, 1) innovation and its (m, m) covariance."""
    nu = np.asarray(innovation, dtype=np.float64).reshape(-1)
    nu = as_array("innovation", nu, (None,))
    S = as_array("innovation_cov", innovation_cov, (len(nu), len(nu)))
    return float(nu @ np.linalg.solve(S, nu))


def nis_bounds(dim_z: int, window: int, *, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the window-mean NIS: χ²(N·m) quantiles / N."""
    if int(dim_z) != dim_z or dim_z < 1:
        raise ValueError(f"dim_z: expected a positive integer, got {dim_z!r}")
    if int(window) != window or window < 1:
        raise ValueError(f"window: expected a positive integer, got {window!r}")
    c = as_finite_scalar("confidence", confidence)
    if not 0 < c < 1:
        raise ValueError(f"confidence: must be in (0, 1), got {c}")
    return _chi2_window_bounds(int(dim_z) * int(window), int(window), c)


@functools.lru_cache(maxsize=4096)
def _chi2_window_bounds(dof: int, window: int, confidence: float) -> tuple[float, float]:
    # scipy's ppf costs ~0.2–1 ms a call, and every filter asks for the same few (dof, window) pairs again and again
    tail = (1 - confidence) / 2
    return float(chi2.ppf(tail, dof) / window), float(chi2.ppf(1 - tail, dof) / window)


@dataclass(frozen=True)
class NisStatus:
    """The state of the window: `verdict` is 'consistent', 'overconfident' (NIS too large:
    noise model too small) or 'underconfident' (NIS too small: noise model too large), or
    'warming_up' before the window is full. mean_nis is per step; expected = mean dim_z."""

    verdict: Literal["warming_up", "consistent", "overconfident", "underconfident"]
    mean_nis: float
    expected: float
    lower: float
    upper: float
    samples: int


class NisMonitor:
    """A sliding window of NIS values with chi-square bounds.

    Steps may have different dimensions (teats unseen on some steps); the bounds use the
    summed degrees of freedom of the steps in the window.
    """

    def __init__(self, *, window: int = 20, confidence: float = 0.95) -> None:
        nis_bounds(1, window, confidence=confidence)  # validates both
        self.window = int(window)
        self.confidence = float(confidence)
        self._values: deque[tuple[float, int]] = deque(maxlen=self.window)

    def add(self, nis_value: float, dim_z: int) -> NisStatus:
        value = as_finite_scalar("nis_value", nis_value)
        if value < 0:
            raise ValueError(f"nis_value: must be >= 0, got {value}")
        if int(dim_z) != dim_z or dim_z < 1:
            raise ValueError(f"dim_z: expected a positive integer, got {dim_z!r}")
        self._values.append((value, int(dim_z)))
        return self.status()

    def status(self) -> NisStatus:
        n = len(self._values)
        if n == 0:
            return NisStatus("warming_up", float("nan"), float("nan"), float("nan"), float("nan"), 0)
        total = sum(v for v, _ in self._values)
        dof = sum(d for _, d in self._values)
        lower, upper = _chi2_window_bounds(dof, n, self.confidence)  # cached: a live tracker asks every frame
        mean = total / n
        if n < self.window:
            verdict = "warming_up"
        elif mean > upper:
            verdict = "overconfident"
        elif mean < lower:
            verdict = "underconfident"
        else:
            verdict = "consistent"
        return NisStatus(verdict, mean, dof / n, float(lower), float(upper), n)
