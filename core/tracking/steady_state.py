"""Steady-state Kalman gains two ways (thesis §4.4.2, eq. 4.20–4.21, Table 4.1, Fig. 4.7), and why
the thesis found both disappointing.

- `dare_gains`: the estimator Riccati equation (eq. 4.20) solved by scipy's
  `solve_discrete_are(Aᵀ, Cᵀ, process_cov, measurement_cov)` — the *transposed* (dual) call.
- `run_in_gains`: Tzafestas's initialisation phase — iterate the time-variant covariance
  recursion (eq. 4.14–4.17; it does not depend on the data) and keep the last gain.
- `SteadyStateFilter`: a filter that applies one fixed gain from the first step.
- `fixed_gain_error_cov`: the error covariance such a filter settles to on given noise — what a
  gain really achieves, whichever covariances it was computed from (Table 5.8's σ at steady state).

Why both were disappointing (reproduced by tests from the thesis's own numbers: σ = 1e-7
mm/s², measurement σ = 0.2 mm, dt = 1, P₀ = I):

1. The thesis's "Newland/Gray" covariance of Table 4.1, [[7.07e-12, 1e-8], [1e-8, 2.83e-5]],
   is exactly `solve_discrete_are(A, B, (Bσ)(Bσ)ᵀ, 0.04)`: Matlab's dare(A, B, Q, R) called,
   as the text says, with "the A, B, Q and R matrices" — the *control* Riccati equation with
   the process-input B, not the estimator's dual dare(Aᵀ, Cᵀ, …). That matrix is not an
   estimate covariance at all. The true steady state for those numbers is
   P∞⁻ = [[4.0e-5, 2.0e-8], [2.0e-8, 2.0e-11]], K∞ = [9.995e-4, 5.0e-7].
2. The "Tzafestas" gains of Table 4.1, K = [0.004, 6.02e-6] with P = [[1.6e-4, 2.4e-7], …]
   (the thesis prints 1.6e-3), are the time-variant filter after 1000 steps, not a steady
   state: with near-zero process noise the filter is a growing-memory least-squares line fit
   whose position gain falls like ≈ 4/k (0.0394 after 100 steps — eq. 4.19 — and 0.004 after
   1000). It would reach K∞ only after several thousand steps; there is no meaningful steady
   state on the time scale of one milking.
3. Whichever gain is used, a *fixed* small gain from the first step discards what the
   time-variant filter knows at the start — that the two-point initial estimate is poor. The
   error of that initial estimate (a velocity from two points 1 mm apart) then decays only
   with the closed-loop poles of (I − K C) A, a complex pair at |z| ≈ 1 − K₁/2: a time
   constant of ≈ 2/K₁ ≈ 500 steps for K₁ = 0.004, and underdamped. Within a 100-step run the
   initial velocity error is integrated, not corrected: overshoots "of varying magnitude and
   sign" (the sign of the random initial error), exactly Fig. 4.7, and the thesis's own
   diagnosis — "typical of values of the estimate covariance that are too low".
The steady-state filter is only worth having after the time-variant one has converged, i.e.
as a computational shortcut, and there is no computational need for one here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array

__all__ = ["SteadyStateGains", "dare_gains", "run_in_gains", "closed_loop_poles", "fixed_gain_error_cov",
           "SteadyStateFilter"]


@dataclass(frozen=True)
class SteadyStateGains:
    """K (n, m) gain; P_prior (n, n) a-priori and P_post (n, n) a-posteriori covariance;
    steps: iterations used (0 for the Riccati solution)."""

    K: NDArray[np.float64]
    P_prior: NDArray[np.float64]
    P_post: NDArray[np.float64]
    steps: int = 0


def _system(A, C, process_cov, measurement_cov):
    A = as_array("A", A, (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A: expected a square matrix, got {A.shape}")
    C = as_array("C", C, (None, n))
    m = C.shape[0]
    Q = as_array("process_cov", process_cov, (n, n))
    R = as_array("measurement_cov", measurement_cov, (m, m))
    return A, C, Q, R


def _gain(P_prior, C, R):
    S = C @ P_prior @ C.T + R
    return np.linalg.solve(S.T, (P_prior @ C.T).T).T


def dare_gains(A: ArrayLike, C: ArrayLike, process_cov: ArrayLike, measurement_cov: ArrayLike) -> SteadyStateGains:
    """Steady state by eq. 4.20–4.21: P = A P Aᵀ − A P Cᵀ(C P Cᵀ + R)⁻¹ C P Aᵀ + Q, K = P Cᵀ(C P Cᵀ + R)⁻¹.

    Solved as scipy's control-form DARE on the dual system (Aᵀ, Cᵀ) — the estimator equation.
    """
    A, C, Q, R = _system(A, C, process_cov, measurement_cov)
    try:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise ValueError(f"process_cov: the Riccati equation has no stabilising solution ({error})") from None
    P = 0.5 * (P + P.T)
    K = _gain(P, C, R)
    P_post = (np.eye(len(A)) - K @ C) @ P
    return SteadyStateGains(K, P, 0.5 * (P_post + P_post.T), 0)


def run_in_gains(
    A: ArrayLike,
    C: ArrayLike,
    process_cov: ArrayLike,
    measurement_cov: ArrayLike,
    initial_cov: ArrayLike,
    steps: int,
) -> SteadyStateGains:
    """Tzafestas's run-in: the time-variant recursion eq. 4.14, 4.15, 4.17 from P₀, `steps` times.

    The gains do not depend on the measurements, so no data is needed.
    """
    A, C, Q, R = _system(A, C, process_cov, measurement_cov)
    P = as_array("initial_cov", initial_cov, A.shape)
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps: expected a positive integer, got {steps!r}")
    I = np.eye(len(A))
    for _ in range(int(steps)):
        P_prior = A @ P @ A.T + Q
        K = _gain(P_prior, C, R)
        I_KC = I - K @ C
        P = I_KC @ P_prior @ I_KC.T + K @ R @ K.T  # Joseph form: stays symmetric and PSD
    return SteadyStateGains(K, P_prior, P, int(steps))


def closed_loop_poles(A: ArrayLike, C: ArrayLike, K: ArrayLike) -> NDArray[np.complex128]:
    """Eigenvalues of (I − K C) A: how a fixed-gain filter forgets its initial error.

    A pole at radius r forgets with a time constant of −1/ln r steps; a complex pair overshoots.
    """
    A = as_array("A", A, (None, None))
    C = as_array("C", C, (None, A.shape[0]))
    K = as_array("K", K, (A.shape[0], C.shape[0]))
    return np.linalg.eigvals((np.eye(len(A)) - K @ C) @ A)


def fixed_gain_error_cov(
    A: ArrayLike, C: ArrayLike, K: ArrayLike, measurement_cov: ArrayLike, process_cov: ArrayLike | None = None
) -> NDArray[np.float64]:
    """(n, n) steady covariance of the error x − x̂ of the fixed-gain filter x̂⁺ = A x̂ + K (y − C A x̂).

    The truth moves by x⁺ = A x + w, w ~ (0, process_cov) (None: a noise-free truth, like the
    slider's exact millimetre steps) and is measured as y = C x + v, v ~ (0, measurement_cov).
    The error obeys e⁺ = (I − KC) A e + (I − KC) w − K v, so its covariance solves the Lyapunov
    equation Σ = F Σ Fᵀ + (I − KC) W (I − KC)ᵀ + K V Kᵀ with F = (I − KC) A. When the gain was
    computed for the true covariances this is the DARE's P_post; when not, it is what the gain
    really achieves.
    """
    A = as_array("A", A, (None, None))
    n = A.shape[0]
    C = as_array("C", C, (None, n))
    m = C.shape[0]
    K = as_array("K", K, (n, m))
    V = as_array("measurement_cov", measurement_cov, (m, m))
    W = np.zeros((n, n)) if process_cov is None else as_array("process_cov", process_cov, (n, n))
    I_KC = np.eye(n) - K @ C
    F = I_KC @ A
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0:
        raise ValueError("K: the fixed-gain filter is not stable ((I − KC)A has a pole on or outside the unit circle)")
    S = scipy.linalg.solve_discrete_lyapunov(F, I_KC @ W @ I_KC.T + K @ V @ K.T)
    return 0.5 * (S + S.T)


class SteadyStateFilter:
    """x⁺ = A x + K (y − C A x) with one fixed gain K (thesis §4.4.2 / §6.5.2 second pass)."""

    def __init__(self, A: ArrayLike, C: ArrayLike, K: ArrayLike, initial_state: ArrayLike) -> None:
        self.A = as_array("A", A, (None, None))
        n = self.A.shape[0]
        self.C = as_array("C", C, (None, n))
        self.K = as_array("K", K, (n, self.C.shape[0]))
        self.x = as_array("initial_state", np.reshape(initial_state, -1), (n,)).copy()

    def step(self, measurement: ArrayLike) -> NDArray[np.float64]:
        y = as_array("measurement", np.reshape(measurement, -1), (self.C.shape[0],))
        prior = self.A @ self.x
        self.x = prior + self.K @ (y - self.C @ prior)
        return self.x.copy()
