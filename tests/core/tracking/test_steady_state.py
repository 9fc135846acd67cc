"""Steady-state gains (thesis §4.4.2, eq. 4.18–4.21, Table 4.1) from the thesis's own numbers."""

import numpy as np
import pytest
import scipy.linalg

from core.tracking import AccelerationProcessNoise, SteadyStateFilter, closed_loop_poles, dare_gains, run_in_gains
from core.tracking.constant_velocity import measurement_matrix, noise_input_matrix, transition_matrix

A = transition_matrix(1.0, coordinates=1)
C = measurement_matrix(coordinates=1)
R_MEAS = np.array([[0.2**2]])  # §4.4.2: measurement σ ≈ 0.2 mm


def q(sigma):
    return AccelerationProcessNoise(sigma).cov(1.0)[np.ix_([0, 12], [0, 12])]


def test_eq_4_18_gain_for_sigma_0_1_is_the_steady_state():
    g = dare_gains(A, C, q(0.1), R_MEAS)
    np.testing.assert_allclose(g.K.ravel(), [0.6284, 0.3048], atol=1e-4)
    np.testing.assert_allclose(run_in_gains(A, C, q(0.1), R_MEAS, np.eye(2), 100).K, g.K, atol=1e-6)


def test_eq_4_19_gain_is_the_time_variant_filter_after_100_steps():
    g = run_in_gains(A, C, q(1e-7), R_MEAS, np.eye(2), 100)
    np.testing.assert_allclose(g.K.ravel(), [0.0394, 0.0006], atol=5e-5)


def test_table_4_1_tzafestas_is_1000_steps_and_not_the_steady_state():
    run_in = run_in_gains(A, C, q(1e-7), R_MEAS, np.eye(2), 1000)
    np.testing.assert_allclose(run_in.K.ravel(), [0.004, 6.02e-6], rtol=3e-3)
    np.testing.assert_allclose(run_in.P_post[0, 1], 2.41e-7, rtol=5e-3)
    np.testing.assert_allclose(run_in.P_post[1, 1], 4.85e-10, rtol=5e-3)
    true = dare_gains(A, C, q(1e-7), R_MEAS)
    np.testing.assert_allclose(true.K.ravel(), [9.995e-4, 4.9975e-7], rtol=1e-3)
    assert run_in.K[0, 0] > 3.9 * true.K[0, 0]  # far from converged


def test_table_4_1_newland_gray_covariance_is_the_control_riccati_equation():
    # Matlab dare(A, B, Q, R) with the process-input B, not the estimator's dare(Aᵀ, Cᵀ, Q, R).
    B = noise_input_matrix(1.0, coordinates=1)
    wrong = scipy.linalg.solve_discrete_are(A, B, q(1e-7), R_MEAS)
    np.testing.assert_allclose(wrong.ravel(), [7.07e-12, 1e-8, 1e-8, 2.83e-5], rtol=2e-3)
    right = dare_gains(A, C, q(1e-7), R_MEAS).P_prior
    assert not np.allclose(wrong, right, rtol=0.5)


def test_fixed_small_gain_forgets_its_initial_error_slowly_and_with_overshoot():
    K = run_in_gains(A, C, q(1e-7), R_MEAS, np.eye(2), 1000).K
    poles = closed_loop_poles(A, C, K)
    assert np.all(np.abs(poles.imag) > 0)  # complex pair: underdamped
    time_constant_steps = -1 / np.log(np.abs(poles[0]))
    assert 400 < time_constant_steps < 600
    # A 0.3 mm/step initial velocity error is still growing in the position error after 100 steps.
    f = SteadyStateFilter(A, C, K, [0.0, 0.3])
    errors = [f.step([k * 0.0])[0] for k in range(1, 101)]
    assert errors[-1] > 10 * abs(errors[0]) and errors[-1] > 5


def test_dare_solution_satisfies_eq_4_20():
    Q = q(1e-3)
    P = dare_gains(A, C, Q, R_MEAS).P_prior
    rhs = A @ P @ A.T - A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + R_MEAS) @ C @ P @ A.T + Q
    np.testing.assert_allclose(P, rhs, rtol=1e-8, atol=1e-15)


def test_bad_shapes_raise_naming_the_argument():
    with pytest.raises(ValueError, match="measurement_cov"):
        dare_gains(A, C, q(1e-3), np.eye(2))
    with pytest.raises(ValueError, match="C"):
        dare_gains(A, np.ones((1, 3)), q(1e-3), R_MEAS)
    with pytest.raises(ValueError, match="steps"):
        run_in_gains(A, C, q(1e-3), R_MEAS, np.eye(2), 0)


def test_fixed_gain_error_cov_is_the_dare_covariance_for_its_own_gain_and_larger_for_another():
    from core.tracking.steady_state import fixed_gain_error_cov
    W = q(0.1)
    g = dare_gains(A, C, W, R_MEAS)
    np.testing.assert_allclose(fixed_gain_error_cov(A, C, g.K, R_MEAS, W), g.P_post, rtol=1e-9)
    # the optimal gain for W beats any other gain on W (here one computed for 10x less process noise)
    other = dare_gains(A, C, q(0.01), R_MEAS).K
    assert fixed_gain_error_cov(A, C, other, R_MEAS, W)[0, 0] > g.P_post[0, 0]
    # on a noise-free truth (the slider) a smaller gain smooths more
    assert fixed_gain_error_cov(A, C, other, R_MEAS)[0, 0] < fixed_gain_error_cov(A, C, g.K, R_MEAS)[0, 0]
    with pytest.raises(ValueError, match="K: the fixed-gain filter is not stable"):
        fixed_gain_error_cov(A, C, np.array([[0.0], [0.0]]), R_MEAS)
