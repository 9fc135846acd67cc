"""Table 5.7's process-noise formulations and measurement covariance helpers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.tracking import (
    AccelerationProcessNoise,
    FixedProcessNoise,
    block_diagonal_measurement_cov,
    constant_velocity_prediction,
    measurement_cov_from_errors,
    process_cov_from_model_error,
    process_cov_from_stationary_repeats,
)


@given(st.floats(1e-6, 10), st.floats(0.01, 5))
def test_formulation_i_is_b_sigma_outer_product(sigma, dt):
    Q = AccelerationProcessNoise(sigma).cov(dt)
    block = Q[np.ix_([4, 16], [4, 16])]
    B = np.array([dt * dt / 2, dt]) * sigma
    np.testing.assert_allclose(block, np.outer(B, B), rtol=1e-12)
    assert np.allclose(Q, Q.T) and np.min(np.linalg.eigvalsh(Q)) > -1e-12 * np.max(Q)


def test_slider_variant_puts_no_noise_on_velocity():
    Q = AccelerationProcessNoise(1.0, velocity_coupled=False).cov(1.0)
    assert np.all(Q[12:, :] == 0) and Q[0, 0] == 0.25


def test_formulation_ii_from_stationary_repeats():
    rng = np.random.default_rng(0)
    repeats = np.zeros((200, 4, 3)) + rng.normal(0, 0.1, (200, 4, 3))
    noise = process_cov_from_stationary_repeats(repeats)
    assert noise.matrix.shape == (24, 24)
    # Positions vary by σ² = 0.01; differences of independent repeats by 2σ².
    np.testing.assert_allclose(np.diag(noise.matrix)[:12].mean(), 0.01, rtol=0.15)
    np.testing.assert_allclose(np.diag(noise.matrix)[12:].mean(), 0.02, rtol=0.15)
    with pytest.raises(ValueError, match="dt_s"):
        noise.cov(2.0)


def test_formulation_iii_is_zero_for_a_perfect_model():
    truth = constant_velocity_prediction(np.ones((4, 3)), [0, 1, 0], 50)
    noise = process_cov_from_model_error(truth, truth)
    assert np.allclose(noise.matrix, 0)
    np.testing.assert_allclose(truth[10] - truth[0], np.broadcast_to([0, 10, 0], (4, 3)))


def test_measurement_cov_from_errors_and_block_diagonal():
    rng = np.random.default_rng(1)
    truth = np.zeros((500, 4, 3))
    measured = truth + rng.normal(0, [0.77, 0.2, 0.8], (500, 4, 3))
    cov = measurement_cov_from_errors(measured, truth)
    np.testing.assert_allclose(np.diag(cov)[:3], [0.77**2, 0.04, 0.64], rtol=0.15)
    blocks = block_diagonal_measurement_cov(np.eye(3) * 2)
    assert blocks.shape == (12, 12) and np.allclose(blocks, 2 * np.eye(12))


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: AccelerationProcessNoise(np.nan), "sigma_mm_s2"),
        (lambda: AccelerationProcessNoise(1.0).cov(0.0), "dt_s"),
        (lambda: FixedProcessNoise(np.eye(12), 1.0), "matrix"),
        (lambda: FixedProcessNoise(-np.eye(24), 1.0), "matrix"),
        (lambda: process_cov_from_stationary_repeats(np.zeros((2, 4, 3))), "ground_truth_mm"),
        (lambda: process_cov_from_stationary_repeats(np.zeros((5, 3, 3))), "ground_truth_mm"),
        (lambda: process_cov_from_model_error(np.zeros((5, 4, 3)), np.zeros((4, 4, 3))), "model_prediction_mm"),
        (lambda: block_diagonal_measurement_cov(np.zeros((4, 3, 3))), "point_covs_mm2"),
        (lambda: measurement_cov_from_errors(np.full((3, 4, 3), np.inf), np.zeros((3, 4, 3))), "measured_mm"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 3), st.sampled_from(["asymmetric", "singular", "negative"]), st.integers(0, 2**31 - 1))
def test_a_bad_block_of_the_measurement_covariance_is_named(bad, kind, seed):
    """The four blocks are checked together; a bad one is still named by its index, good ones pass."""
    from core.tracking.noise_models import block_diagonal_measurement_cov  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    blocks = []
    for _ in range(4):
        a = rng.normal(size=(3, 3))
        blocks.append(a @ a.T + 0.1 * np.eye(3))
    good = block_diagonal_measurement_cov(np.array(blocks))
    for i in range(4):
        np.testing.assert_array_equal(good[3 * i:3 * i + 3, 3 * i:3 * i + 3], blocks[i])
    if kind == "asymmetric":
        blocks[bad][0, 1] += 1e-3
    elif kind == "singular":
        blocks[bad] = np.diag([1.0, 1.0, 0.0])
    else:
        blocks[bad] = -blocks[bad]
    with pytest.raises(ValueError, match=rf"point_covs_mm2\[{bad}\]"):
        block_diagonal_measurement_cov(np.array(blocks))
