"""CameraModel: projection against OpenCV, analytic Jacobian, undistortion round trips, validation."""

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.camera import CameraModel
from tests.core.thesis_rig import LEFT, RIGHT


@st.composite
def cameras(draw, skew=True):
    """Plausible cameras: distortion bounded so the model stays invertible over the image."""
    f = draw(st.floats(1500, 3000))
    aspect = draw(st.floats(0.98, 1.02))
    width = draw(st.integers(640, 1600))
    height = draw(st.integers(480, 1200))
    cc = [width / 2 + draw(st.floats(-30, 30)), height / 2 + draw(st.floats(-30, 30))]
    kc = [draw(st.floats(-0.25, 0.25)), draw(st.floats(-0.3, 0.3)), draw(st.floats(-2e-3, 2e-3)),
          draw(st.floats(-2e-3, 2e-3)), draw(st.floats(-0.1, 0.1))]
    alpha_c = draw(st.floats(-1e-3, 1e-3)) if skew else 0.0
    return CameraModel([f, f * aspect], cc, alpha_c, kc, width, height)


def image_grid(camera: CameraModel, n: int = 41) -> np.ndarray:
    """Pixels over the whole image area, including its four extreme corners."""
    u, v = np.meshgrid(np.linspace(-0.5, camera.width_px - 0.5, n), np.linspace(-0.5, camera.height_px - 0.5, n))
    return np.column_stack([u.ravel(), v.ravel()])


def test_K_and_dist_coeffs_follow_bouguet_names():
    camera = CameraModel([1000.0, 1010.0], [320.0, 240.0], 0.01, [0.1, -0.2, 0.001, 0.002, 0.03], 640, 480)
    np.testing.assert_array_equal(camera.K, [[1000.0, 10.0, 320.0], [0.0, 1010.0, 240.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(camera.dist_coeffs, [0.1, -0.2, 0.001, 0.002, 0.03])
    assert camera.image_size == (640, 480)


def test_principal_point_projects_to_cc():
    np.testing.assert_allclose(LEFT.project([[0.0, 0.0, 700.0]]), [LEFT.cc], atol=1e-12)


@given(cameras(skew=False), st.integers(0, 2**32 - 1))
def test_project_matches_opencv(camera, seed):
    points = np.random.default_rng(seed).uniform([-250, -200, 400], [250, 200, 1200], (50, 3))
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K, camera.dist_coeffs)
    np.testing.assert_allclose(camera.project(points), expected[:, 0], atol=1e-9)


@given(cameras(), st.integers(0, 2**32 - 1))
def test_jacobian_matches_central_differences(camera, seed):
    points = np.random.default_rng(seed).uniform([-250, -200, 400], [250, 200, 1200], (20, 3))
    pixels, J = camera.project_with_jacobian(points)
    np.testing.assert_allclose(pixels, camera.project(points), atol=1e-9)
    h = 1e-3  # mm; the truncation error of a central difference is O(h²)
    numeric = np.stack([(camera.project(points + h * e) - camera.project(points - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-7)


def test_jacobian_detects_a_wrong_tangential_term():
    """The test above would fail for a Jacobian missing the p2 term: check that it is not zero."""
    camera = CameraModel([2000.0, 2000.0], [640.0, 480.0], 0.0, [0, 0, 0, 0.01, 0], 1280, 960)
    no_p2 = CameraModel([2000.0, 2000.0], [640.0, 480.0], 0.0, [0, 0, 0, 0.0, 0], 1280, 960)
    point = np.array([[100.0, 80.0, 700.0]])
    assert np.abs(camera.project_with_jacobian(point)[1] - no_p2.project_with_jacobian(point)[1]).max() > 1e-4


@given(cameras())
def test_undistort_then_distort_is_identity_over_the_whole_image(camera):
    pixels = image_grid(camera)
    again = camera.normalized_to_pixels(camera.undistort_pixels(pixels))
    assert np.abs(again - pixels).max() < 1e-9


@pytest.mark.parametrize("camera", [LEFT, RIGHT], ids=["table3.1-left", "table3.1-right"])
def test_table_3_1_round_trip_including_corners(camera):
    pixels = image_grid(camera, 101)
    assert np.abs(camera.normalized_to_pixels(camera.undistort_pixels(pixels)) - pixels).max() < 1e-9
    # Thesis §3.2.2 / Fig. 3.10: radial distortion reaches ~14 px at the top-left corner.
    corner = np.array([[0.0, 0.0]])
    shift = np.linalg.norm(camera.K[:2, :2] @ camera.undistort_pixels(corner)[0] + camera.cc - corner[0])
    assert 5.0 < shift < 25.0


@given(cameras(), st.integers(0, 2**32 - 1))
def test_undistort_inverts_project(camera, seed):
    points = np.random.default_rng(seed).uniform([-150, -120, 600], [150, 120, 900], (30, 3))
    normalized = camera.undistort_pixels(camera.project(points))
    np.testing.assert_allclose(normalized, points[:, :2] / points[:, 2:], atol=1e-12)


def test_undistort_matches_opencv():
    pixels = image_grid(LEFT, 21)
    expected = cv2.undistortPoints(pixels[:, None, :], LEFT.K, LEFT.dist_coeffs, None, None, None,
                                       (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))[:, 0]
    np.testing.assert_allclose(LEFT.undistort_pixels(pixels), expected, atol=1e-9)


def test_project_accepts_one_point_and_many():
    assert LEFT.project([1.0, 2.0, 700.0]).shape == (1, 2)
    assert LEFT.project(np.ones((1000, 3)) * [1, 2, 700]).shape == (1000, 2)
    assert LEFT.project(np.zeros((0, 3))).shape == (0, 2)


@pytest.mark.parametrize("z", [0.0, -5.0])
def test_points_behind_the_camera_are_refused_by_name(z):
    with pytest.raises(ValueError, match="points_cam"):
        LEFT.project([[0.0, 0.0, 700.0], [1.0, 1.0, z]])
    with pytest.raises(ValueError, match="points_cam"):
        LEFT.project_with_jacobian([[1.0, 1.0, z]])
    np.testing.assert_array_equal(LEFT.in_front([[0.0, 0.0, 700.0], [1.0, 1.0, z]]), [True, False])


def test_contains_pixels():
    mask = LEFT.contains_pixels([[0, 0], [-0.5, -0.5], [1359.5, 1023.5], [-0.6, 10], [10, 1024]])
    np.testing.assert_array_equal(mask, [True, True, True, False, False])


@pytest.mark.parametrize("kwargs, name", [
    (dict(fc=[1000.0]), "fc"),
    (dict(fc=[1000.0, -1.0]), "fc"),
    (dict(cc=[np.nan, 1.0]), "cc"),
    (dict(kc=[0.0, 0.0, 0.0, 0.0]), "kc"),
    (dict(alpha_c=np.inf), "alpha_c"),
    (dict(width_px=0), "width_px"),
    (dict(height_px=480.5), "height_px"),
])
def test_invalid_parameters_are_refused_by_name(kwargs, name):
    base = dict(fc=[1000.0, 1000.0], cc=[320.0, 240.0], alpha_c=0.0, kc=[0.0] * 5, width_px=640, height_px=480)
    with pytest.raises(ValueError, match=name):
        CameraModel(**(base | kwargs))


def test_bad_pixel_and_point_shapes_are_refused_by_name():
    with pytest.raises(ValueError, match="pixels"):
        LEFT.undistort_pixels([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="normalized"):
        LEFT.normalized_to_pixels([[np.nan, 0.0]])
    with pytest.raises(ValueError, match="points_cam"):
        LEFT.project([[1.0, 2.0]])


def test_camera_is_immutable_and_compares_by_value():
    copy = CameraModel(LEFT.fc, LEFT.cc, LEFT.alpha_c, LEFT.kc, LEFT.width_px, LEFT.height_px)
    assert copy == LEFT and copy != RIGHT
    with pytest.raises(ValueError):
        LEFT.fc[0] = 1.0
    with pytest.raises(AttributeError):
        LEFT.alpha_c = 1.0  # type: ignore[misc]


@given(st.lists(st.tuples(st.floats(0, 1391), st.floats(0, 1039)), min_size=9, max_size=40), st.sampled_from([LEFT, RIGHT]))
def test_a_few_points_undistort_as_many_do(pixels, camera):
    """Up to eight points go through the float path, more through numpy's: the same answer (to the last
    bits: a converged point may take one more Newton step in one of them), and both invert the distortion."""
    pixels = np.asarray(pixels)
    together = camera.undistort_pixels(pixels)
    in_fours = np.concatenate([camera.undistort_pixels(pixels[i:i + 4]) for i in range(0, len(pixels), 4)])
    np.testing.assert_allclose(in_fours, together, rtol=0, atol=1e-14)
    np.testing.assert_allclose(camera.normalized_to_pixels(in_fours), pixels, rtol=0, atol=1e-8)
