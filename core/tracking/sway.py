"""Predicting an udder's sway across the blind rise: one sinusoid per axis, fitted to recent estimates.

Why: once its cup is under a teat, no camera below the udder sees the tip (the sensing limits in
ARCHITECTURE.md), and the rise from there to the capture height takes 1–1.5 s. A cow's standing
sway is slow and nearly periodic (a few mm over 3–7 s); a constant velocity carried over 1.5 s
misses it by 4–8 mm, more than a cup's capture radius. A sinusoid fitted to the last few seconds
of the tracker's estimates follows the turn of the sway instead (offline, herd sway, 15 Hz
samples with 0.1 mm noise, 1.5 s ahead: 4 s of history gives p95 0.6 mm, 6 s gives 0.2 mm,
against 7 mm for the constant velocity).

Per axis, v(t) = c + a·sin(ω(t − t_ref)) + b·cos(ω(t − t_ref)): for each trial period of a
log-spaced grid the three coefficients are the weighted least-squares solution. A few seconds of a
sway do not pin its period down: over 2 s of a 5 s sway, an 8 s sinusoid of twice the amplitude
fits as closely and predicts 1.5 s ahead millimetres apart. So the prediction is the average over
the trial periods, each weighted by how likely its residual makes it (exp(−Δχ²/2), the noise
taken from the best fit's residual, floored and widened for the tracker's correlated errors), and
its uncertainty is their spread plus each one's own coefficient uncertainty: an ambiguous period
shows as a wide prediction, refused by `max_predict_sigma_mm`. The best period, refined by a
parabola through its grid neighbours, is what the fit reports. The fit is refused
(`SwayFit.valid` False, the caller falls back to its constant-velocity model) when the samples
span too little of the period, the residual is not small, a straight line or a single step fits
as well (a drift; the cow moving), the prediction is too uncertain, or the fitted amplitude is not
a sway. Pure: arrays in, a fit out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["SwayFit", "fit_sway", "DEFAULT_PERIODS_S"]

# Trial periods (s): a standing cow's sway is 3–7 s in the herd model; the grid goes either side.
DEFAULT_PERIODS_S: NDArray[np.float64] = np.geomspace(2.0, 12.0, 180)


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
    # per axis, the trial periods the prediction averages over (module docstring): (periods (K,),
    # coefficients (K, 3), covariances (K, 3, 3), weights (K,) summing to 1); None: the one period above
    members: tuple[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], ...] | None = None

    @classmethod
    def stacked(cls, fits: list[SwayFit]) -> SwayFit:
        """One fit of D axes from per-axis fits of the same samples (valid when all are; the first refusal's why)."""
        if not fits:
            raise ValueError("fits: expected at least one fit")
        refused = [f for f in fits if not f.valid]
        cat = np.concatenate
        covs = None if any(f.coef_cov is None for f in fits) else cat([f.coef_cov for f in fits])
        members = None if any(f.members is None for f in fits) else tuple(m for f in fits for m in f.members or ())
        return cls(fits[0].t_ref_s, cat([f.offset_mm for f in fits]), cat([f.sin_mm for f in fits]),
                   cat([f.cos_mm for f in fits]), cat([f.period_s for f in fits]), cat([f.rms_mm for f in fits]),
                   min(f.span_s for f in fits), not refused, refused[0].why if refused else "", covs, members)

    @property
    def amplitude_mm(self) -> NDArray[np.float64]:
        return np.hypot(self.sin_mm, self.cos_mm)

    def predict_sigma_mm(self, t_s: float) -> NDArray[np.float64]:
        """(D,) 1σ of `predict_mm(t_s)`: the trial periods' spread and their coefficients' own uncertainty
        (without members, the coefficients' covariance at the one period)."""
        if self.members is not None:
            out = np.empty(len(self.members))
            for d, (periods, coef, cov, weight) in enumerate(self.members):
                a = _basis(float(t_s) - self.t_ref_s, periods)                          # (K, 3)
                values = np.einsum("ki,ki->k", a, coef)
                own = np.einsum("ki,kij,kj->k", a, cov, a)
                mean = float(weight @ values)
                out[d] = math.sqrt(max(float(weight @ ((values - mean) ** 2 + own)), 0.0))
            return out
        if self.coef_cov is None:
            return np.full(self.offset_mm.shape, math.inf)
        phase = 2.0 * math.pi * (float(t_s) - self.t_ref_s) / self.period_s
        a = np.stack([np.ones_like(phase), np.sin(phase), np.cos(phase)], axis=1)     # (D, 3)
        return np.sqrt(np.maximum(np.einsum("di,dij,dj->d", a, self.coef_cov, a), 0.0))

    def predict_mm(self, t_s: float) -> NDArray[np.float64]:
        """(D,) the displacement predicted at time t_s (same clock as the samples): the trial periods'
        weighted average (module docstring), or the one fitted period's curve."""
        if self.members is not None:
            return np.array([float(weight @ np.einsum("ki,ki->k", _basis(float(t_s) - self.t_ref_s, periods), coef))
                             for periods, coef, _cov, weight in self.members])
        phase = 2.0 * math.pi * (float(t_s) - self.t_ref_s) / self.period_s
        return self.offset_mm + self.sin_mm * np.sin(phase) + self.cos_mm * np.cos(phase)


def fit_sway(times_s: ArrayLike, values_mm: ArrayLike, *, weights: ArrayLike | None = None,
             periods_s: ArrayLike = DEFAULT_PERIODS_S, min_span_periods: float = 0.5,
             max_rms_mm: float = 0.6, max_amplitude_mm: float = 15.0,
             max_predict_sigma_mm: float = math.inf, check_ahead_s: float = 2.0,
             min_gain_over_line: float = 1.25, noise_floor_mm: float = 0.02,
             correlated_samples: float = 3.0) -> SwayFit:
    """Fit one sinusoid per column of `values_mm` (N, D) sampled at `times_s` (N,).

    weights (N,): each sample's weight (1/σ², any scale); None: equal. The fit is valid when the
    samples span at least `min_span_periods` of each axis's fitted period, each axis's weighted
    residual RMS is at most `max_rms_mm`, no amplitude exceeds `max_amplitude_mm`, and the prediction
    `check_ahead_s` past the newest sample is known to `max_predict_sigma_mm` (1σ from the coefficients'
    covariance: a clean track pins a sway down from less of its period than a noisy one), and a
    straight line's residual is at least `min_gain_over_line` times the sinusoid's (a drift or a still
    axis is not a sway: a long-period sinusoid would bend its extrapolation).

    The periods' likelihoods (module docstring) take the noise per sample as the best fit's residual
    RMS, at least `noise_floor_mm`, times √`correlated_samples` (a filtered track's errors persist
    over a few samples, so N samples hold about N / correlated_samples independent ones).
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

    residual, grid_coef, normal = _residuals(dt, v, w, periods)    # (P, D), (P, 3, D), (P, 3, 3)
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
    members = _members(periods, residual, grid_coef, normal, rms, float(np.sum(w)), t.size, noise_floor_mm,
                       correlated_samples)
    fit = SwayFit(t_ref, coef[:, 0], coef[:, 1], coef[:, 2], period, rms, span, True, "", covs, members)
    ahead = fit.predict_sigma_mm(t_ref + check_ahead_s)
    amplitude = fit.amplitude_mm
    line = _line_rms(dt, v, w)
    if np.any(line <= min_gain_over_line * rms):
        return _refused(fit, f"a straight line fits as well ({float(line.min()):.3f} mm against "
                             f"{float(rms[np.argmin(line / np.maximum(rms, 1e-12))]):.3f} mm): a drift or stillness, not a sway")
    step = _step_rms(v, w)
    if np.any((step <= rms) & (rms > noise_floor_mm)):   # (a fit within the noise floor is good whatever else is)
        d = int(np.argmin(step / np.maximum(rms, 1e-12)))
        return _refused(fit, f"a step fits as well ({float(step[d]):.3f} mm against {float(rms[d]):.3f} mm): "
                             "the udder moved, not a sway")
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
                   False, why, fit.coef_cov, fit.members)


MIN_MEMBER_WEIGHT = 1e-4   # trial periods less likely than this (after normalising) are left out of the average


def _members(periods: NDArray[np.float64], rss: NDArray[np.float64], coef: NDArray[np.float64],
             normal: NDArray[np.float64], rms_best: NDArray[np.float64], weight_sum: float, n: int,
             noise_floor_mm: float, correlated_samples: float
             ) -> tuple[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], ...]:
    """Per axis, the trial periods with their likelihood weights, coefficients and covariances (module docstring)."""
    out = []
    for d in range(rss.shape[1]):
        # χ² of each period with the noise per (weight-1) sample: the best residual, floored, widened
        noise2 = max(float(rms_best[d]) ** 2 * n / max(n - 4, 1), noise_floor_mm ** 2) * correlated_samples
        chi2 = (rss[:, d] - rss[:, d].min()) / (noise2 * weight_sum / n)
        likelihood = np.exp(-0.5 * chi2)
        likelihood /= likelihood.sum()
        keep = likelihood >= MIN_MEMBER_WEIGHT
        weight = likelihood[keep] / likelihood[keep].sum()
        variance = noise2 * weight_sum / n                                          # per unit weight
        # (the normals are ridged by _residuals: invertible)
        out.append((periods[keep].copy(), coef[keep, :, d].copy(), variance * np.linalg.inv(normal[keep]), weight))
    return tuple(out)


def _basis(dt_s: float, periods: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 3) the design row (1, sin, cos) at dt_s for each trial period."""
    phase = 2.0 * math.pi * dt_s / periods
    return np.stack([np.ones_like(phase), np.sin(phase), np.cos(phase)], axis=1)


def _line_rms(dt: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """(D,) weighted residual RMS of a straight line through each column."""
    a = np.stack([np.ones_like(dt), dt], axis=1)
    coef = np.linalg.lstsq(a.T @ (w[:, None] * a), a.T @ (w[:, None] * v), rcond=None)[0]
    return np.sqrt(np.sum(w[:, None] * (v - a @ coef) ** 2, axis=0) / np.sum(w))


def _step_rms(v: NDArray[np.float64], w: NDArray[np.float64], min_side: int = 3) -> NDArray[np.float64]:
    """(D,) weighted residual RMS of the best single step through each column (one level before a
    sample, another from it on; at least `min_side` samples each side), by cumulative sums."""
    n = v.shape[0]
    if n < 2 * min_side:
        return np.full(v.shape[1], math.inf)
    cw = np.cumsum(w)[:, None]
    cwv = np.cumsum(w[:, None] * v, axis=0)
    cwv2 = np.cumsum(w[:, None] * v * v, axis=0)
    k = np.arange(min_side - 1, n - min_side)                    # the last sample of the first level
    w1, s1, q1 = cw[k], cwv[k], cwv2[k]
    w2, s2, q2 = cw[-1] - w1, cwv[-1] - s1, cwv2[-1] - q1
    rss = (q1 - s1 ** 2 / w1) + (q2 - s2 ** 2 / w2)              # (K, D)
    return np.sqrt(np.maximum(rss.min(axis=0), 0.0) / float(cw[-1, 0]))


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
               periods: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Each trial period's fit, all periods in one batch: the weighted residual sums of squares (P, D),
    the coefficients (P, 3, D) and the normal matrices (P, 3, 3)."""
    omega = 2.0 * math.pi / periods                                          # (P,)
    # the normal equations from sums (each O(P·N)), on the samples less their weighted mean (its
    # offset is added back to the coefficients; the residuals are then differences of small numbers)
    mean = (w @ v) / np.sum(w)                                              # (D,)
    vc = v - mean
    sin, cos = np.sin(omega[:, None] * dt), np.cos(omega[:, None] * dt)      # (P, N)
    sw, cw = sin * w, cos * w
    normal = np.empty((periods.size, 3, 3))
    normal[:, 0, 0] = np.sum(w)
    normal[:, 0, 1] = normal[:, 1, 0] = sw.sum(axis=1)
    normal[:, 0, 2] = normal[:, 2, 0] = cw.sum(axis=1)
    normal[:, 1, 1] = np.einsum("pn,pn->p", sw, sin)
    normal[:, 2, 2] = np.einsum("pn,pn->p", cw, cos)
    normal[:, 1, 2] = normal[:, 2, 1] = np.einsum("pn,pn->p", sw, cos)
    rhs = np.stack([np.broadcast_to(w @ vc, (periods.size, v.shape[1])), sw @ vc, cw @ vc], axis=1)  # (P, 3, D)
    # a short window and a long period make the sine and the offset nearly collinear: a tiny ridge
    # keeps the solve finite there (that period's residual is then just not the smallest)
    ridged = normal + 1e-9 * np.eye(3)[None] * np.trace(normal, axis1=1, axis2=2)[:, None, None]
    coef = np.linalg.solve(ridged, rhs)                                      # (P, 3, D)
    rss = np.maximum(w @ (vc * vc) - np.einsum("pid,pid->pd", coef, rhs), 0.0)
    coef[:, 0, :] += mean
    return rss, coef, ridged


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
