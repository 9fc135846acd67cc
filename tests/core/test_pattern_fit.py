"""Fitting a cow's stored teat pattern to incomplete clicks: round trips, invariance, noise, bad input."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.frames import make_transform, rotation_z
from core.pattern_fit import PatternFit, fit_pattern_to_clicks
from core.teat_pattern import TeatPattern
from drivers.calibration_files import load_stereo_rig
from server.estimation import reproject_tips

_M = np.array([[-0.10, 0.75, 0.65, 1165.7], [-0.99, 0.01, -0.16, 176.6], [-0.12, -0.66, 0.74, 108.6], [0, 0, 0, 1]])
TIPS = np.array([[1591.8, 95.9, 549.0], [1733.1, 139.3, 551.0], [1592.4, 20.0, 547.2], [1732.1, -19.0, 551.6]])

# Which image(s) each teat is clicked in: "L", "R" or "LR". Allowed: every teat in at least one
# image and at least two teats in both.
ALLOWED = [combo for combo in itertools.product(("L", "R", "LR"), repeat=4) if combo.count("LR") >= 2]


def _nearest_rotation(M):
    U, _, Vt = np.linalg.svd(M[:3, :3])
    T = M.copy()
    T[:3, :3] = U @ Vt
    return T


@pytest.fixture(scope="module")
def rig():
    return load_stereo_rig("calibration/thesis_table_3_1.yaml").with_T_robot_camera(_nearest_rotation(_M))


@pytest.fixture(scope="module")
def pattern():
    return TeatPattern.from_tips(TIPS)


def _clicks(rig, tips, combo):
    """Exact pixels of `tips` with the rows of the images a teat is not clicked in set to NaN."""
    pixels = reproject_tips(rig, tips)
    left, right = pixels["left"].copy(), pixels["right"].copy()
    for i, where in enumerate(combo):
        if "L" not in where:
            left[i] = np.nan
        if "R" not in where:
            right[i] = np.nan
    return left, right


REAR_MISSING_RIGHT = ("L", "LR", "L", "LR")   # teats 1 and 3 above the top of the right image


def test_the_test_scene_is_in_both_images(rig):
    pixels = reproject_tips(rig, TIPS)
    for side, camera in (("left", rig.left), ("right", rig.right)):
        assert np.all(camera.contains_pixels(pixels[side])), side


def test_round_trip_for_every_allowed_subset_of_clicks(rig, pattern):
    assert len(ALLOWED) == 33
    _, T_true = TeatPattern.from_tips_with_pose(TIPS)
    for combo in ALLOWED:
        left, right = _clicks(rig, TIPS, combo)
        fit = fit_pattern_to_clicks(rig, pattern, left, right)
        assert isinstance(fit, PatternFit)
        np.testing.assert_allclose(fit.tips_robot_mm, TIPS, atol=1e-6, err_msg=str(combo))
        np.testing.assert_allclose(fit.T_robot_cluster, T_true, atol=1e-9, err_msg=str(combo))
        np.testing.assert_allclose(fit.tips_robot_mm, pattern.tips_in(fit.T_robot_cluster), atol=1e-12)
        assert fit.rms_px < 1e-6, combo
        for side, letter in (("left", "L"), ("right", "R")):
            expected = np.array([letter in where for where in combo])
            np.testing.assert_array_equal(fit.clicked[side], expected)
            assert np.all(np.isnan(fit.residual_px[side][~expected]))
            assert np.all(fit.residual_px[side][expected] < 1e-6)


def test_pose_is_a_yaw_and_a_translation_only(rig, pattern):
    fit = fit_pattern_to_clicks(rig, pattern, *_clicks(rig, TIPS, REAR_MISSING_RIGHT))
    R = fit.T_robot_cluster[:3, :3]
    np.testing.assert_allclose(R[2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fit.T_robot_cluster[3], [0, 0, 0, 1])
    assert fit.covariance_robot_mm2.shape == (4, 3, 3)


@settings(max_examples=60, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-150, 150), st.floats(-150, 150), st.floats(-60, 60),
       st.sampled_from(ALLOWED))
def test_moving_and_turning_the_cow_still_recovers_her(rig, pattern, yaw, dx, dy, dz, combo):
    centre = TIPS.mean(axis=0)
    moved = (TIPS - centre) @ rotation_z(yaw).T + centre + [dx, dy, dz]
    fit = fit_pattern_to_clicks(rig, pattern, *_clicks(rig, moved, combo))
    np.testing.assert_allclose(fit.tips_robot_mm, moved, atol=1e-6)
    assert fit.rms_px < 1e-6


def test_residuals_are_the_reprojection_distances_of_the_fitted_tips(rig, pattern):
    left, right = _clicks(rig, TIPS, ("LR", "LR", "LR", "R"))
    left[1] += [4.0, -3.0]          # a bad click on teat 2 in the left image
    fit = fit_pattern_to_clicks(rig, pattern, left, right)
    reprojected = reproject_tips(rig, fit.tips_robot_mm)
    for side, clicks in (("left", left), ("right", right)):
        np.testing.assert_allclose(fit.residual_px[side], np.linalg.norm(reprojected[side] - clicks, axis=1),
                                   rtol=1e-9, atol=1e-9)
    assert np.isnan(fit.residual_px["left"][3])
    all_residuals = np.concatenate([fit.residual_px["left"][:3], fit.residual_px["right"]])
    assert fit.rms_px == pytest.approx(np.sqrt(np.mean(all_residuals**2)))
    assert 0.5 < fit.rms_px < 5.0
    assert fit.residual_px["left"][1] == np.nanmax(all_residuals)


def test_covariance_scales_with_sigma_squared(rig, pattern):
    clicks = _clicks(rig, TIPS, REAR_MISSING_RIGHT)
    one = fit_pattern_to_clicks(rig, pattern, *clicks, sigma_px=1.0)
    two = fit_pattern_to_clicks(rig, pattern, *clicks, sigma_px=2.0)
    np.testing.assert_allclose(two.covariance_robot_mm2, 4 * one.covariance_robot_mm2, rtol=1e-9)
    np.testing.assert_allclose(two.tips_robot_mm, one.tips_robot_mm)


def test_noise_spread_matches_the_reported_covariance(rig, pattern):
    """N(0, 1 px) clicks, teats 1 and 3 missing from the right image: the spread agrees with the covariance."""
    rng = np.random.default_rng(20261212)
    left, right = _clicks(rig, TIPS, REAR_MISSING_RIGHT)
    trials = 300
    errors = np.empty((trials, 4, 3))
    mahalanobis2 = np.empty((trials, 4))
    for k in range(trials):
        fit = fit_pattern_to_clicks(rig, pattern, left + rng.normal(size=(4, 2)), right + rng.normal(size=(4, 2)),
                                    sigma_px=1.0)
        errors[k] = fit.tips_robot_mm - TIPS
        mahalanobis2[k] = [e @ np.linalg.solve(C, e) for e, C in zip(errors[k], fit.covariance_robot_mm2)]
    hidden = [0, 2]
    # χ²(3) has mean 3 and variance 6: over 2 × 300 draws the mean's σ is 0.1 (the two teats are correlated,
    # so allow ~4σ of the worst case); a covariance off by a factor 1.5 would give 2 or 4.5.
    assert mahalanobis2[:, hidden].mean() == pytest.approx(3.0, abs=0.5)
    assert mahalanobis2.mean() == pytest.approx(3.0, abs=0.4)
    reported_std = np.sqrt(np.einsum("nii->ni", fit_pattern_to_clicks(rig, pattern, left, right).covariance_robot_mm2))
    np.testing.assert_allclose(errors[:, hidden].std(axis=0), reported_std[hidden], rtol=0.2)
    assert np.all(reported_std[hidden] < 3.0)        # a few mm at most (≈ 0.5 mm per axis here)
    assert np.all(np.abs(errors.mean(axis=0)) < 0.2)  # no bias beyond sampling


# --- bad input ----------------------------------------------------------------------------------

def test_bad_shapes_are_refused(rig, pattern):
    left, right = _clicks(rig, TIPS, ("LR",) * 4)
    with pytest.raises(ValueError, match=r"pixels_left: expected shape \(4, 2\)"):
        fit_pattern_to_clicks(rig, pattern, left[:3], right)
    with pytest.raises(ValueError, match=r"pixels_right: expected shape \(4, 2\)"):
        fit_pattern_to_clicks(rig, pattern, left, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="pixels_right: expected numbers"):
        fit_pattern_to_clicks(rig, pattern, left, "four clicks")
    with pytest.raises(ValueError, match="rig: expected a StereoRig"):
        fit_pattern_to_clicks(None, pattern, left, right)
    with pytest.raises(ValueError, match="pattern: expected a TeatPattern"):
        fit_pattern_to_clicks(rig, TIPS, left, right)


def test_rig_without_robot_pose_is_refused(rig, pattern):
    with pytest.raises(ValueError, match=r"rig\.T_robot_camera: not set"):
        fit_pattern_to_clicks(rig.with_T_robot_camera(None), pattern, *_clicks(rig, TIPS, ("LR",) * 4))


def test_a_teat_clicked_in_neither_image_is_refused(rig, pattern):
    left, right = _clicks(rig, TIPS, ("LR",) * 4)
    left[1] = right[1] = np.nan
    with pytest.raises(ValueError, match=r"pixels_left\[1\] and pixels_right\[1\]: teat 2 is clicked in neither image; "
                                         "click it in at least one"):
        fit_pattern_to_clicks(rig, pattern, left, right)


def test_fewer_than_two_teats_in_both_images_is_refused(rig, pattern):
    with pytest.raises(ValueError, match=r"pixels_left/pixels_right: only teat 3 is clicked in both images; "
                                         "the pattern's pose needs two"):
        fit_pattern_to_clicks(rig, pattern, *_clicks(rig, TIPS, ("L", "R", "LR", "L")))
    with pytest.raises(ValueError, match=r"pixels_left/pixels_right: no teat is clicked in both images"):
        fit_pattern_to_clicks(rig, pattern, *_clicks(rig, TIPS, ("L", "R", "R", "L")))


@pytest.mark.parametrize("sigma", [0.0, -1.0, np.inf, np.nan])
def test_sigma_must_be_positive_and_finite(rig, pattern, sigma):
    with pytest.raises(ValueError, match="sigma_px"):
        fit_pattern_to_clicks(rig, pattern, *_clicks(rig, TIPS, ("LR",) * 4), sigma_px=sigma)


def test_a_clicked_pixel_must_be_finite(rig, pattern):
    left, right = _clicks(rig, TIPS, ("LR",) * 4)
    bad = right.copy()
    bad[2, 0] = np.inf
    with pytest.raises(ValueError, match=r"pixels_right\[2\]: teat 3's pixel .* is not finite"):
        fit_pattern_to_clicks(rig, pattern, left, bad)
    half = left.copy()
    half[0, 1] = np.nan
    with pytest.raises(ValueError, match=r"pixels_left\[0\]: teat 1 has one coordinate NaN"):
        fit_pattern_to_clicks(rig, pattern, half, right)


def test_the_fit_is_a_minimum_of_the_reprojection_error(rig, pattern):
    """With noisy clicks, every small change of yaw or translation raises the summed squared pixel error."""
    rng = np.random.default_rng(7)
    left, right = _clicks(rig, TIPS, REAR_MISSING_RIGHT)
    left, right = left + rng.normal(size=(4, 2)), right + rng.normal(size=(4, 2))
    fit = fit_pattern_to_clicks(rig, pattern, left, right)

    def cost(T_robot_cluster):
        pixels = reproject_tips(rig, pattern.tips_in(T_robot_cluster))
        return np.nansum((pixels["left"] - left) ** 2) + np.nansum((pixels["right"] - right) ** 2)

    best = cost(fit.T_robot_cluster)
    n_clicked = fit.clicked["left"].sum() + fit.clicked["right"].sum()
    assert fit.rms_px == pytest.approx(np.sqrt(best / n_clicked))
    for axis in range(4):
        for sign in (-1, 1):
            delta = np.zeros(4)
            delta[axis] = sign * (1e-3 if axis == 0 else 0.05)   # rad, mm
            moved = fit.T_robot_cluster.copy()
            moved[:3, :3] = rotation_z(delta[0]) @ moved[:3, :3]
            moved[:3, 3] += delta[1:]
            assert cost(moved) > best, (axis, sign)
