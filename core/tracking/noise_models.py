"""Process and measurement noise for the teat tracker: the three process-noise formulations of
thesis Table 5.7 and measurement noise from stereo covariances or from data.

Table 5.7 (thesis R = our process_cov):
  (i)   (Bσ)(Bσ)ᵀ — eq. 4.10; σ an acceleration standard deviation acting through B.
        `AccelerationProcessNoise`. The thesis's best filter; it used σ = 1e-4 (§6.5.3).
  (ii)  cov(x_M(0)) — repeated ground-truth (Microscribe) measurements of the stationary rig,
        moved away and back between measurements; velocities are successive differences,
        concatenated with the positions → 24×24. `process_cov_from_stationary_repeats`.
  (iii) cov(x_M − x_sim) — ground truth minus the noise-free model prediction, positions and
        their successive differences → 24×24. `process_cov_from_model_error`.
(ii) and (iii) are sample covariances of one run, valid only at the step length they were
measured at (`FixedProcessNoise` checks dt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.tracking.constant_velocity import MEASUREMENT_DIM, STATE_DIM, TEAT_COUNT, noise_input_matrix
from core.validation import as_array, as_finite_scalar

__all__ = [
    "AccelerationProcessNoise",
    "FixedProcessNoise",
    "process_cov_from_stationary_repeats",
    "process_cov_from_model_error",
    "constant_velocity_prediction",
    "measurement_cov_from_errors",
    "block_diagonal_measurement_cov",
]


@dataclass(frozen=True)
class AccelerationProcessNoise:
    """Formulation (i), eq. 4.8–4.10: w = B σ rand, process_cov = (Bσ)(Bσ)ᵀ per coordinate.

    sigma_mm_s2: the acceleration standard deviation; velocity_coupled: B's second row (dt)
    present (True, the usual white-acceleration model) or zero (the thesis's slider variant).
    Each coordinate gets its own independent acceleration, so the result is block-diagonal
    per coordinate: σ²·[[dt⁴/4, dt³/2], [dt³/2, dt²]].
    """

    sigma_mm_s2: float
    velocity_coupled: bool = True

    def __post_init__(self) -> None:
        sigma = as_finite_scalar("sigma_mm_s2", self.sigma_mm_s2)
        if sigma < 0:
            raise ValueError(f"sigma_mm_s2: must be >= 0, got {sigma}")

    def cov(self, dt_s: float) -> NDArray[np.float64]:
        """(24, 24) process covariance for one step of dt_s."""
        B = noise_input_matrix(dt_s, velocity_coupled=self.velocity_coupled)
        Bs = B * self.sigma_mm_s2
        return Bs @ Bs.T


@dataclass(frozen=True)
class FixedProcessNoise:
    """A measured (24, 24) process covariance, valid only at the step length dt_s it was measured at."""

    matrix: NDArray[np.float64]
    dt_s: float

    def __post_init__(self) -> None:
        matrix = as_array("matrix", self.matrix, (STATE_DIM, STATE_DIM))
        _check_covariance("matrix", matrix)
        object.__setattr__(self, "matrix", matrix)
        as_finite_scalar("dt_s", self.dt_s, positive=True)

    def cov(self, dt_s: float) -> NDArray[np.float64]:
        dt = as_finite_scalar("dt_s", dt_s, positive=True)
        if not np.isclose(dt, self.dt_s, rtol=1e-6):
            raise ValueError(f"dt_s: this process covariance was measured at dt = {self.dt_s} s, got {dt} s")
        return self.matrix.copy()


def process_cov_from_stationary_repeats(ground_truth_mm: ArrayLike, *, dt_s: float = 1.0) -> FixedProcessNoise:
    """Formulation (ii): covariance of repeated ground-truth measurements of the stationary rig.

    ground_truth_mm: (n, 4, 3), n ≥ 3, the same rig position measured n times (moved away and
    back between measurements). Velocities are successive differences / dt, concatenated with
    the positions (the first position row is dropped to pair them), as thesis §6.5.3.
    """
    truth = as_array("ground_truth_mm", ground_truth_mm, (None, TEAT_COUNT, 3))
    if len(truth) < 3:
        raise ValueError(f"ground_truth_mm: need at least 3 repeated measurements, got {len(truth)}")
    dt = as_finite_scalar("dt_s", dt_s, positive=True)
    positions = truth.reshape(len(truth), MEASUREMENT_DIM)
    velocities = np.diff(positions, axis=0) / dt
    samples = np.hstack([positions[1:], velocities])
    return FixedProcessNoise(np.atleast_2d(np.cov(samples, rowvar=False)), dt)


def constant_velocity_prediction(
    start_mm: ArrayLike, velocity_mm_s: ArrayLike, steps: int, *, dt_s: float = 1.0
) -> NDArray[np.float64]:
    """(steps, 4, 3) noise-free model positions x_sim (eq. 4.6 with w = 0) from a start and a velocity.

    start_mm: (4, 3); velocity_mm_s: (4, 3) or a common (3,).
    """
    start = as_array("start_mm", start_mm, (TEAT_COUNT, 3))
    velocity = np.asarray(velocity_mm_s, dtype=np.float64)
    velocity = as_array("velocity_mm_s", velocity, (3,) if velocity.ndim == 1 else (TEAT_COUNT, 3))
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps: expected a positive integer, got {steps!r}")
    dt = as_finite_scalar("dt_s", dt_s, positive=True)
    k = np.arange(int(steps), dtype=np.float64)[:, None, None]
    return start[None] + k * dt * np.broadcast_to(velocity, (TEAT_COUNT, 3))[None]


def process_cov_from_model_error(
    ground_truth_mm: ArrayLike, model_prediction_mm: ArrayLike, *, dt_s: float = 1.0
) -> FixedProcessNoise:
    """Formulation (iii): cov(x_M − x_sim), positions and successive differences of the error.

    ground_truth_mm, model_prediction_mm: (n, 4, 3), n ≥ 3, the same steps of one run.
    """
    truth = as_array("ground_truth_mm", ground_truth_mm, (None, TEAT_COUNT, 3))
    model = as_array("model_prediction_mm", model_prediction_mm, (len(truth), TEAT_COUNT, 3))
    if len(truth) < 3:
        raise ValueError(f"ground_truth_mm: need at least 3 steps, got {len(truth)}")
    dt = as_finite_scalar("dt_s", dt_s, positive=True)
    error = (truth - model).reshape(len(truth), MEASUREMENT_DIM)
    samples = np.hstack([error[1:], np.diff(error, axis=0) / dt])
    return FixedProcessNoise(np.atleast_2d(np.cov(samples, rowvar=False)), dt)


def measurement_cov_from_errors(measured_mm: ArrayLike, ground_truth_mm: ArrayLike) -> NDArray[np.float64]:
    """(12, 12) measurement covariance cov(vision − ground truth) of a run, as thesis §6.5.3.

    measured_mm, ground_truth_mm: (n, 4, 3), n ≥ 2. A constant bias does not enter a covariance;
    the thesis noted its vision errors had non-zero means (a calibration matter, not noise).
    """
    measured = as_array("measured_mm", measured_mm, (None, TEAT_COUNT, 3))
    truth = as_array("ground_truth_mm", ground_truth_mm, (len(measured), TEAT_COUNT, 3))
    if len(measured) < 2:
        raise ValueError(f"measured_mm: need at least 2 steps, got {len(measured)}")
    return np.cov((measured - truth).reshape(len(measured), MEASUREMENT_DIM), rowvar=False)


def block_diagonal_measurement_cov(point_covs_mm2: ArrayLike) -> NDArray[np.float64]:
    """(12, 12) from the four (3, 3) covariances of the triangulated points, shape (4, 3, 3).

    A single (3, 3) is used for every teat. Stereo points are triangulated independently, so
    there is no cross-teat term (calibration error is common to all four but is a bias, not noise).
    """
    covs = np.asarray(point_covs_mm2, dtype=np.float64)
    if covs.shape == (3, 3):
        covs = np.broadcast_to(covs, (TEAT_COUNT, 3, 3))
    covs = as_array("point_covs_mm2", covs, (TEAT_COUNT, 3, 3))
    if not _all_positive_definite(covs):  # the usual case checked at once; a failure is named block by block
        for i, block in enumerate(covs):
            _check_covariance(f"point_covs_mm2[{i}]", block, positive_definite=True)
    out = np.zeros((MEASUREMENT_DIM, MEASUREMENT_DIM))
    for i, block in enumerate(covs):
        out[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = block
    return out


def _all_positive_definite(blocks: NDArray[np.float64]) -> bool:
    """True when every (3, 3) block passes `_check_covariance(..., positive_definite=True)`: the same
    tests, on the stack at once (a live tracker checks four blocks a frame)."""
    magnitude = np.abs(blocks)
    transposed = np.swapaxes(blocks, 1, 2)
    atol = 1e-12 * np.maximum(1.0, magnitude.max(axis=(1, 2)))
    symmetric = (np.abs(blocks - transposed) <= atol[:, None, None] + 1e-9 * np.swapaxes(magnitude, 1, 2)).all()
    return bool(symmetric) and bool((np.linalg.eigvalsh(0.5 * (blocks + transposed)).min(axis=1) > 0).all())


def _check_covariance(name: str, matrix: NDArray[np.float64], *, positive_definite: bool = False) -> None:
    magnitude = np.abs(matrix)
    # np.allclose(matrix, matrix.T, rtol=1e-9, atol=...) written out: allclose's generality costs ~70 µs a call,
    # and a live tracker checks four blocks a frame
    atol = 1e-12 * max(1.0, float(magnitude.max()))
    if not bool((np.abs(matrix - matrix.T) <= atol + 1e-9 * magnitude.T).all()):
        raise ValueError(f"{name}: a covariance must be symmetric")
    smallest = float(np.min(np.linalg.eigvalsh(0.5 * (matrix + matrix.T))))
    scale = max(1e-300, float(np.max(np.abs(matrix))))
    if positive_definite and smallest <= 0:
        raise ValueError(f"{name}: a measurement covariance must be positive definite (smallest eigenvalue {smallest:.3g})")
    if smallest < -1e-9 * scale:
        raise ValueError(f"{name}: a covariance must be positive semi-definite (smallest eigenvalue {smallest:.3g})")
