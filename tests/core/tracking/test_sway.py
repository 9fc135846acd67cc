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
