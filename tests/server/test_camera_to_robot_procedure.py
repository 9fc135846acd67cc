"""Guided camera→robot procedures against the robot twin over a real pty, measured by the true cameras."""

import numpy as np
import pytest

from core.frames import make_transform, transform_points
from drivers.calibration_files import load_stereo_rig
from server.calibration.camera_to_robot_procedure import (
    SimPointObserver,
    point_cloud_poses,
    poses_for_marker_targets,
    register_microscribe_frame,
    run_axis_method,
    run_camera_on_effector,
    run_point_cloud,
    save_T_robot_camera,
)
from server.calibration.sim_session import DEFAULT_MARKER_FLANGE_MM, SimMarkerProbe, marker_observer, sim_robot
from tests.drivers.sim.world_fixtures import default_world

CENTRE = make_transform(np.eye(3), [1595.0, -48.0, 550.0])  # the marker (y +110 mm) mid-volume


@pytest.fixture(scope="module")
def world():
    return default_world(glint_probability=0.0)


def test_point_cloud_recovers_the_true_pose_with_an_exact_robot(world, tmp_path):
    T_true = world.camera_poses(0.0)[0]
    with sim_robot(seed=1, exact=True) as (twin, driver):
        calls = []
        cloud = run_point_cloud(driver, marker_observer(world, twin), world.true_rig,
                                poses=point_cloud_poses(CENTRE, 8, half_extent_mm=(50, 50, 40)),
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, on_progress=lambda *a: calls.append(a))
    assert np.allclose(cloud.rigid.T_robot_camera, T_true, atol=1e-5)
    assert np.max(cloud.rigid.orthogonality_errors) < 1e-9
    assert np.max(cloud.rigid.residuals_mm) < 1e-5 and len(cloud.points_camera) == 8
    assert calls[-1][:2] == (8, 8)
    saved = save_T_robot_camera(world.true_rig, cloud.rigid.T_robot_camera, tmp_path / "cal.yaml")
    assert np.allclose(load_stereo_rig(tmp_path / "cal.yaml").T_robot_camera, saved.T_robot_camera)


def test_point_cloud_with_table_5_4_robot_errors_stays_rigid(world):
    with sim_robot(seed=2) as (twin, driver):
        targets = transform_points(world.camera_poses(0.0)[0], np.array(
            [[x, y, z] for x in (-60, 60) for y in (-40, 40) for z in (680, 820)]))
        cloud = run_point_cloud(driver, marker_observer(world, twin, sigma_px=0.2, seed=3), world.true_rig,
                                poses=poses_for_marker_targets(targets, DEFAULT_MARKER_FLANGE_MM),
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
    assert np.max(cloud.rigid.orthogonality_errors) < 1e-9
    assert np.max(cloud.affine.orthogonality_errors) > 1e-6  # the thesis's least squares is not a rotation
    assert 0.05 < np.sqrt(np.mean(cloud.rigid.residuals_mm ** 2)) < 2.0
    report = cloud.as_dict()
    assert report["points"] == 8 and len(report["rigid"]["residuals_mm"]) == 8


def test_axis_method_exact_and_with_click_noise(world):
    T_true = world.camera_poses(0.0)[0]
    with sim_robot(seed=3, exact=True) as (twin, driver):
        exact = run_axis_method(driver, marker_observer(world, twin), world.true_rig, start_pose=CENTRE,
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
        noisy = run_axis_method(driver, marker_observer(world, twin, sigma_px=0.5, seed=1), world.true_rig,
                                start_pose=CENTRE, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
    assert np.allclose(exact.T_robot_camera, T_true, atol=1e-5)
    assert np.max(exact.orthogonality_errors) < 1e-6
    # Reported as it is: clicks make the measured axes non-orthogonal.
    assert np.max(noisy.orthogonality_errors) > 1e-4


def test_cameras_on_the_effector(world):
    rig = world.true_rig
    # Cameras under the flange looking forward and up (Fig. 3.5), a fixed point ~700 mm ahead.
    z_c = np.array([np.cos(0.6), 0.0, np.sin(0.6)])  # optical axis forward, 34° up
    x_c = np.array([0.0, -1.0, 0.0])                 # image right = the flange's right
    R_flange_camera = np.column_stack([x_c, np.cross(z_c, x_c), z_c])
    T_flange_camera = make_transform(R_flange_camera, [-160.0, 80.0, 30.0])
    start = make_transform(np.eye(3), [1200.0, 62.0, 500.0])
    point_robot = transform_points(start @ T_flange_camera, np.array([[30.0, -20.0, 700.0]]))[0]
    with sim_robot(seed=4, exact=True) as (twin, driver):
        observer = SimPointObserver(rig, lambda: point_robot,
                                    lambda: twin.physics.flange_pose(twin.clock.now_s()) @ T_flange_camera)
        result = run_camera_on_effector(driver, observer, rig, start_pose=start, point_robot=point_robot)
    assert np.allclose(result.T_flange_camera, T_flange_camera, atol=1e-5)
    assert np.max(result.residuals_mm) < 1e-5


def test_point_cloud_needs_six_positions(world):
    with pytest.raises(ValueError, match="at least 6"):
        point_cloud_poses(CENTRE, 5)
    with pytest.raises(ValueError, match="at least 6"):
        run_point_cloud(None, None, world.true_rig, poses=[CENTRE] * 5, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)


def test_observer_refuses_a_point_out_of_view(world):
    observer = SimPointObserver(world.true_rig, lambda: np.array([0.0, 0.0, 0.0]),
                                lambda: world.camera_poses(0.0)[0])
    with pytest.raises(ValueError, match="outside the"):
        observer.observe()


# --- reference "microscribe" vs "robot" ------------------------------------------------------------

def _cloud_poses(world):
    targets = transform_points(world.camera_poses(0.0)[0], np.array(
        [[x, y, z] for x in (-60, 60) for y in (-40, 40) for z in (680, 820)]))
    return poses_for_marker_targets(targets, DEFAULT_MARKER_FLANGE_MM)


class _ProbeOnMarker:
    """The marker's true robot position, in a microscribe frame at `base` (axes parallel), plus
    N(0, sigma²) per axis: a probe with Table 6.2's σ and no bias."""

    def __init__(self, twin, base, sigma_mm, seed=0):
        self.twin, self.base, self.sigma_mm = twin, np.asarray(base, float), sigma_mm
        self.rng = np.random.default_rng(seed)

    def measure(self):
        true = transform_points(self.twin.physics.flange_pose(self.twin.clock.now_s()),
                                DEFAULT_MARKER_FLANGE_MM[None, :])[0]
        return true - self.base + self.rng.normal(0.0, self.sigma_mm, 3)


def _pose_error(T, T_true):
    """(translation error mm, rotation error rad)."""
    R = T[:3, :3].T @ T_true[:3, :3]
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_microscribe_reference_recovers_the_true_pose_within_the_probe_noise(world):
    T_true = world.camera_poses(0.0)[0]
    base = np.array([1500.0, 450.0, 300.0])
    with sim_robot(seed=5) as (twin, driver):  # Table 5.4 robot: its errors must NOT reach this fit
        cloud = run_point_cloud(driver, marker_observer(world, twin), world.true_rig, poses=_cloud_poses(world),
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, reference="microscribe",
                                probe=_ProbeOnMarker(twin, base, 0.10, seed=1),
                                T_robot_microscribe=make_transform(np.eye(3), base))
    assert cloud.reference == "microscribe"
    moved, turned = _pose_error(cloud.rigid.T_robot_camera, T_true)
    # σ 0.1 mm per axis over 8 points ~ 0.1·√(3/8) mm at the centroid, ~1e-4 rad of rotation; the
    # robot's bias (0.63 mm) would be 3× the bound.
    assert moved < 0.2 and turned < 5e-4
    assert np.max(cloud.rigid.orthogonality_errors) < 1e-9
    # The commanded positions are kept beside the probe's: they differ by the robot's error.
    assert np.linalg.norm(np.mean(cloud.points_commanded - cloud.points_robot, axis=0) + np.array([-0.44, -0.45, 0.02])) < 0.4


def test_robot_reference_carries_the_robot_bias_and_registration_inherits_it(world):
    T_true = world.camera_poses(0.0)[0]
    bias = np.array([-0.44, -0.45, 0.02])  # Table 5.4 mean: the robot goes to commanded + bias
    poses = _cloud_poses(world)
    base = np.array([1500.0, 450.0, 300.0])
    with sim_robot(seed=6) as (twin, driver):
        cloud = run_point_cloud(driver, marker_observer(world, twin), world.true_rig, poses=poses,
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
        probe = _ProbeOnMarker(twin, base, 0.0)
        registration = register_microscribe_frame(driver, probe, poses=poses, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
    # Triangulated points come out where the ROBOT believes they are: true − bias on average.
    tips_true = transform_points(T_true, np.array([[0.0, 0.0, 750.0], [50.0, 30.0, 700.0], [-50.0, -30.0, 800.0]]))
    believed = transform_points(cloud.rigid.T_robot_camera, transform_points(np.linalg.inv(T_true), tips_true))
    assert np.linalg.norm((believed - tips_true).mean(axis=0) + bias) < 0.3
    assert np.linalg.norm((believed - tips_true).mean(axis=0)) > 0.35
    # §2.1.5 registration from robot moves: the frame is off the true base by −bias, a translation only.
    assert np.allclose(registration.T_robot_microscribe[:3, :3], np.eye(3))
    assert np.linalg.norm(registration.T_robot_microscribe[:3, 3] - base + bias) < 0.3


def test_sim_marker_probe_reads_in_the_microscribe_frame(world):
    with sim_robot(seed=7, exact=True) as (twin, driver):
        driver.move_linear(_cloud_poses(world)[0], speed="slow", wait=True)
        probe = SimMarkerProbe(world, twin)
        readings = np.array([probe.measure() for _ in range(20)])
        mean, sigma = world.microscribe.error_model(probe.true_point_robot()[None, :])
    expected = probe.true_point_robot() + mean[0] - world.microscribe.base_robot_mm
    assert np.all(np.abs(readings.mean(axis=0) - expected) < 4 * sigma[0] / np.sqrt(20) + 1e-9)


def test_microscribe_reference_needs_probe_and_registration(world):
    with pytest.raises(ValueError, match="reference"):
        run_point_cloud(None, None, world.true_rig, poses=[CENTRE] * 6, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM,
                        reference="laser")
    with pytest.raises(ValueError, match="T_robot_microscribe"):
        run_point_cloud(None, None, world.true_rig, poses=[CENTRE] * 6, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM,
                        reference="microscribe")


def test_the_simulated_probe_brings_its_own_table_6_3_bias_into_the_fit(world):
    """With the world's Microscribe (its mean error grows to Table 6.3's −1.2, 0.04, −1.25 mm 500 mm
    out) and its true frame, the fitted cameras put points where the PROBE would read them."""
    T_true = world.camera_poses(0.0)[0]
    with sim_robot(seed=8) as (twin, driver):
        cloud = run_point_cloud(driver, marker_observer(world, twin), world.true_rig, poses=_cloud_poses(world),
                                marker_flange_mm=DEFAULT_MARKER_FLANGE_MM, reference="microscribe",
                                probe=SimMarkerProbe(world, twin),
                                T_robot_microscribe=world.microscribe.T_robot_microscribe)
    # exact pixels through the true rig: points_camera are the marker's true camera positions
    true_points = transform_points(T_true, cloud.points_camera)
    believed = transform_points(cloud.rigid.T_robot_camera, cloud.points_camera)
    probe_mean, _ = world.microscribe.error_model(true_points)
    assert np.linalg.norm((believed - true_points).mean(axis=0) - probe_mean.mean(axis=0)) < 0.3
    assert np.linalg.norm(probe_mean.mean(axis=0)) > 1.0
