"""The udder's shift from lines of sight (core/vision/udder_shift.py): two cameras fix all three axes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.vision.udder_shift import shift_from_lines_of_sight

# two floor cameras 200 mm apart looking up at teats ~600 mm away (robot frame, mm)
CENTRES = {"left": np.array([1500.0, -100.0, 100.0]), "right": np.array([1500.0, 100.0, 100.0])}
TIPS = np.array([[1450.0, -60.0, 700.0], [1560.0, -50.0, 705.0], [1450.0, 60.0, 700.0], [1560.0, 70.0, 705.0]])
ACROSS_MM, ALONG_MM = 0.1, 5.0


def _line_measurement(centre, tip_now, anchor):
    """The line of sight through tip_now, as a tracker's ray constraint near the anchor: (point, covariance)."""
    direction = (tip_now - centre) / np.linalg.norm(tip_now - centre)
    point = centre + ((anchor - centre) @ direction) * direction
    along = np.outer(direction, direction)
    return point, ACROSS_MM ** 2 * (np.eye(3) - along) + ALONG_MM ** 2 * along


def _measure(views, shift):
    anchors, points, covs = [], [], []
    for tip, side in zip(TIPS, views):
        point, cov = _line_measurement(CENTRES[side], tip + shift, tip)
        anchors.append(tip)
        points.append(point)
        covs.append(cov)
    return np.array(anchors), np.array(points), np.array(covs)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3))
def test_tips_seen_by_both_cameras_give_the_whole_shift_depth_included(shift):
    """Two tips in the left image only, two in the right only: the shift in all three axes."""
    shift = np.array(shift)
    found, cov = shift_from_lines_of_sight(*_measure(["left", "left", "right", "right"], shift))
    np.testing.assert_allclose(found, shift, atol=0.05 + 0.02 * np.linalg.norm(shift))
    assert np.sqrt(np.linalg.eigvalsh(cov).max()) < 1.0  # every direction pinned down


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3))
def test_one_camera_alone_still_gives_the_shift_from_its_lines_spread_over_the_udder(shift):
    """Four tips in one image: a translation moves their pixels differently (their lines of sight
    spread ~10° over the udder), so even along the lines the shift is found, to a fraction of a mm."""
    shift = np.array(shift)
    found, cov = shift_from_lines_of_sight(*_measure(["left"] * 4, shift))
    np.testing.assert_allclose(found, shift, atol=0.1 + 0.03 * np.linalg.norm(shift))
    assert np.sqrt(np.linalg.eigvalsh(cov).max()) < 1.0


def test_one_tip_in_one_image_gives_the_shift_across_its_line_only():
    shift = np.array([1.0, 2.0, 3.0])
    anchors, points, covs = _measure(["left"], shift)
    found, cov = shift_from_lines_of_sight(anchors[:1], points[:1], covs[:1], prior_sigma_mm=5.0)
    direction = (TIPS[0] + shift - CENTRES["left"])
    direction /= np.linalg.norm(direction)
    across = lambda v: v - (v @ direction) * direction  # noqa: E731
    np.testing.assert_allclose(across(found), across(shift), atol=0.05)
    assert abs(found @ direction) < 0.05                             # nothing fixes it along the line
    assert np.sqrt(direction @ cov @ direction) == pytest.approx(5.0, rel=0.01)   # the prior's σ there


def test_no_lines_is_no_shift_at_the_prior_and_bad_input_is_named():
    found, cov = shift_from_lines_of_sight(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), prior_sigma_mm=5.0)
    np.testing.assert_allclose(found, 0.0)
    np.testing.assert_allclose(cov, 25.0 * np.eye(3))
    anchors, points, covs = _measure(["left", "left", "right", "right"], np.zeros(3))
    with pytest.raises(ValueError, match="points_mm"):
        shift_from_lines_of_sight(anchors, points[:3], covs)
    with pytest.raises(ValueError, match="covariances_mm2"):
        shift_from_lines_of_sight(anchors, points, -covs)
    with pytest.raises(ValueError, match="prior_sigma_mm"):
        shift_from_lines_of_sight(anchors, points, covs, prior_sigma_mm=0.0)
