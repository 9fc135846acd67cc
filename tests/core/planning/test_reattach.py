"""core/planning/reattach.py: the re-attach search along the cameras' line of sight."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.frames import make_transform
from core.planning.reattach import (line_of_sight_xy, reattach_aim_offsets_mm, retry_offset_along_mm,
                                    stereo_centre_robot_mm)
from core.triangulation import triangulate
from drivers.calibration_files import load_stereo_rig

# The thesis's Table 3.1 stereo calibration, placed under a stall as the default rig config puts it
# (cameras ~1.2 m behind and ~0.45 m below the udder, looking forwards and up).
T_ROBOT_CAMERA = np.array([[-0.10, 0.75, 0.65, 1165.7],
                           [-0.99, 0.01, -0.16, 176.6],
                           [-0.12, -0.66, 0.74, 108.6],
                           [0.0, 0.0, 0.0, 1.0]])
TIPS = np.array([[1591.8, 95.9, 549.0], [1733.1, 139.3, 551.0], [1592.4, 20.0, 547.2], [1732.1, -19.0, 551.6]])


def _rig():
    R = T_ROBOT_CAMERA[:3, :3]
    u, _, vt = np.linalg.svd(R)  # the printed matrix is rounded: its nearest rotation
    return load_stereo_rig("calibration/thesis_table_3_1.yaml").with_T_robot_camera(
        make_transform(u @ vt, T_ROBOT_CAMERA[:3, 3]))


def test_the_retry_sequence_alternates_sides_and_widens():
    d = 4.0
    assert [retry_offset_along_mm(k, d) for k in range(6)] == [0.0, 4.0, -4.0, 8.0, -8.0, 12.0]


@given(st.integers(1, 40), st.floats(0.1, 20.0))
def test_each_pair_of_retries_searches_both_sides_equally(pair, d):
    a, b = retry_offset_along_mm(2 * pair - 1, d), retry_offset_along_mm(2 * pair, d)
    assert a == pytest.approx(-b) and a == pytest.approx(pair * d)


@pytest.mark.parametrize("retry, offset, field", [(-1, 4.0, "retry"), (1.5, 4.0, "retry"), (True, 4.0, "retry"),
                                                  (1, 0.0, "offset_mm"), (1, float("nan"), "offset_mm")])
def test_bad_inputs_name_the_field(retry, offset, field):
    with pytest.raises(ValueError, match=field):
        retry_offset_along_mm(retry, offset)


@given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-math.pi, math.pi))
def test_the_line_of_sight_is_a_horizontal_unit_vector_that_moves_with_the_scene(dx, dy, angle):
    centre = np.array([1168.5, 93.2, 115.3])
    d = line_of_sight_xy(TIPS, centre)
    np.testing.assert_allclose(np.hypot(d[:, 0], d[:, 1]), 1.0)
    shift = np.array([dx, dy, 0.0])
    np.testing.assert_allclose(line_of_sight_xy(TIPS + shift, centre + shift), d, atol=1e-9)  # translation
    c, s = math.cos(angle), math.sin(angle)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(line_of_sight_xy(TIPS @ Rz.T, Rz @ centre), d @ Rz[:2, :2].T, atol=1e-9)  # rotation


def test_a_tip_straight_above_the_cameras_has_no_search_direction():
    with pytest.raises(ValueError, match=r"tips_robot_mm\[0\].*straight above"):
        line_of_sight_xy([[10.0, 20.0, 500.0]], [10.2, 20.1, 0.0])


def test_only_retried_cups_move_and_each_along_its_own_line_of_sight():
    centre = np.array([1168.5, 93.2, 115.3])
    offsets = reattach_aim_offsets_mm(TIPS, centre, [0, 1, 0, 2], 4.0)
    np.testing.assert_array_equal(offsets[[0, 2]], 0.0)
    d = line_of_sight_xy(TIPS, centre)
    np.testing.assert_allclose(offsets[1], 4.0 * d[1])
    np.testing.assert_allclose(offsets[3], -4.0 * d[3])
    with pytest.raises(ValueError, match="retries"):
        reattach_aim_offsets_mm(TIPS, centre, [0, 1, 0], 4.0)


def test_the_stereo_centre_is_the_midpoint_of_the_camera_centres():
    rig = _rig()
    centre = stereo_centre_robot_mm(rig)
    T = np.asarray(rig.T_robot_camera)
    left = T[:3, 3]
    right = T[:3, :3] @ (-rig.R_right_left.T @ rig.T) + T[:3, 3]
    np.testing.assert_allclose(centre, 0.5 * (left + right))
    with pytest.raises(ValueError, match="T_robot_camera"):
        stereo_centre_robot_mm(rig.with_T_robot_camera(None))


def test_the_search_runs_along_the_major_axis_of_the_triangulation_error():
    """The reason for the direction: a pixel's error moves a triangulated tip mostly along the line
    of sight (its covariance's major horizontal axis), here on the thesis's own calibration."""
    rig = _rig()
    T_camera_robot = np.linalg.inv(np.asarray(rig.T_robot_camera))
    tips_camera = TIPS @ T_camera_robot[:3, :3].T + T_camera_robot[:3, 3]
    left = rig.left.project(tips_camera)
    right = rig.right.project(tips_camera @ rig.R_right_left.T + rig.T)
    result = triangulate(rig, left, right, method="optimal", sigma_px=1.0)
    R = np.asarray(rig.T_robot_camera)[:3, :3]
    d = line_of_sight_xy(TIPS, stereo_centre_robot_mm(rig))
    for n in range(4):
        C = (R @ result.covariance_mm2[n] @ R.T)[:2, :2]
        values, vectors = np.linalg.eigh(C)
        assert values[1] > 10.0 * values[0]                    # the error is nearly one-dimensional...
        assert abs(float(vectors[:, 1] @ d[n])) > 0.99          # ...along the line of sight
