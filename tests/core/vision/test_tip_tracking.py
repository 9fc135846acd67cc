"""The stereo tip tracker on synthetic pairs: measurements on the true points, a moving udder
followed, a hidden tip lost and predicted, disagreeing images and implausible jumps refused."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.frames import invert_transform, transform_points
from core.vision.tip_tracking import StereoTipTracker, measure_tips, ray_constraint
from tests.core.vision.synthetic_tips import TIPS_CAMERA_MM, projections, render_pair, rig_with_robot_on_left_camera

RIG = rig_with_robot_on_left_camera()
START_COV = np.array([np.eye(3) * 0.25] * 4)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), st.lists(st.floats(-1.5, 1.5), min_size=12,
                                                                           max_size=12))
def test_measured_tips_are_the_drawn_ones_from_a_prediction_millimetres_off(shift, miss):
    tips = TIPS_CAMERA_MM + np.asarray(shift)
    left, right = render_pair(RIG, tips)
    predicted = tips + np.asarray(miss).reshape(4, 3)
    measured = measure_tips(RIG, left, right, predicted)
    assert all(m.found for m in measured), [m.reason for m in measured]
    got = np.array([m.robot_mm for m in measured])
    np.testing.assert_allclose(got, tips, atol=0.15)  # a twentieth of a pixel at 750 mm is ~0.02 mm laterally
    for m in measured:
        assert np.all(np.linalg.eigvalsh(m.covariance_robot_mm2) > 0) and m.residual_px < 0.5
        assert np.linalg.norm(m.matches["left"].pixel - m.predicted_px["left"]) == pytest.approx(
            m.matches["left"].moved_px)


def test_images_that_disagree_are_refused_as_one_point():
    tips = TIPS_CAMERA_MM
    shift = np.zeros((4, 2))
    shift[2] = [0.0, 4.0]  # teat 3's hole 4 px lower in the right image only: off its epipolar line
    left, right = render_pair(RIG, tips, shift_right_px=shift)
    measured = measure_tips(RIG, left, right, tips)
    assert [m.found for m in measured] == [True, True, False, True]
    assert "disagree" in measured[2].reason and np.isnan(measured[2].robot_mm).all()


def _follow(tracker, path, t0=0.0, dt=1 / 15, hide=None):
    outputs = []
    for k, tips in enumerate(path):
        left, right = render_pair(RIG, tips, hide=(hide or {}).get(k))
        outputs.append(tracker.step(left, right, t0 + (k + 1) * dt))
    return outputs


def test_a_swaying_udder_is_followed_and_a_hidden_tip_is_predicted_then_lost_too_long():
    times = np.arange(1, 31) / 15
    sway = np.stack([3.0 * np.sin(2 * np.pi * times / 4.0), 2.0 * np.sin(2 * np.pi * times / 5.0),
                     np.zeros_like(times)], axis=1)
    path = [TIPS_CAMERA_MM + s for s in sway]
    # stereo only: a tip the right image still sees is not taken from it (see the single-image test)
    tracker = StereoTipTracker(RIG, lost_limit_s=0.5, single_image=False)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    hide = {k: {"left": [1]} for k in range(15, 30)}  # teat 2 hidden in the left image for a second
    outputs = _follow(tracker, path, hide=hide)
    for k in range(3, 15):
        np.testing.assert_allclose(outputs[k].tips_mm, path[k], atol=0.3)
        assert outputs[k].measured.all() and np.all(outputs[k].age_s == 0.0)
    last = outputs[-1]
    assert list(last.measured) == [True, False, True, True] and "left" in last.lost_reasons[1]
    assert last.age_s[1] == pytest.approx(1.0, abs=1e-9) and tracker.lost_too_long(last.time_s) == [2]
    assert last.sigma_mm[1].max() > last.sigma_mm[0].max()  # predicted, its uncertainty grows
    assert np.linalg.norm(last.tips_mm[1] - path[-1][1]) < 0.5  # carried with the other three


def _sway(n: int) -> list:
    times = np.arange(1, n + 1) / 15
    sway = np.stack([3.0 * np.sin(2 * np.pi * times / 4.0), 2.0 * np.sin(2 * np.pi * times / 5.0),
                     np.zeros_like(times)], axis=1)
    return [TIPS_CAMERA_MM + s for s in sway]


def test_tips_each_seen_by_one_camera_are_followed_from_their_lines_of_sight():
    """As the effector comes under the udder: the left camera keeps teats 1 and 2, the right 3 and 4.
    Each tip is still measured (from its one image) and followed sideways; its depth is held."""
    path = _sway(45)
    tracker = StereoTipTracker(RIG, lost_limit_s=0.5)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    hide = {k: {"left": [2, 3], "right": [0, 1]} for k in range(15, 45)}
    outputs = _follow(tracker, path, hide=hide)
    for k in range(20, 45):
        out = outputs[k]
        assert out.measured.all() and np.all(out.age_s == 0.0), out.lost_reasons
        assert out.views == ["left", "left", "right", "right"]
        error = out.tips_mm - path[k]
        # the sway (x, y here) is mostly across the lines of sight, so followed; its part along one (teat
        # 3's from the right camera is 16° off the z axis: a quarter of the x sway) is not seen, and the
        # depth is held near its last stereo one (module docstring): bounded, ~1.5 mm at the sway's peak
        assert np.abs(error[:, :2]).max() < 0.6 and np.linalg.norm(error, axis=1).max() < 1.7, error
    assert tracker.lost_too_long(outputs[-1].time_s) == []
    # the same with only stereo: every tip lost after half a second
    stereo_only = StereoTipTracker(RIG, lost_limit_s=0.5, single_image=False)
    stereo_only.start(TIPS_CAMERA_MM, START_COV, 0.0)
    lost = _follow(stereo_only, path, hide=hide)[-1]
    assert not lost.measured.any() and stereo_only.lost_too_long(lost.time_s) == [1, 2, 3, 4]


def test_a_single_image_jump_is_refused_by_its_own_gate():
    tracker = StereoTipTracker(RIG, search_radius_px=30.0)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    _follow(tracker, [TIPS_CAMERA_MM] * 5)
    jumped = TIPS_CAMERA_MM.copy()
    jumped[0] += [6.0, 0.0, 0.0]
    out = _follow(tracker, [jumped], t0=5 / 15, hide={0: {"right": [0]}})[0]
    assert not out.measured[0] and "refused (the left image only)" in out.lost_reasons[0], out.lost_reasons[0]
    np.testing.assert_allclose(out.tips_mm[0], TIPS_CAMERA_MM[0], atol=0.3)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["left", "right"]), st.integers(0, 3), st.lists(st.floats(-8.0, 8.0), min_size=3, max_size=3),
       st.floats(0.1, 2.0))
def test_a_line_of_sight_constraint_lies_on_the_pixel_ray_nearest_the_prediction(side, teat, miss, sigma_px):
    tip = TIPS_CAMERA_MM[teat]
    pixel = projections(RIG, TIPS_CAMERA_MM)[side][teat]
    near = tip + np.asarray(miss)
    point, cov = ray_constraint(RIG, side, pixel, near, sigma_px=sigma_px)
    T_robot_cam = RIG.T_robot_camera if side == "left" else RIG.T_robot_camera @ RIG.T_left_right
    camera = RIG.left if side == "left" else RIG.right
    in_cam = transform_points(invert_transform(T_robot_cam), point[None])[0]
    np.testing.assert_allclose(camera.project(in_cam[None])[0], pixel, atol=1e-6)  # on the pixel's ray
    direction = (tip - T_robot_cam[:3, 3]) / np.linalg.norm(tip - T_robot_cam[:3, 3])
    assert abs((near - point) @ direction) < 1e-6                                # nearest the prediction
    values, vectors = np.linalg.eigh(cov)
    across = sigma_px * np.linalg.norm(in_cam) / float(np.mean(camera.fc))
    np.testing.assert_allclose(values[:2], across ** 2, rtol=0.02)                # tight across the ray
    assert values[2] == pytest.approx(1000.0 ** 2) and abs(abs(vectors[:, 2] @ direction) - 1.0) < 1e-9
    with pytest.raises(ValueError, match="side"):
        ray_constraint(RIG, "middle", pixel, near, sigma_px=sigma_px)


def test_a_jump_beyond_the_gate_is_refused_not_followed():
    tracker = StereoTipTracker(RIG, search_radius_px=30.0)  # wide enough to see the jumped hole
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    _follow(tracker, [TIPS_CAMERA_MM] * 5)
    jumped = TIPS_CAMERA_MM.copy()
    jumped[0] += [6.0, 0.0, 0.0]  # 6 mm in one frame: not sway
    out = _follow(tracker, [jumped], t0=5 / 15)[0]
    assert not out.measured[0] and "refused" in out.lost_reasons[0] and out.nis[0] > 16.27
    np.testing.assert_allclose(out.tips_mm[0], TIPS_CAMERA_MM[0], atol=0.3)  # not dragged to the outlier
    assert out.measured[1:].all()


def test_the_tracker_needs_a_start_and_increasing_time():
    tracker = StereoTipTracker(RIG)
    left, right = render_pair(RIG, TIPS_CAMERA_MM)
    with pytest.raises(ValueError, match="not started"):
        tracker.step(left, right, 1.0)
    tracker.start(TIPS_CAMERA_MM, START_COV, 1.0)
    with pytest.raises(ValueError, match="time_s"):
        tracker.step(left, right, 1.0)
    with pytest.raises(ValueError, match="T_robot_camera"):
        StereoTipTracker(RIG.with_T_robot_camera(None))
    assert set(projections(RIG, TIPS_CAMERA_MM)) == {"left", "right"}


def test_a_tip_hidden_while_the_udder_moves_is_found_again_where_the_udder_carried_it():
    times = np.arange(1, 46) / 15
    drift = np.stack([4.0 * times, np.zeros_like(times), np.zeros_like(times)], axis=1)  # 4 mm/s, steady
    path = [TIPS_CAMERA_MM + d for d in drift]
    tracker = StereoTipTracker(RIG, lost_limit_s=0.5)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    hide = {k: {"left": [3], "right": [3]} for k in range(10, 40)}  # teat 4 hidden for two seconds
    outputs = _follow(tracker, path, hide=hide)
    assert not outputs[39].measured[3] and outputs[39].age_s[3] == pytest.approx(2.0, abs=1e-9)
    assert outputs[40].measured.all(), outputs[40].lost_reasons
    np.testing.assert_allclose(outputs[-1].tips_mm, path[-1], atol=0.3)


def test_a_pair_the_triangulation_refuses_loses_only_its_own_tip(monkeypatch):
    """The found tips are triangulated in one batch; when the batch is refused for one pair, each tip
    is redone alone, so the refused one says why and the other three are measured as before."""
    import core.vision.tip_tracking as tip_tracking  # noqa: PLC0415

    left, right = render_pair(RIG, TIPS_CAMERA_MM)
    expected = measure_tips(RIG, left, right, TIPS_CAMERA_MM)
    bad_pixel = expected[2].matches["left"].pixel
    real = tip_tracking.triangulate

    def refusing(rig, pixels_left, pixels_right, **kwargs):
        if any(np.allclose(p, bad_pixel) for p in np.atleast_2d(pixels_left)):
            raise ValueError("pixels_left/pixels_right: the rays of pair 0 meet behind the cameras")
        return real(rig, pixels_left, pixels_right, **kwargs)

    monkeypatch.setattr(tip_tracking, "triangulate", refusing)
    measured = measure_tips(RIG, left, right, TIPS_CAMERA_MM)
    assert [m.found for m in measured] == [True, True, False, True]
    assert "behind the cameras" in measured[2].reason
    for got, want in zip(measured, expected):
        if got.found:
            np.testing.assert_allclose(got.robot_mm, want.robot_mm, atol=1e-9)
            np.testing.assert_allclose(got.covariance_robot_mm2, want.covariance_robot_mm2, rtol=1e-9, atol=1e-12)


def test_a_checkpoint_is_offered_before_each_tip_and_raising_there_leaves_the_tracker_as_it_was():
    left, right = render_pair(RIG, TIPS_CAMERA_MM)
    calls = []
    measure_tips(RIG, left, right, TIPS_CAMERA_MM, checkpoint=lambda: calls.append(1))
    assert len(calls) == 4

    class GiveUp(Exception):
        pass

    tracker = StereoTipTracker(RIG)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    first = tracker.step(left, right, 1 / 15)
    seen = []

    def give_up_at_the_third():
        seen.append(1)
        if len(seen) == 3:
            raise GiveUp

    with pytest.raises(GiveUp):
        tracker.step(left, right, 2 / 15, checkpoint=give_up_at_the_third)
    assert tracker.pairs == 1 and tracker.last is first  # nothing of the abandoned pair was kept
    again = tracker.step(left, right, 2 / 15)  # the same instant is still new to it
    assert again.measured.all() and tracker.pairs == 2


def test_on_a_moving_platform_the_tips_are_followed_in_its_frame():
    """A stall carried past the cameras at 100 mm/s (7 mm a frame, beyond a standing udder's gate): with
    the platform's motion the filter works in its frame and follows the sway on top of it."""
    speed = np.array([100.0, 0.0, 0.0])

    def carry(points, from_s, to_s):
        return np.asarray(points, float) + speed * (to_s - from_s)

    sway = _sway(15)   # a second: 100 mm across the middle of the synthetic images
    path = [tips + speed * ((k + 1) / 15 - 0.5) for k, tips in enumerate(sway)]
    start = TIPS_CAMERA_MM - speed * 0.5
    tracker = StereoTipTracker(RIG, carry=carry)
    tracker.start(start, START_COV, 0.0)
    outputs = _follow(tracker, path)
    for k in range(3, 15):
        assert outputs[k].measured.all(), (k, outputs[k].lost_reasons)
        np.testing.assert_allclose(outputs[k].tips_mm, path[k], atol=0.3)  # robot frame, at the pair's instant
    standing = StereoTipTracker(RIG)
    standing.start(start, START_COV, 0.0)
    assert not _follow(standing, path)[-1].measured.any()  # without it the udder is lost within frames


def test_a_tip_hidden_from_the_start_is_carried_by_the_other_three():
    """A cow with one tip outside an image (placed from her pattern at the selection): the filter
    starts from the three it sees and carries the fourth with them."""
    path = _sway(30)
    tracker = StereoTipTracker(RIG)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    outputs = _follow(tracker, path, hide={k: {"left": [3], "right": [3]} for k in range(30)})
    last = outputs[-1]
    assert list(last.measured) == [True, True, True, False]
    np.testing.assert_allclose(last.tips_mm[:3], path[-1][:3], atol=0.3)
    assert np.linalg.norm(last.tips_mm[3] - path[-1][3]) < 0.6  # carried with the udder
    only_two = StereoTipTracker(RIG)
    only_two.start(TIPS_CAMERA_MM, START_COV, 0.0)
    out = _follow(only_two, path[:10], hide={k: {"left": [2, 3], "right": [2, 3]} for k in range(10)})[-1]
    np.testing.assert_allclose(out.tips_mm, TIPS_CAMERA_MM, atol=1e-9)  # two are not enough to start: held


def test_two_tips_outside_one_image_start_from_the_two_in_both_and_the_other_two_lines_of_sight():
    """A cow standing with two tips outside the right image from the start (the operator clicked them
    in the left one only): the filter starts from the two stereo tips and the other two's lines of
    sight, and follows all four; with those two seen nowhere it does not start."""
    path = _sway(30)
    tracker = StereoTipTracker(RIG)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    outputs = _follow(tracker, path, hide={k: {"right": [2, 3]} for k in range(30)})
    assert tracker.filter_started
    last = outputs[-1]
    assert last.measured.all() and last.views == ["stereo", "stereo", "left", "left"], last.lost_reasons
    error = last.tips_mm - path[-1]
    assert np.abs(error[:2]).max() < 0.3, error
    # the two seen in one image: across its lines of sight as well as stereo, the depth near the start's
    assert np.linalg.norm(error[2:], axis=1).max() < 1.7, error
    nowhere = StereoTipTracker(RIG)
    nowhere.start(TIPS_CAMERA_MM, START_COV, 0.0)
    _follow(nowhere, path[:10], hide={k: {"left": [2, 3], "right": [2, 3]} for k in range(10)})
    assert nowhere.started and not nowhere.filter_started


def test_tips_each_seen_by_one_camera_follow_the_sway_in_depth_too_by_the_udders_shift():
    """The same approach as above: the four lines of sight together fix the udder's shift in all three
    axes (core/vision/udder_shift.py), so the depth follows the sway too, not only the sideways
    (`udder_shift`, off by default: tip_tracking.py's docstring says why)."""
    path = _sway(45)
    tracker = StereoTipTracker(RIG, lost_limit_s=0.5, udder_shift=True)
    tracker.start(TIPS_CAMERA_MM, START_COV, 0.0)
    outputs = _follow(tracker, path, hide={k: {"left": [2, 3], "right": [0, 1]} for k in range(15, 45)})
    worst = max(float(np.linalg.norm(outputs[k].tips_mm - path[k], axis=1).max()) for k in range(20, 45))
    assert worst < 0.6, worst   # held depth alone: 1.55 mm at the sway's peak
