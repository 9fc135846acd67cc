"""Snap-to-marker (issue 7): the camera→robot procedure measures the effector's marker from the
IMAGES — a pair read from the lab's cameras after the robot stopped, the simulated world drawing
the marker on the robot twin's true flange — and rejects poses whose snap fails or whose two snaps
disagree (epipolar check). The true projection (and RenderedMarkerFeed, an unoccluded view with
the rig taken down, for doctored images) is only the oracle."""

import numpy as np
import pytest

from core.frames import make_transform, transform_points
from core.stereo_rig import StereoRig
from server.calibration.camera_to_robot_procedure import (
    MarkerNotFound,
    SnapMarkerObserver,
    cloud_targets_camera,
    epipolar_error_px,
    poses_for_marker_targets,
    run_point_cloud,
)
from server.calibration.sim_session import (
    DEFAULT_MARKER_FLANGE_MM,
    RenderedMarkerFeed,
    marker_observer,
    sim_calibration_lab,
    sim_robot,
    snap_marker_observer,
)
from tests.drivers.sim.world_fixtures import default_world


@pytest.fixture(scope="module")
def world():
    return default_world(glint_probability=0.0)


def _targets(world, count, seed=0):
    T = world.camera_poses(0.0)[0]
    return transform_points(T, cloud_targets_camera(world.true_rig, count, seed))


def test_the_snapped_marker_is_on_its_true_projection_to_a_tenth_of_a_pixel(world):
    """In pairs from the lab's stereo cameras (the world draws the marker, the teat rig in place)."""
    guess = world.mount.T @ make_transform(np.eye(3), [3.0, -3.0, 3.0])  # a guess only chooses where to look
    with sim_calibration_lab(seed=1, exact=True) as lab:
        driver = lab.robot
        snap = snap_marker_observer(lab, world.true_rig, guess)
        oracle = marker_observer(lab.world, lab.twin)
        for pose in poses_for_marker_targets(_targets(world, 6), DEFAULT_MARKER_FLANGE_MM)[:4]:
            driver.move_linear(pose, speed="fast", wait=True)
            expected = transform_points(driver.pose(), DEFAULT_MARKER_FLANGE_MM[None, :])[0]
            left, right = snap.observe(expected)
            true_left, true_right = oracle.observe()
            assert np.linalg.norm(left - true_left) < 0.1 and np.linalg.norm(right - true_right) < 0.1
            assert snap.last_epipolar_px < 0.3
        assert snap.images.pairs == 4  # one pair read from the lab's cameras per measurement
    assert snap.accepted == 4 and snap.rejected == []


def test_no_marker_in_the_images_or_disagreeing_snaps_reject_the_pose(world):
    with sim_robot(seed=1, exact=True) as (twin, driver):
        pose = poses_for_marker_targets(_targets(world, 6), DEFAULT_MARKER_FLANGE_MM)[0]
        driver.move_linear(pose, speed="fast", wait=True)
        expected = transform_points(driver.pose(), DEFAULT_MARKER_FLANGE_MM[None, :])[0]
        blank = np.full((world.true_rig.left.height_px, world.true_rig.left.width_px), 120, np.uint8)
        nothing = SnapMarkerObserver(lambda: (blank, blank), world.true_rig, T_robot_camera_guess=world.mount.T)
        with pytest.raises(MarkerNotFound, match="left: no marker near the predicted pixel"):
            nothing.observe(expected)
        # A rig whose right camera is turned 0.5° about the baseline: both snaps succeed, but they
        # are not one point under that rig.
        true = world.true_rig
        from scipy.spatial.transform import Rotation
        twist = Rotation.from_rotvec(np.radians(0.5) * true.T / np.linalg.norm(true.T)).as_matrix()
        wrong = StereoRig(true.left, true.right, Rotation.from_matrix(twist @ true.R_right_left).as_rotvec(), true.T)
        assert epipolar_error_px(true, *marker_observer(world, twin).observe()) < 1e-3
        feed = RenderedMarkerFeed(world, twin)
        disagree = SnapMarkerObserver(feed, wrong, T_robot_camera_guess=world.mount.T, search_radius_px=60)
        with pytest.raises(MarkerNotFound, match="epipolar"):
            disagree.observe(expected)
    assert len(nothing.rejected) == 1 and len(disagree.rejected) == 1
    with pytest.raises(ValueError, match="T_robot_camera_guess, click"):
        SnapMarkerObserver(feed, true)


def test_point_cloud_drops_unmeasured_poses_and_needs_six(world):
    """Every other pose's images come back blank (the marker hidden): those poses are dropped and
    named; with fewer than six left the procedure refuses."""
    with sim_robot(seed=3, exact=True) as (twin, driver):
        feed = RenderedMarkerFeed(world, twin)
        calls = {"n": 0}

        def sometimes_hidden():
            calls["n"] += 1
            left, right = feed()
            return (left * 0, right * 0) if calls["n"] % 3 == 0 else (left, right)

        observer = SnapMarkerObserver(sometimes_hidden, world.true_rig, T_robot_camera_guess=world.mount.T)
        poses = poses_for_marker_targets(_targets(world, 9), DEFAULT_MARKER_FLANGE_MM)
        cloud = run_point_cloud(driver, observer, world.true_rig, poses=poses,
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, speed="fast")
        assert len(cloud.rejected) == 3 and len(cloud.points_camera) == 6
        assert np.allclose(cloud.rigid.T_robot_camera, world.camera_poses(0.0)[0], atol=0.05)
        assert cloud.as_dict()["rejected"][0]["reason"].startswith("left: no marker")
        calls["n"] = 0
        with pytest.raises(ValueError, match="measured at only 4 of 6 positions"):
            run_point_cloud(driver, observer, world.true_rig, poses=poses[:6], marker_flange_mm=DEFAULT_MARKER_FLANGE_MM,
                            speed="fast")


def test_visits_average_the_robot_per_move_error(world):
    """The same cloud on the Table 5.4 robot, visited three times: each pose's robot and camera
    positions are means over its visits, so the rigid fit's residuals shrink."""
    poses = poses_for_marker_targets(_targets(world, 8), DEFAULT_MARKER_FLANGE_MM)
    with sim_robot(seed=4) as (twin, driver):
        once = run_point_cloud(driver, marker_observer(world, twin), world.true_rig, poses=poses,
                               marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, speed="fast")
        thrice = run_point_cloud(driver, marker_observer(world, twin), world.true_rig, poses=poses,
                                 marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, speed="fast", visits=3)
    rms = [float(np.sqrt(np.mean(c.rigid.residuals_mm ** 2))) for c in (once, thrice)]
    assert thrice.visits == 3 and rms[1] < rms[0]
    with pytest.raises(ValueError, match="visits"):
        run_point_cloud(None, None, world.true_rig, poses=poses, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, visits=0)


def test_the_ground_truth_check_names_its_two_references_the_right_way_round(world):
    """With the TRUE camera pose the world-frame figure is 0 and the robot-realised one is the
    length of Table 5.4's mean error (0.63 mm); the check only evaluates, it fits nothing."""
    from server.calibration.sim_session import sim_ground_truth_check

    with sim_robot(seed=5) as (twin, _):
        check = sim_ground_truth_check(world, twin, world.true_rig, world.camera_poses(0.0)[0])
    assert check["world_mm"]["max"] < 1e-6
    assert abs(check["robot_mm"]["median"] - np.linalg.norm([-0.44, -0.45, 0.02])) < 1e-6


def test_with_no_transform_to_predict_from_an_operator_click_starts_the_snap(world):
    with sim_robot(seed=6, exact=True) as (twin, driver):
        pose = poses_for_marker_targets(_targets(world, 6), DEFAULT_MARKER_FLANGE_MM)[2]
        driver.move_linear(pose, speed="fast", wait=True)
        true_left, true_right = marker_observer(world, twin).observe()
        clicks = []

        def click(pair):  # the operator clicks a few pixels off the dot in both images
            clicks.append(pair)
            return true_left + (4.0, -3.0), true_right + (-5.0, 2.0)

        observer = SnapMarkerObserver(RenderedMarkerFeed(world, twin), world.true_rig, click=click)
        left, right = observer.observe()  # no controller position needed either
    assert len(clicks) == 1 and clicks[0][0].shape == (world.true_rig.left.height_px, world.true_rig.left.width_px)
    assert np.linalg.norm(left - true_left) < 0.1 and np.linalg.norm(right - true_right) < 0.1


def test_in_the_lab_a_pose_where_the_teat_rig_hides_the_marker_is_dropped_and_named(world):
    """The lab's frames show the teat rig: the marker put 40 mm behind a teat tip (seen from between
    the cameras) is hidden in both views, and the teat's own hole, near where the marker should be
    in both images, passes the epipolar check — its depth refuses it. That pose is dropped with its
    reason; the others fit."""
    from server.calibration.camera_to_robot_procedure import StereoImages

    T_left, T_right = world.camera_poses(0.0)
    tip = world.true_tips_robot(0.0)[0]
    middle = 0.5 * (T_left[:3, 3] + T_right[:3, 3])
    ray = (tip - middle) / np.linalg.norm(tip - middle)
    targets = np.vstack([_targets(world, 7)[:6], tip + 40.0 * ray])
    with sim_calibration_lab(seed=7, exact=True) as lab:
        observer = snap_marker_observer(lab, world.true_rig, world.mount.T)
        assert isinstance(observer.images, StereoImages)
        cloud = run_point_cloud(lab.robot, observer, world.true_rig,
                                poses=poses_for_marker_targets(targets, lab.marker_flange_mm),
                                marker_flange_mm=lab.marker_flange_mm, speed="fast")
    reasons = dict(cloud.rejected)
    assert 6 in reasons and len(cloud.points_camera) >= 6, cloud.rejected
    assert "another dark dot (a teat's hole?)" in reasons[6], reasons[6]
    assert np.allclose(cloud.rigid.T_robot_camera[:3, 3], T_left[:3, 3], atol=0.2)
    with pytest.raises(ValueError, match="stereo: expected the lab's stereo cameras"):
        StereoImages(object())


def test_an_operator_click_is_checked_for_both_images_finite_and_inside():
    from server.calibration.camera_to_robot_procedure import check_click

    left, right = check_click({"left": [10, 20.5], "right": (1359, 1023)}, (1360, 1024))
    assert np.allclose(left, [10, 20.5]) and np.allclose(right, [1359, 1023])
    for click, match in (({"left": [1, 2]}, r"click\.right: click the marker in both images"),
                         ({"left": [1, 2], "right": [np.nan, 2]}, r"click\.right: the pixel must be finite"),
                         ({"left": [1, 2, 3], "right": [1, 2]}, r"click\.left: expected two numbers"),
                         ({"left": [1360, 2], "right": [1, 2]}, r"click\.left: \(1360, 2\) is outside the 1360×1024"),
                         ({"left": [1, -1], "right": [1, 2]}, r"click\.left: .* outside"),
                         ("nonsense", r"click: click the marker in both images")):
        with pytest.raises(ValueError, match=match):
            check_click(click, (1360, 1024))
