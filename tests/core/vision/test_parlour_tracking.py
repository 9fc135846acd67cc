"""The live tracker in the parlour scene (core/vision/tip_tracking.py scene="parlour",
core/vision/end_match.py): each teat's rounded end measured near its prediction in every pair, on
pairs rendered by the simulated lab's cameras with cows drawn in the parlour (no hole at the tip).
The world's truth sets the scene (moves a teat, says where to hide it) and checks; the tracker
starts from the detector's answer and sees only images."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest

from core.frames import invert_transform, transform_points
from core.vision.end_match import end_seed_px, match_end
from core.vision.teat_detect import detect_teats
from core.vision.tip_tracking import StereoTipTracker, measure_tips
from drivers.sim.teat_rig import TeatGeometry
from tests.core.vision.test_teat_detect import Lab

COW, T_S, FRAME_ID = 3, 50.0, 10_000     # one instant of one cow: the same noise and sway in every pair
PAIR_S = 0.1                             # the tracker's pairs this far apart (the images are of one instant)
SIDES = ("left", "right")


@pytest.fixture(scope="module")
def lab():
    lab = Lab()
    lab.effector_away()
    lab.world.new_cow(COW, scene="parlour")
    return lab


@contextmanager
def _teat_moved(lab: Lab, teat: int, offset_mm: np.ndarray):
    """Teat `teat` (0-based) moved by offset_mm, its end and its root with it (the udder where it was)."""
    udder = lab.world.cow.udder
    tips = udder.tips_mm.copy()
    tips[teat] += offset_mm
    lab.world.cow.udder = TeatGeometry(tips, udder.axes, udder.lengths_mm, udder.diameters_mm, udder.hole_diameter_mm)
    try:
        yield
    finally:
        lab.world.cow.udder = udder


def _pair(lab: Lab, teat: int = 0, offset_mm=(0.0, 0.0, 0.0)):
    with _teat_moved(lab, teat, np.asarray(offset_mm, float)):
        left, right, _ = lab.render(frame_id=FRAME_ID, t_s=T_S)
        truth = lab.world.true_tips_robot(T_S)
    return left, right, truth


def _started(lab: Lab) -> StereoTipTracker:
    """A parlour tracker started from the detector's four teats on the pair (as a confirmed detection)."""
    left, right, _ = _pair(lab)
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    assert [t.source for t in detection.teats] == ["stereo"] * 4, detection.notes
    tracker = StereoTipTracker(lab.rig, scene="parlour")
    tracker.start(np.array([t.robot_mm for t in detection.teats]),
                  np.array([t.covariance_robot_mm2 for t in detection.teats]), 0.0)
    return tracker


def _hide(image: np.ndarray, pixel: np.ndarray, half_width_px: float) -> np.ndarray:
    """The image with a flat grey block over the teat's end around `pixel` (a cup or the effector
    in front of it): no outline left there."""
    out = image.copy()
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    h = int(half_width_px)
    out[max(0, v - 3 * h):v + h, max(0, u - h):u + h] = int(np.median(image))
    return out


def test_all_four_parlour_tips_are_measured_in_both_images_near_the_truth(lab):
    left, right, truth = _pair(lab)
    measured = measure_tips(lab.rig, left, right, truth + 1.0, scene="parlour", search_radius_px=15.0, sigma_px=0.7,
                            max_residual_px=6.0)
    for k, m in enumerate(measured):
        assert m.found and m.view == "stereo", (k, m.reason)
        assert np.linalg.norm(m.robot_mm - truth[k]) < 3.0, (k, m.robot_mm, truth[k])
        assert 4.0 < m.end_radius_mm < 16.0
        # an end's tip is less sure than a hole's (0.3 px): wider than the triangulation of 0.3 px clicks
        assert np.sqrt(np.linalg.eigvalsh(m.covariance_robot_mm2)).max() > 0.5


@pytest.mark.parametrize("d", [(3.0, 0.0, 0.0), (0.0, -3.0, 0.0), (0.0, 0.0, 3.0), (-2.0, 2.0, -2.0)])
def test_a_parlour_tip_moved_by_d_moves_its_tracked_estimate_by_d(lab, d):
    """Teat 2 moved d mm at 3 mm/s (a sway's speed) on the same instant's pairs: once it stops its
    estimate is d from where a tracker of the unmoved pairs has it, within the end measurement's own
    scatter (the detector's moved-teat test allows 3 mm; the filter averages a few pairs); the other
    three are where that tracker has them."""
    d = np.asarray(d, float)
    moved, still = _started(lab), _started(lab)
    unmoved = _pair(lab)
    for k in range(1, 26):
        fraction = min(1.0, max(0.0, (k - 5) / 10))
        left, right, _ = _pair(lab, 1, fraction * d)
        out = moved.step(left, right, k * PAIR_S)
        reference = still.step(unmoved[0], unmoved[1], k * PAIR_S)
    assert out.measured.all() and out.views == ["stereo"] * 4, out.lost_reasons
    shift = out.tips_mm - reference.tips_mm
    assert np.linalg.norm(shift[1] - d) < 1.0, (shift[1], d)
    for k in (0, 2, 3):
        assert np.linalg.norm(shift[k]) < 0.3, (k, shift[k])


def test_a_parlour_tip_hidden_in_one_image_is_followed_from_the_other(lab):
    """Teat 1 covered in the right image (as the effector covers it under the udder) while it moves
    3 mm across the left camera's view: it stays measured from the left image's line of sight, and
    its estimate moves by the move across that line against a tracker that sees it covered and not
    moving (the depth is held near the last stereo one); the others stay in stereo."""
    moved, still = _started(lab), _started(lab)
    unmoved = _pair(lab)
    for k in range(1, 6):
        for tracker in (moved, still):
            assert tracker.step(unmoved[0], unmoved[1], k * PAIR_S).measured.all()
    cover_at = lab.projections(unmoved[2][:1], T_S)["right"][0]
    T_left_robot = invert_transform(np.asarray(lab.rig.T_robot_camera, float))
    d = np.array([0.0, 3.0, 0.0])     # the robot's y: sideways in both images, across the left line of sight
    for k in range(6, 26):
        fraction = min(1.0, (k - 5) / 10)
        left, right, truth = _pair(lab, 0, fraction * d)
        out = moved.step(left, _hide(right, cover_at, 45), k * PAIR_S)
        reference = still.step(unmoved[0], _hide(unmoved[1], cover_at, 45), k * PAIR_S)
        for tracked in (out, reference):
            assert tracked.measured[0] and tracked.views[0] == "left", tracked.lost_reasons[0]
            assert tracked.views[1:] == ["stereo"] * 3, tracked.lost_reasons
    ray = transform_points(T_left_robot, reference.tips_mm[:1])[0]
    ray /= np.linalg.norm(ray)
    across = np.eye(3) - np.outer(ray, ray)
    shift = T_left_robot[:3, :3] @ (out.tips_mm[0] - reference.tips_mm[0])     # left camera frame
    expected = T_left_robot[:3, :3] @ d
    assert np.linalg.norm(across @ (shift - expected)) < 0.5, (shift, expected)
    assert np.linalg.norm(out.tips_mm[0] - truth[0]) < 3.0   # its depth held near the last stereo one
    assert np.abs(out.tips_mm[1:] - reference.tips_mm[1:]).max() < 0.3


@pytest.mark.parametrize("offset", [(15.0, 0.0, 0.0), (-15.0, 0.0, 0.0), (0.0, 15.0, 0.0), (0.0, -15.0, 0.0),
                                    (0.0, 0.0, -15.0), (0.0, 0.0, 20.0)])
def test_a_far_off_prediction_is_refused_not_locked_onto_another_feature(lab, offset):
    """Teat 1 predicted 15–20 mm from where it is (~50 px), the search the tracker's first one (10 px):
    no end there has its tip near the prediction — its own end is refused as too far, the udder's
    and the legs' outlines are no end — so it is not measured in either image; the others are."""
    left, right, truth = _pair(lab)
    predicted = truth.copy()
    predicted[0] += np.asarray(offset, float)
    measured = measure_tips(lab.rig, left, right, predicted, scene="parlour", search_radius_px=10.0, sigma_px=0.7,
                            max_residual_px=6.0)
    assert not measured[0].found and measured[0].view == "", measured[0]
    assert all(m.found for m in measured[1:]), [m.reason for m in measured]


def test_the_end_seed_is_the_end_circles_centre_and_its_tip_comes_back(lab):
    """end_seed_px inverts parlour_stereo.tip_pixels: from the detector's tip pixel and end radius
    to the end circle's centre it found; match_end from there gives that tip back."""
    left, right, _ = _pair(lab)
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    z_left = np.asarray(lab.rig.T_robot_camera, float)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    for match in detection.matches:
        circle = detection.candidates["left"][match.left]
        radius = circle.reading(match.readings[0])[1]
        teat = next(t for t in detection.teats if t.left is not None and np.hypot(*(t.left - circle.pixel)) < radius)
        seed = end_seed_px(lab.rig, "left", teat.left, radius, z_left)
        assert np.hypot(*(seed - circle.reading(match.readings[0])[0])) < 1.5, (seed, circle.pixel)
        found = match_end(left, teat.left, rig=lab.rig, side="left", up_camera=z_left, expected_radius_px=radius,
                          search_radius_px=10.0)
        # within a reading of it (the detector chose the outline both images agree on; one image alone
        # may take its dark rim's inner edge, a few pixels in)
        assert found.found and np.hypot(*(found.pixel - teat.left)) < 6.0, (found, teat.left)


def test_the_scene_is_checked_and_the_lab_keeps_its_holes(lab):
    left, right, truth = _pair(lab)
    with pytest.raises(ValueError, match="scene"):
        measure_tips(lab.rig, left, right, truth, scene="barn")
    with pytest.raises(ValueError, match="scene"):
        StereoTipTracker(lab.rig, scene="barn")
    with pytest.raises(ValueError, match="end_radius_mm"):
        measure_tips(lab.rig, left, right, truth, scene="parlour", end_radius_mm=-1.0)
    # the lab's hole matching on a parlour teat: no hole, nothing measured
    assert not any(m.found for m in measure_tips(lab.rig, left, right, truth, scene="lab"))
    assert StereoTipTracker(lab.rig).scene == "lab" and StereoTipTracker(lab.rig).sigma_px == 0.3
