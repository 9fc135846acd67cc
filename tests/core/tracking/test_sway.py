"""The sway fit (core/tracking/sway.py): recovers a sinusoid, predicts it ahead, refuses what is not one."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.tracking.sway import SwayFit, fit_sway

sways = st.tuples(st.floats(0.5, 5.0), st.floats(3.0, 7.0), st.floats(0.0, 2 * math.pi), st.floats(-20.0, 20.0),
                  st.floats(0.0, 1000.0))


def _samples(amplitude, period, phase, offset, t0, *, span_s=6.0, rate_hz=15.0):
    t = t0 + np.arange(0.0, span_s, 1.0 / rate_hz)
    return t, offset + amplitude * np.sin(2 * math.pi * t / period + phase)


def _truth(amplitude, period, phase, offset, t):
    return offset + amplitude * math.sin(2 * math.pi * t / period + phase)


@settings(max_examples=60, deadline=None)
@given(sways)
def test_a_noise_free_sinusoid_is_recovered_and_predicted(sway):
    amplitude, period, phase, offset, t0 = sway
    t, v = _samples(amplitude, period, phase, offset, t0)
    fit = fit_sway(t, v)
    assert fit.valid, fit.why
    assert fit.period_s[0] == pytest.approx(period, rel=0.02)
    assert fit.amplitude_mm[0] == pytest.approx(amplitude, rel=0.03, abs=0.02)
    ahead = float(t[-1]) + 1.5  # the blind rise
    assert abs(fit.predict_mm(ahead)[0] - _truth(amplitude, period, phase, offset, ahead)) < 0.05 * amplitude + 0.02


@settings(max_examples=40, deadline=None)
@given(sways, st.floats(-500.0, 500.0))
def test_shifting_the_clock_shifts_the_fit(sway, shift_s):
    """The same samples on a clock shifted by s predict the same values s later."""
    t, v = _samples(*sway)
    a, b = fit_sway(t, v), fit_sway(t + shift_s, v)
    for ahead in (0.0, 0.8, 1.6):
        assert b.predict_mm(float(t[-1]) + shift_s + ahead) == pytest.approx(a.predict_mm(float(t[-1]) + ahead), abs=1e-6)


def test_axes_are_fitted_each_with_its_own_period():
    t = np.arange(0.0, 6.0, 1 / 15)
    v = np.stack([2.0 * np.sin(2 * math.pi * t / 4.1), 3.0 * np.sin(2 * math.pi * t / 5.3 + 1.0), np.full_like(t, 7.0)], 1)
    fit = fit_sway(t, v)
    assert fit.valid
    assert fit.period_s[:2] == pytest.approx([4.1, 5.3], rel=0.01)
    assert fit.predict_mm(7.5)[2] == pytest.approx(7.0, abs=1e-6)  # a still axis stays still


def test_noisy_herd_like_sway_is_predicted_better_than_a_held_constant_velocity():
    """Against the herd model's sway with 0.3 mm noise, 1.5 s ahead: the fit's error is small."""
    rng = np.random.default_rng(4)
    errors = []
    for _ in range(50):
        amplitude, period, phase = rng.uniform(1.0, 4.0), rng.uniform(3.0, 7.0), rng.uniform(0, 2 * math.pi)
        t, v = _samples(amplitude, period, phase, 0.0, rng.uniform(0, 100))
        fit = fit_sway(t, v + rng.normal(0, 0.3, v.shape), max_rms_mm=1.0)
        assert fit.valid, fit.why
        ahead = float(t[-1]) + 1.5
        errors.append(abs(fit.predict_mm(ahead)[0] - _truth(amplitude, period, phase, 0.0, ahead)))
    assert np.percentile(errors, 95) < 1.0


def test_what_is_not_a_sway_is_refused():
    t = np.arange(0.0, 6.0, 1 / 15)
    step = np.where(t < 3.0, 0.0, 12.0)  # a cow's step: no sinusoid fits it closely
    assert not fit_sway(t, step).valid
    short = np.arange(0.0, 1.0, 1 / 15)  # a second of a 6 s sway: too little of its period
    assert not fit_sway(short, 3.0 * np.sin(2 * math.pi * short / 6.0)).valid
    assert not fit_sway(t[:5], np.zeros(5)).valid  # too few samples
    assert "samples" in fit_sway(t[:5], np.zeros(5)).why


def test_weights_discount_a_bad_sample_and_bad_input_is_named():
    t = np.arange(0.0, 6.0, 1 / 15)
    v = 2.0 * np.sin(2 * math.pi * t / 5.0)
    v_bad = v.copy()
    v_bad[40] += 30.0
    w = np.ones_like(t)
    w[40] = 0.0
    fit = fit_sway(t, v_bad, weights=w)
    assert fit.valid and fit.period_s[0] == pytest.approx(5.0, rel=0.01)
    with pytest.raises(ValueError, match="values_mm"):
        fit_sway(t, v[:-1])
    with pytest.raises(ValueError, match="weights"):
        fit_sway(t, v, weights=-w)
    with pytest.raises(ValueError, match="periods_s"):
        fit_sway(t, v, periods_s=[1.0, 2.0])


def test_per_axis_fits_stack_into_one_and_a_refused_axis_refuses_the_whole():
    t = np.arange(0.0, 6.0, 1 / 15)
    x, y = 2.0 * np.sin(2 * math.pi * t / 4.0), 3.0 * np.sin(2 * math.pi * t / 6.0 + 1.0)
    both = fit_sway(t, np.stack([x, y], 1))
    stacked = SwayFit.stacked([fit_sway(t, x), fit_sway(t, y)])
    assert stacked.valid
    np.testing.assert_allclose(stacked.predict_mm(7.3), both.predict_mm(7.3), atol=1e-9)
    step = np.where(t < 3.0, 0.0, 12.0)
    refused = SwayFit.stacked([fit_sway(t, x), fit_sway(t, step)])
    assert not refused.valid and "not a sway" in refused.why


def test_a_period_the_samples_do_not_pin_down_shows_as_an_uncertain_prediction():
    """Two seconds of a 6 s sway fit many periods about as well (module docstring): the prediction
    2 s ahead is their average, said to be uncertain; eight seconds of it pin the period down."""
    rng = np.random.default_rng(3)
    short_t, short_v = _samples(2.0, 6.0, 0.4, 0.0, 50.0, span_s=2.0)
    long_t, long_v = _samples(2.0, 6.0, 0.4, 0.0, 44.0, span_s=8.0)
    short = fit_sway(short_t, short_v + rng.normal(0, 0.05, short_v.shape), max_rms_mm=1.0, min_span_periods=0.1)
    long = fit_sway(long_t, long_v + rng.normal(0, 0.05, long_v.shape), max_rms_mm=1.0, min_span_periods=0.1)
    ahead = 52.0 + 2.0
    assert short.predict_sigma_mm(ahead)[0] > 4.0 * long.predict_sigma_mm(ahead)[0]
    assert len(short.members[0][0]) > len(long.members[0][0])           # more periods share the weight
    assert abs(long.predict_mm(ahead)[0] - _truth(2.0, 6.0, 0.4, 0.0, ahead)) < 0.1
    # and the uncertainty is honest: the truth lies within a few of its σ
    assert abs(short.predict_mm(ahead)[0] - _truth(2.0, 6.0, 0.4, 0.0, ahead)) < 3.0 * short.predict_sigma_mm(ahead)[0]
    for fit in (short, long):
        assert all(abs(weights.sum() - 1.0) < 1e-9 for _, _, _, weights in fit.members)


@pytest.mark.parametrize("step_at_s", [3.0, 6.0, 8.5])
def test_a_step_of_the_udder_is_refused_as_a_sway_whenever_in_the_window(step_at_s):
    """The udder shifted 4 mm once (the cow moved her weight): a long sinusoid bends through the step
    and would carry on bending; the single step fits better, so the fit is refused."""
    rng = np.random.default_rng(int(step_at_s * 10))
    t = np.arange(0.0, 10.0, 1 / 20)
    v = np.where(t < step_at_s, 0.0, 4.0) + rng.normal(0, 0.3, t.shape)
    fit = fit_sway(t, v, max_rms_mm=1.0, max_predict_sigma_mm=1.0, min_span_periods=0.1)
    assert not fit.valid, fit.why   # (by whichever check comes first: a line or a step fits as well)
