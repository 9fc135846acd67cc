"""Predicting an udder's sway across the blind rise: one sinusoid per axis, fitted to recent estimates.

Why: once its cup is under a teat, no camera below the udder sees the tip (the sensing limits in
ARCHITECTURE.md), and the rise from there to the capture height takes 1–1.5 s. A cow's standing
sway is slow and nearly periodic (a few mm over 3–7 s); a constant velocity carried over 1.5 s
misses it by 4–8 mm, more than a cup's capture radius. A sinusoid fitted to the last few seconds
of the tracker's estimates follows the turn of the sway instead (offline, herd sway, 15 Hz
samples with 0.1 mm noise, 1.5 s ahead: 4 s of history gives p95 0.6 mm, 6 s gives 0.2 mm,
against 7 mm for the constant velocity).

Per axis, v(t) = c + a·sin(ω(t − t_ref)) + b·cos(ω(t − t_ref)): for each trial period of a
log-spaced grid the three coefficients are the weighted least-squares solution; the period with
the smallest residual is refined by a parabola through its neighbours on the grid. The fit is
refused (`SwayFit.valid` False, the caller falls back to its constant-velocity model) when the
samples span too little of the period, the residual is not small, or the fitted amplitude is not
a sway. Pure: arrays in, a fit out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["SwayFit", "fit_sway", "DEFAULT_PERIODS_S"]

# Trial periods (s): a standing cow's sway is 3–7 s in the herd model; the grid goes either side.
DEFAULT_PERIODS_S: NDArray[np.float64] = np.geomspace(2.0, 12.0, 90)


@dataclass(frozen=True)
class SwayFit:
    """Per axis (D,): offset, sine and cosine coefficients, period; `rms_mm` the weighted residual."""

    t_ref_s: float
    offset_mm: NDArray[np.float64]
    sin_mm: NDArray[np.float64]
    cos_mm: NDArray[np.float64]
    period_s: NDArray[np.float64]
    rms_mm: NDArray[np.float64]
    span_s: float
    valid: bool
    why: str = ""
    # (D, 3, 3) covariance of (offset, sine, cosine) at the fitted period, from the residual: how well
    # the samples pin the curve down (a short span of a long period leaves the three nearly collinear)
    coef_cov: NDArray[np.float64] | None = None

    @classmethod
    def stacked(cls, fits: list[SwayFit]) -> SwayFit:
        """One fit of D axes from per-axis fits of the same samples (valid when all are; the first refusal's why)."""
        if not fits:
            raise ValueError("fits: expected at least one fit")
        refused = [f for f in fits if not f.valid]
        cat = np.concatenate
        covs = None if any(f.coef_cov is None for f in fits) else cat([f.coef_cov for f in fits])
        return cls(fits[0].t_ref_s, cat([f.offset_mm for f in fits]), cat([f.sin_mm for f in fits]),
                   cat([f.cos_mm for f in fits]), cat([f.period_s for f in fits]), cat([f.rms_mm for f in fits]),
                   min(f.span_s for f in fits), not refused, refused[0].why if refused else "", covs)

    @property
    def amplitude_mm(self) -> NDArray[np.float64]:
        return np.hypot(self.sin_mm, self.cos_mm)

    def predict_sigma_mm(self, t_s: float) -> NDArray[np.float64]:
        """(D,) 1σ of `predict_mm(t_s)` from the coefficients' covariance (the period taken as fitted)."""
        if self.coef_cov is None:
            return np.full(self.offset_mm.shape, math.inf)
        phase = 2.0 * math.pi * (float(t_s) - self.t_ref_s) / self.period_s
        a = np.stack([np.ones_like(phase), np.sin(phase), np.cos(phase)], axis=1)     # (D, 3)
        return np.sqrt(np.maximum(np.einsum("di,dij,dj->d", a, self.coef_cov, a), 0.0))

    def predict_mm(self, t_s: float) -> NDArray[np.float64]:
        """(D,) the fitted displacement at time t_s (same clock as the samples)."""
        phase = 2.0 * math.pi * (float(t_s) - self.t_ref_s) / self.period_s
        return self.offset_mm + self.sin_mm * np.sin(phase) + self.cos_mm * np.cos(phase)


def fit_sway(times_s: ArrayLike, values_mm: ArrayLike, *, weights: ArrayLike | None = None,
             periods_s: ArrayLike = DEFAULT_PERIODS_S, min_span_periods: float = 0.5,
             max_rms_mm: float = 0.6, max_amplitude_mm: float = 15.0,
             max_predict_sigma_mm: float = math.inf, check_ahead_s: float = 2.0,
             min_gain_over_line: float = 1.25) -> SwayFit:
    """Fit one sinusoid per column of `values_mm` (N, D) sampled at `times_s` (N,).

    weights (N,): each sample's weight (1/σ², any scale); None: equal. The fit is valid when the
    samples span at least `min_span_periods` of each axis's fitted period, each axis's weighted
    residual RMS is at most `max_rms_mm`, no amplitude exceeds `max_amplitude_mm`, and the prediction
    `check_ahead_s` past the newest sample is known to `max_predict_sigma_mm` (1σ from the coefficients'
    covariance: a clean track pins a sway down from less of its period than a noisy one), and a
    straight line's residual is at least `min_gain_over_line` times the sinusoid's (a drift or a still
    axis is not a sway: a long-period sinusoid would bend its extrapolation).
    """
    t = np.asarray(times_s, dtype=float).reshape(-1)
    v = np.asarray(values_mm, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] != t.shape[0]:
        raise ValueError(f"values_mm: expected ({t.shape[0]}, D) samples, got shape {np.shape(values_mm)}")
    periods = np.asarray(periods_s, dtype=float).reshape(-1)
    if periods.size < 3 or np.any(~np.isfinite(periods)) or np.any(periods <= 0):
        raise ValueError("periods_s: expected at least three finite periods > 0 s")
    periods = np.sort(periods)
    w = np.ones_like(t) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != t.shape or np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights: expected one finite weight ≥ 0 per sample")
    n_axes = v.shape[1]
    nothing = SwayFit(float(t[-1]) if t.size else 0.0, np.zeros(n_axes), np.zeros(n_axes), np.zeros(n_axes),
                      np.full(n_axes, math.inf), np.full(n_axes, math.inf), 0.0, False)
    usable = np.isfinite(t) & np.all(np.isfinite(v), axis=1) & (w > 0)
    t, v, w = t[usable], v[usable], w[usable]
    if t.size < 8:
        return _refused(nothing, "fewer than 8 samples")
    t_ref = float(t.max())
    span = float(t.max() - t.min())
    dt = t - t_ref
    w = w / w.mean()

    residual = _residuals(dt, v, w, periods)            # (P, D)
    best = np.argmin(residual, axis=0)                  # (D,)
    period = np.empty(n_axes)
    for d in range(n_axes):
        period[d] = _refine(periods, residual[:, d], int(best[d]))
    coef = np.stack([_solve(dt, v[:, d], w, period[d]) for d in range(n_axes)])  # (D, 3)
    fitted = np.stack([_design(dt, period[d]) @ coef[d] for d in range(n_axes)], axis=1)
    rms = np.sqrt(np.sum(w[:, None] * (v - fitted) ** 2, axis=0) / np.sum(w))
    dof = max(t.size - 4, 1)  # three coefficients and the period
    covs = np.stack([_coef_cov(dt, w, period[d], float(np.sum(w * (v[:, d] - fitted[:, d]) ** 2)) / dof)
                     for d in range(n_axes)])
    fit = SwayFit(t_ref, coef[:, 0], coef[:, 1], coef[:, 2], period, rms, span, True, "", covs)
    ahead = fit.predict_sigma_mm(t_ref + check_ahead_s)
    amplitude = fit.amplitude_mm
    line = _line_rms(dt, v, w)
    if np.any(line <= min_gain_over_line * rms):
        return _refused(fit, f"a straight line fits as well ({float(line.min()):.3f} mm against "
                             f"{float(rms[np.argmin(line / np.maximum(rms, 1e-12))]):.3f} mm): a drift or stillness, not a sway")
    if np.any(ahead > max_predict_sigma_mm):
        return _refused(fit, f"the prediction {check_ahead_s:g} s ahead is uncertain by {float(ahead.max()):.2f} mm "
                             f"(over {max_predict_sigma_mm} mm): too little of the sway seen")
    if np.any(span < min_span_periods * period):
        return _refused(fit, f"the samples span {span:.1f} s, under {min_span_periods} of a period")
    if np.any(rms > max_rms_mm):
        return _refused(fit, f"residual {float(rms.max()):.2f} mm over {max_rms_mm} mm: not a sway")
    if np.any(amplitude > max_amplitude_mm):
        return _refused(fit, f"amplitude {float(amplitude.max()):.1f} mm over {max_amplitude_mm} mm")
    return fit


def _refused(fit: SwayFit, why: str) -> SwayFit:
    return SwayFit(fit.t_ref_s, fit.offset_mm, fit.sin_mm, fit.cos_mm, fit.period_s, fit.rms_mm, fit.span_s,
                   False, why, fit.coef_cov)


def _line_rms(dt: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """(D,) weighted residual RMS of a straight line through each column."""
    a = np.stack([np.ones_like(dt), dt], axis=1)
    coef = np.linalg.lstsq(a.T @ (w[:, None] * a), a.T @ (w[:, None] * v), rcond=None)[0]
    return np.sqrt(np.sum(w[:, None] * (v - a @ coef) ** 2, axis=0) / np.sum(w))


def _coef_cov(dt: NDArray[np.float64], w: NDArray[np.float64], period_s: float, variance: float) -> NDArray[np.float64]:
    a = _design(dt, period_s)
    return variance * np.linalg.pinv(a.T @ (w[:, None] * a))


def _design(dt: NDArray[np.float64], period_s: float) -> NDArray[np.float64]:
    omega = 2.0 * math.pi / period_s
    return np.stack([np.ones_like(dt), np.sin(omega * dt), np.cos(omega * dt)], axis=1)


def _solve(dt: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64], period_s: float) -> NDArray[np.float64]:
    a = _design(dt, period_s)
    normal = a.T @ (w[:, None] * a)
    return np.linalg.lstsq(normal, a.T @ (w * v), rcond=None)[0]


def _residuals(dt: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
               periods: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P, D) weighted residual sum of squares of each trial period's fit, all periods in one batch."""
    omega = 2.0 * math.pi / periods                                          # (P,)
    a = np.stack([np.ones((periods.size, dt.size)), np.sin(omega[:, None] * dt), np.cos(omega[:, None] * dt)],
                 axis=2)                                                     # (P, N, 3)
    aw = a * w[None, :, None]
    normal = np.einsum("pni,pnj->pij", aw, a)                                # (P, 3, 3)
    rhs = np.einsum("pni,nd->pid", aw, v)                                    # (P, 3, D)
    # a short window and a long period make the sine and the offset nearly collinear: a tiny ridge
    # keeps the solve finite there (that period's residual is then just not the smallest)
    normal = normal + 1e-9 * np.eye(3)[None] * np.trace(normal, axis1=1, axis2=2)[:, None, None]
    coef = np.linalg.solve(normal, rhs)                                      # (P, 3, D)
    fitted = np.einsum("pni,pid->pnd", a, coef)                              # (P, N, D)
    return np.einsum("n,pnd->pd", w, (v[None] - fitted) ** 2)


def _refine(periods: NDArray[np.float64], residual: NDArray[np.float64], k: int) -> float:
    """The period at the vertex of the parabola through the grid's best point and its neighbours
    (in log period, where the grid is even), or the grid point at an end of the grid."""
    if k == 0 or k == periods.size - 1:
        return float(periods[k])
    x = np.log(periods[k - 1:k + 2])
    y = residual[k - 1:k + 2]
    denominator = (x[0] - x[1]) * (x[0] - x[2]) * (x[1] - x[2])
    if abs(denominator) < 1e-15:
        return float(periods[k])
    a = (x[2] * (y[1] - y[0]) + x[1] * (y[0] - y[2]) + x[0] * (y[2] - y[1])) / denominator
    b = (x[2] ** 2 * (y[0] - y[1]) + x[1] ** 2 * (y[2] - y[0]) + x[0] ** 2 * (y[1] - y[2])) / denominator
    if a <= 0:
        return float(periods[k])
    vertex = -b / (2 * a)
    return float(np.exp(np.clip(vertex, x[0], x[2])))
