"""The selection chain on the simulated lab's calibration: true pixels give the true tips."""

import json

import numpy as np
import pytest

from core.effector import EffectorConstants
from core.frames import invert_transform, transform_points
from core.teat_pattern import TeatPattern
from drivers.calibration_files import load_stereo_rig
from drivers.config_files import load_toml
from server.estimation import estimate_selection, selection_to_json

RIG = load_stereo_rig("calibration/sim_lab.yaml")
EFFECTOR = EffectorConstants.from_mapping(load_toml("effector.toml"))
TIPS = np.array(load_toml("world.toml")["world"]["rig"]["tips_mm"], dtype=float)


def _pixels(tips_robot):
    camera = transform_points(invert_transform(RIG.T_robot_camera), tips_robot)
    right = (RIG.R_right_left @ camera.T).T + RIG.T
    return RIG.left.project(camera), RIG.right.project(right)


def test_exact_pixels_recover_the_tips_and_a_reachable_placement():
    left, right = _pixels(TIPS)
    result = estimate_selection(RIG, EFFECTOR, left, right, frame_id=7)
    np.testing.assert_allclose(result.tips_robot_mm, TIPS, atol=1e-6)
    assert result.placement.reachable and result.usable and result.misid is None
    assert all(np.all(t.sigma_mm > 0) for t in result.teats)
    data = json.loads(json.dumps(selection_to_json(result)))
    assert data["frame_id"] == 7 and data["misidentification"]["status"] == "unchecked"
    assert [t["id"] for t in data["teats"]] == [1, 2, 3, 4]
    np.testing.assert_allclose(np.array(data["reprojected_px"]["left"]), left, atol=2e-3)
    np.testing.assert_allclose(np.array(data["reprojected_px"]["right"]), right, atol=2e-3)


def test_a_misidentified_teat_is_repaired_from_her_pattern():
    left, right = _pixels(TIPS)
    right = right.copy()
    right[1] += [60.0, -25.0]  # teat 2 picked on the background in the right image
    result = estimate_selection(RIG, EFFECTOR, left, right, cow_pattern=TeatPattern.from_tips(TIPS))
    assert result.misid is not None and result.misid.status == "repaired" and result.misid.repaired_teat == 2
    assert np.linalg.norm(result.tips_robot_mm[1] - TIPS[1]) < 5.0
    # the repaired teat is drawn where it really is, not where the wrong pick was
    true_left, true_right = _pixels(TIPS)
    assert np.linalg.norm(result.reprojected_px["right"][1] - true_right[1]) < 15.0


def test_each_teat_carries_its_final_estimate_and_its_measurement():
    """The repaired teat's estimate is her pattern's prediction (source "repaired"), its wrong
    measurement kept apart; the answer's robot_mm is what the placement used (issue 18)."""
    left, right = _pixels(TIPS)
    right = right.copy()
    right[1] += [60.0, -25.0]  # teat 2 picked on the background in the right image
    result = estimate_selection(RIG, EFFECTOR, left, right, cow_pattern=TeatPattern.from_tips(TIPS))
    assert result.misid.status == "repaired" and result.misid.repaired_teat == 2
    final = result.estimates
    assert [t.teat for t in final] == [1, 2, 3, 4]
    assert [t.source for t in final] == ["stereo", "repaired", "stereo", "stereo"]
    np.testing.assert_allclose([t.robot_mm for t in final], result.tips_robot_mm, atol=1e-9)
    np.testing.assert_allclose(final[1].measured_robot_mm, result.teats[1].robot_mm)  # the wrong pick, kept
    assert np.linalg.norm(final[1].measured_robot_mm - TIPS[1]) > 10.0
    np.testing.assert_allclose(final[1].covariance_robot_mm2, result.misid.repaired_cov_mm2)
    np.testing.assert_allclose(final[1].sigma_mm, np.sqrt(np.diag(result.misid.repaired_cov_mm2)))
    # its camera-frame position is the same point, and its right residual says how far the wrong click was
    np.testing.assert_allclose(transform_points(RIG.T_robot_camera, final[1].camera_mm[None])[0], final[1].robot_mm,
                               atol=1e-6)
    assert final[1].residual_px[1] > 30.0
    data = json.loads(json.dumps(selection_to_json(result), allow_nan=False))
    np.testing.assert_allclose([t["robot_mm"] for t in data["teats"]], data["tips_robot_mm"], atol=1e-3)
    assert data["teats"][1]["source"] == "repaired"
    np.testing.assert_allclose(data["teats"][1]["measured_robot_mm"], result.teats[1].robot_mm, atol=1e-3)
    for teat in (data["teats"][0], data["teats"][2], data["teats"][3]):
        assert teat["source"] == "stereo" and teat["measured_robot_mm"] == teat["robot_mm"]


def test_a_relabelled_teat_carries_the_measurement_that_is_that_teat():
    left, right = _pixels(TIPS)
    order = [1, 0, 2, 3]  # teats 1 and 2 clicked in each other's places
    result = estimate_selection(RIG, EFFECTOR, left[order], right[order], cow_pattern=TeatPattern.from_tips(TIPS))
    assert result.misid.status == "ok" and result.misid.relabelled, result.misid.reason
    np.testing.assert_allclose([t.robot_mm for t in result.estimates], TIPS, atol=1e-4)
    np.testing.assert_allclose([t.measured_robot_mm for t in result.estimates], TIPS, atol=1e-4)
    assert [t.teat for t in result.estimates] == [1, 2, 3, 4]
    assert [t.source for t in result.estimates] == ["stereo"] * 4


def test_not_visible_teats_have_no_measurement():
    left, right = _pixels(TIPS)
    result = estimate_selection(RIG, EFFECTOR, left, _hide(right, 0), cow_pattern=TeatPattern.from_tips(TIPS))
    data = selection_to_json(result)
    assert data["teats"][0]["source"] == "pattern" and data["teats"][0]["measured_robot_mm"] is None
    assert data["teats"][1]["measured_robot_mm"] == data["teats"][1]["robot_mm"]


def test_bad_pixels_name_the_field():
    left, right = _pixels(TIPS)
    with pytest.raises(ValueError, match=r"right\[2\]: pixel .* outside"):
        bad = right.copy()
        bad[2] = [5000, 10]
        estimate_selection(RIG, EFFECTOR, left, bad)
    with pytest.raises(ValueError, match=r"left: expected shape \(4, 2\)"):
        estimate_selection(RIG, EFFECTOR, left[:3], right)
    with pytest.raises(ValueError, match="T_robot_camera"):
        estimate_selection(RIG.with_T_robot_camera(None), EFFECTOR, left, right)


# -- a teat not visible in one image (placed from her stored pattern, core/pattern_fit.py) --------------


def _hide(pixels, *rows):
    out = np.array(pixels, dtype=float)
    out[list(rows)] = np.nan
    return out


def test_teats_not_visible_in_one_image_are_placed_from_her_stored_pattern():
    left, right = _pixels(TIPS)
    pattern = TeatPattern.from_tips(TIPS)
    result = estimate_selection(RIG, EFFECTOR, left, _hide(right, 0, 2), cow_pattern=pattern)
    np.testing.assert_allclose(result.tips_robot_mm, TIPS, atol=1e-4)
    assert [t.source for t in result.teats] == ["pattern", "stereo", "pattern", "stereo"]
    assert result.usable and result.misid.status == "ok" and "teat 1 (right image)" in result.misid.reason
    placed = result.teats[0]
    assert np.isnan(placed.residual_px[1]) and np.all(placed.sigma_mm >= 0.5)  # the pattern's own σ is in it
    data = json.loads(json.dumps(selection_to_json(result), allow_nan=False))  # valid JSON: no NaN anywhere
    assert [t["source"] for t in data["teats"]] == ["pattern", "stereo", "pattern", "stereo"]
    assert data["teats"][0]["residual_px"][1] is None


def test_without_a_stored_pattern_a_teat_not_visible_is_refused_naming_it():
    left, right = _pixels(TIPS)
    with pytest.raises(ValueError, match=r"^left\[1\]: teat 2 is not clicked in the left image.*no stored"):
        estimate_selection(RIG, EFFECTOR, _hide(left, 1), right)


@pytest.mark.parametrize("value, match", [((np.nan, 10.0), r"right\[3\].*NaN for both"),
                                          ((np.inf, 10.0), r"right\[3\].*finite")])
def test_half_a_pixel_or_an_infinite_one_is_refused(value, match):
    left, right = _pixels(TIPS)
    right = np.array(right)
    right[3] = value
    with pytest.raises(ValueError, match=match):
        estimate_selection(RIG, EFFECTOR, left, right, cow_pattern=TeatPattern.from_tips(TIPS))


def test_clicks_that_do_not_fit_her_pattern_are_refused_like_a_misidentification():
    left, right = _pixels(TIPS)
    other = TIPS.copy()
    other[1, :2] += (25.0, -15.0)  # her pattern with teat 2 far from where it is clicked now
    result = estimate_selection(RIG, EFFECTOR, left, _hide(right, 0), cow_pattern=TeatPattern.from_tips(other))
    assert result.misid.status == "rejected" and "do not fit" in result.misid.reason and not result.usable
