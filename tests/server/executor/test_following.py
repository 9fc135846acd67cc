"""The teat track (the watch relative to the clicks, predicted ahead) and the arm follower's aim."""

import threading

import numpy as np
import pytest

from core.effector import arm_inverse
from core.planning.mothership import plan_application
from drivers.sim.clock import ManualClock
from server.executor.following import ArmFollower
from server.executor.teat_track import (CENTRE_AFTER_S, CENTRE_BLEND_S, MAX_EXTRAPOLATION_S, REFERENCE_S,
                                        WATCH_PERIOD_S, TeatTrack)

TIPS = np.array([[1595.0, 102.0, 674.0], [1725.0, 142.0, 677.0], [1595.0, 12.0, 674.0], [1725.0, -28.0, 677.0]])
VELOCITY = np.array([6.0, -4.0, 1.0])  # mm/s, the udder as one body
LATENCY = 0.08


def _moving_watch(clock, click_error_mm):
    """World truth moving at VELOCITY from t = 0, seen LATENCY late (no noise: exact answers)."""

    def watch():
        return TIPS + VELOCITY * (clock.now_s() - LATENCY)

    watch.latency_s = LATENCY
    return watch, TIPS + click_error_mm  # the clicks at t = 0 carry their own error


def _run_track(clock, track, until_s):
    while clock.now_s() < until_s:
        track.read_once()
        clock.advance_s(WATCH_PERIOD_S)


def test_the_track_counts_the_motion_from_the_click_and_never_the_clicks_own_error():
    clock = ManualClock(0.0)
    error = np.array([[3.0, -2.0, 4.0]] * 2 + [[-1.0, 2.5, -3.0]] * 2)  # several mm, as a 1 px click in depth
    watch, clicked = _moving_watch(clock, error)
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: clicked)
    _run_track(clock, track, REFERENCE_S + 0.3)
    assert track.ready
    np.testing.assert_allclose(track.bias_mm, -error, atol=1e-6)     # watch − clicks at the click instant
    _run_track(clock, track, 3.0)
    moved = track.movement_mm()  # what the teat-movement abort compares with its threshold
    t_seen = clock.now_s() - 2 * WATCH_PERIOD_S - LATENCY            # the mean time of the last three reads
    np.testing.assert_allclose(moved, np.tile(VELOCITY * t_seen, (4, 1)), atol=1e-6)


def test_the_prediction_looks_past_the_watch_latency_to_when_a_command_takes_effect():
    clock = ManualClock(0.0)
    watch, clicked = _moving_watch(clock, np.zeros((4, 3)))
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: clicked)
    _run_track(clock, track, 2.0)
    now = clock.now_s()
    for ahead in (0.0, 0.15, 0.4):  # the newest sample is LATENCY old; the aim is `ahead` in the future
        np.testing.assert_allclose(track.predict_mm(now + ahead), VELOCITY * (now + ahead), atol=1e-6)
    np.testing.assert_allclose(track.velocity_mm_s(), VELOCITY, atol=1e-6)
    # a track that only held the last position would be VELOCITY · (LATENCY + ahead) behind
    assert np.linalg.norm(track.movement_mm()[0] - VELOCITY * (now + 0.4)) > 2.0


def test_a_failing_watch_is_reported_and_a_refused_selection_clears_the_reference():
    clock = ManualClock(0.0)

    def broken():
        raise RuntimeError("camera gone")

    track = TeatTrack(broken, clock)
    track.start()
    track.join(1.0)  # the reader ends on the first failure
    assert isinstance(track.failed, RuntimeError)
    watch, clicked = _moving_watch(clock, np.zeros((4, 3)))
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: clicked)
    _run_track(clock, track, 1.0)
    assert track.ready
    track.clear_reference()
    assert not track.ready and track.movement_mm() is None


def test_the_follower_aims_each_cup_at_its_teat_predicted_at_the_given_instant(rig):
    lab, executor, _ = rig
    clock = ManualClock(0.0)
    watch, clicked = _moving_watch(clock, np.zeros((4, 3)))
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: clicked)
    _run_track(clock, track, 1.0)
    plan = plan_application(clicked, lab.effector, executor.limits, workspace=lab.robot.workspace)
    assert plan.ok, plan.reasons
    placement = plan.info["arm_placement"]
    T = np.asarray(plan.step("rise").action.T_robot_flange)
    follower = ArmFollower(executor.context, track, clicked, T, placement.x_L_mm, placement.theta_rad,
                           executor.guard_for(plan), lambda device: True, threading.Event())
    phi = float(np.arctan2(T[1, 0], T[0, 0]))
    t_aim = clock.now_s() + 0.3
    x_L, th = follower.joints_at(t_aim)
    for n, arm in enumerate(lab.effector.arms):
        sol = arm_inverse(arm, phi, clicked[n, :2] + VELOCITY[:2] * t_aim - T[:2, 3])
        assert x_L[n] == pytest.approx(sol.x_L_mm, abs=1e-6) and th[n] == pytest.approx(sol.theta_rad, abs=1e-9)
    # at the plan's own instant (no displacement) it is the plan's targets
    x0, th0 = follower.joints_at(0.0)
    np.testing.assert_allclose(x0, placement.x_L_mm, atol=1e-6)
    np.testing.assert_allclose(th0, placement.theta_rad, atol=1e-9)
    # never further from the plan than the abort threshold: a far prediction is clamped to it
    x_far, th_far = follower.joints_at(100.0)  # (≈ 720 mm of drift predicted)
    limit = executor.limits.teat_movement_abort_mm
    direction = VELOCITY[:2] / np.linalg.norm(VELOCITY[:2])
    sol = arm_inverse(lab.effector.arms[1], phi, clicked[1, :2] + limit * direction - T[:2, 3])
    assert x_far[1] == pytest.approx(sol.x_L_mm, abs=1e-6) and th_far[1] == pytest.approx(sol.theta_rad, abs=1e-9)
    # each arm alone: the others keep the plan's targets
    x1, th1 = follower.joints_at(t_aim, (2,))
    assert th1[2] == pytest.approx(th[2]) and th1[0] == pytest.approx(placement.theta_rad[0])


def test_when_the_watch_goes_quiet_the_motion_is_carried_a_little_held_then_drawn_to_its_centre():
    clock = ManualClock(0.0)
    watch, clicked = _moving_watch(clock, np.zeros((4, 3)))
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: clicked)
    _run_track(clock, track, 2.0)
    quiet_from = clock.now_s() - WATCH_PERIOD_S  # the last read (the loop then slept one period)
    fresh = track.predict_mm(clock.now_s() + 0.1)
    np.testing.assert_allclose(fresh, VELOCITY * (clock.now_s() + 0.1), atol=1e-6)
    clock.advance_s(MAX_EXTRAPOLATION_S + CENTRE_AFTER_S - 0.1)  # no reads: the cups hide the tips
    held = track.predict_mm(clock.now_s() + 0.1)
    np.testing.assert_allclose(held, VELOCITY * (quiet_from + 0.3 + 0.1), atol=1e-6)  # 0.3 s on, then held
    # the kept samples' mean displacement: where a sway seen that long swings about
    sample_times = np.array([t for t, _ in track._samples])
    centre = VELOCITY * sample_times.mean()  # each sample is of its frame time
    clock.advance_s(0.1 + CENTRE_BLEND_S / 2)  # into the blend: how far, from the time since the last read
    k = (clock.now_s() - quiet_from - MAX_EXTRAPOLATION_S - CENTRE_AFTER_S) / CENTRE_BLEND_S
    assert 0.0 < k < 1.0
    np.testing.assert_allclose(track.predict_mm(clock.now_s() + 0.1), (1 - k) * held + k * centre, atol=1e-6)
    clock.advance_s(CENTRE_BLEND_S)
    np.testing.assert_allclose(track.predict_mm(clock.now_s() + 0.1), centre, atol=1e-6)
    clock.advance_s(5.0)
    np.testing.assert_allclose(track.predict_mm(clock.now_s() + 0.1), centre, atol=1e-6)


def test_a_sample_of_the_reference_instant_fixes_the_offset_even_from_a_slow_tracker():
    """A camera tracker at a few Hz whose estimate the plan was made on: the sample of that instant is
    the reference (no three samples needed), so the arms can follow from the first new one."""
    clock = ManualClock(10.0)
    seen = {"tips": TIPS.copy(), "t": 10.0}
    track = TeatTrack(lambda: (seen["tips"].copy(), seen["t"]), clock)
    track.set_reference(10.0, lambda t: TIPS)
    track.read_once()
    clock.advance_s(0.5)
    seen["tips"], seen["t"] = TIPS + [1.0, 0.0, 0.0], 10.4
    track.read_once()
    assert track.ready and np.allclose(track.bias_mm, 0.0)
    np.testing.assert_allclose(track.movement_mm(), np.tile([0.5, 0.0, 0.0], (4, 1)), atol=1e-9)  # mean of 2 reads


def _swaying_watch(clock, *, relative_only=False):
    """The udder swaying as one body, one sinusoid per axis (the herd model's kind), LATENCY late."""
    amplitude, period, phase = np.array([2.5, 3.5, 1.0]), np.array([4.3, 5.9, 6.4]), np.array([0.3, 2.0, 4.0])

    def sway(t):
        return amplitude * np.sin(2 * np.pi * t / period + phase)

    def watch():
        return TIPS + sway(clock.now_s() - LATENCY)

    watch.latency_s = LATENCY
    if relative_only:
        watch.relative_only = True
    return watch, sway


def test_a_swaying_udder_is_predicted_across_the_blind_rise_by_its_fitted_sway():
    """Five seconds of samples, then none for 1.5 s (the cups hide the tips): the prediction follows the
    sway's turn to within a fraction of a mm, where the held constant velocity is mm off."""
    clock = ManualClock(0.0)
    watch, sway = _swaying_watch(clock)
    track = TeatTrack(watch, clock)
    track.set_reference(0.0, lambda t: TIPS + sway(0.0))  # exact clicks of the t = 0 images
    _run_track(clock, track, 5.0)
    clock.advance_s(1.5)
    for ahead in (0.0, 0.2):
        t = clock.now_s() + ahead
        np.testing.assert_allclose(track.predict_mm(t), sway(t) - sway(0.0), atol=0.15)
    summary = track.summary()["sway"]
    assert summary["valid"] and summary["period_s"] == pytest.approx([4.3, 5.9, 6.4], rel=0.03)
    # the held constant velocity (what predicts while the fit is refused) would be mm off here
    mean, velocity, t_mean = track._model
    held = mean + velocity * (clock.now_s() - 1.5 + 0.3 - t_mean)
    assert np.linalg.norm((held - (sway(clock.now_s()) - sway(0.0)))[:2]) > 1.0


def test_a_camera_tracker_is_aimed_at_what_it_measures_and_a_truth_stand_in_only_lends_its_motion():
    clock = ManualClock(0.0)
    error = np.array([[1.2, -0.8, 2.0], [-0.4, 0.6, -1.0], [0.9, 0.3, 0.5], [-1.5, -0.2, 1.1]])  # the clicks' own
    aims = {}
    for relative_only in (False, True):
        clock = ManualClock(0.0)
        watch, sway = _swaying_watch(clock, relative_only=relative_only)
        track = TeatTrack(watch, clock)
        clicked = TIPS + sway(0.0) + error
        track.set_reference(0.0, lambda t, clicked=clicked: clicked)
        _run_track(clock, track, 5.0)
        t = clock.now_s() + 0.1
        aims[relative_only] = clicked + track.aim_offsets_mm() + track.predict_mm(t)
        truth = TIPS + sway(t)
    np.testing.assert_allclose(aims[False], truth, atol=0.15)                  # the measured tips
    np.testing.assert_allclose(aims[True], truth + error, atol=0.15)           # the clicks, moved
