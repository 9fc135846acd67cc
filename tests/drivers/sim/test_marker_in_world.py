"""The calibration marker in the simulated world's own camera frames (issue 7): drawn on the
effector wherever the robot is, configurable and validated ([world.marker]), and never over a teat
tip in the default views with the effector at its neutral pose or under the udder."""

import copy

import numpy as np
import pytest

from core.effector import EffectorConstants, folded_joints
from core.frames import invert_transform, transform_points
from core.placement import plan_placement
from core.vision.snap_to_tip import snap_to_hole
from drivers.config_files import load_toml
from drivers.errors import ConfigError
from drivers.sim.clock import ManualClock
from drivers.sim.effector_state import FixedJointState
from drivers.sim.render.effects import Effects
from drivers.sim.render.marker import MarkerMount
from drivers.sim.robot_physics import DEFAULT_T_ROBOT_FLANGE_HOME
from drivers.sim.world_config import build_world, load_world_table
from drivers.cameras.sim_camera import SimStereoPair
from tests.drivers.sim.world_fixtures import default_world

CONSTANTS = EffectorConstants.from_mapping(load_toml("effector.toml"))
NO_NOISE = Effects(noise_sigma_dn=0.0, blur_sigma_px=0.6)


def _effector(T_robot_flange):
    x_L, theta = folded_joints(CONSTANTS)
    return FixedJointState(T_robot_flange, x_L, theta)


def _pixel(world, side, point_robot):
    T = world.camera_poses(0.0)[0 if side == "left" else 1]
    return world.camera_model(side).project(transform_points(invert_transform(T), point_robot[None, :]))[0]


def _pose_for_marker(world, target_camera_mm):
    """A flange pose (robot axes) putting the marker dot on a point given in the TRUE left camera frame."""
    target = transform_points(world.camera_poses(0.0)[0], np.asarray(target_camera_mm, float)[None, :])[0]
    T = np.eye(4)
    T[:3, 3] = target - world.marker.flange
    return T


@pytest.fixture(scope="module")
def world():
    return default_world(glint_probability=0.0, effector=_effector(DEFAULT_T_ROBOT_FLANGE_HOME))


def test_the_world_draws_the_marker_in_its_camera_frames_where_the_flange_carries_it(world):
    """SimStereoPair (the lab's cameras) shows the dot; its centroid is on the true projection."""
    world.effector.set(T_robot_flange=_pose_for_marker(world, [-60.0, 120.0, 700.0]))
    assert world.draws_marker
    pair = SimStereoPair(world, effects=NO_NOISE, seed=1)
    for camera in (pair.left, pair.right):
        camera.connect()
    left, right = pair.read_pair()
    truth = world.true_marker_robot(left.timestamp_s)
    for frame, side in ((left, "left"), (right, "right")):
        expected = _pixel(world, side, truth)
        found = snap_to_hole(frame.image, expected + (6.0, -4.0), search_radius_px=20.0, min_area_px=3,
                             max_area_px=800, exclude_border=True, min_fill=0.55, max_aspect=2.5)
        assert found.found, found.reason
        assert np.linalg.norm(found.pixel - expected) < 0.1, (side, found.pixel, expected)
    # switched off, or no effector to carry it: the same place is plain background / nothing
    world.marker = MarkerMount(enabled=False)
    try:
        assert not world.draws_marker
        assert all(getattr(p, "name", "") != "calibration marker" for p in world.scene(0.0, 1).dynamic)
    finally:
        world.marker = MarkerMount()
    assert not default_world(glint_probability=0.0).draws_marker


def test_marker_config_is_read_and_checked():
    table = copy.deepcopy(load_world_table())
    table["marker"] = {"flange_mm": [50.0, 100.0, 110.0], "dot_diameter_mm": 4.0}
    world = build_world(table, clock=ManualClock(), effector=_effector(DEFAULT_T_ROBOT_FLANGE_HOME))
    assert np.allclose(world.marker.flange, [50.0, 100.0, 110.0]) and world.marker.dot_diameter_mm == 4.0
    assert np.allclose(world.true_marker_robot(0.0), DEFAULT_T_ROBOT_FLANGE_HOME[:3, 3] + [50.0, 100.0, 110.0])
    for bad, match in (({"flange_mm": [1.0, 2.0]}, r"world\.marker\.flange_mm: expected three finite numbers"),
                       ({"flange_mm": [1.0, float("nan"), 2.0]}, r"world\.marker\.flange_mm"),
                       ({"dot_diameter_mm": -3.0}, r"world\.marker\.dot_diameter_mm: expected a positive"),
                       ({"dot_diameter_mm": 30.0}, r"world\.marker\.dot_diameter_mm: .* does not fit"),
                       ({"facing_flange": [0.0, 0.0, 0.0]}, r"world\.marker\.facing_flange"),
                       ({"enabled": "yes"}, r"world\.marker\.enabled: expected true or false"),
                       ({"colour": "red"}, r"world\.marker: unknown key\(s\) \['colour'\]")):
        table["marker"] = bad
        with pytest.raises(ConfigError, match=match):
            build_world(table, clock=ManualClock())
    # the shipped config carries it, on by default
    assert load_world_table()["marker"]["enabled"] is True and MarkerMount().enabled


@pytest.mark.parametrize("where", ["neutral", "under the udder", "approach"])
def test_the_marker_never_hides_a_teat_tip_in_the_default_views(world, where):
    """The rig's tips stay visible in both floor views: the pixels the marker changes (with against
    without it) keep ≥ 15 px from every tip's projection, and every tip whose hole is seen without
    the marker snaps to the same centre with it (under the udder the chassis itself may hide one)."""
    if where == "neutral":
        T = DEFAULT_T_ROBOT_FLANGE_HOME
    else:
        T = plan_placement(world.true_tips_robot(0.0), CONSTANTS).T_robot_flange.copy()
        if where == "approach":
            T[2, 3] -= 60.0  # the cups 60 mm below the tips, on the way up
    world.effector.set(T_robot_flange=T)
    pair = SimStereoPair(world, effects=NO_NOISE, seed=2)
    tips = world.true_pixels(0.0)
    seen = 0
    for side in ("left", "right"):
        images = []
        for enabled in (True, False):
            world.marker = MarkerMount(enabled=enabled)
            images.append(pair.render(side, 7, 0.0).image)
        world.marker = MarkerMount()
        changed = np.argwhere(np.abs(images[0].astype(int) - images[1].astype(int)) > 3)
        for tip in tips[side]:
            if len(changed):
                assert float(np.min(np.hypot(changed[:, 1] - tip[0], changed[:, 0] - tip[1]))) > 15.0, (where, side)
            with_marker, without = (snap_to_hole(image, tip, search_radius_px=8.0) for image in images)
            assert with_marker.found == without.found
            if without.found:
                seen += 1
                assert np.linalg.norm(with_marker.pixel - without.pixel) < 0.01
        if where != "neutral":
            assert len(changed) > 0, "the marker should be in view under the udder"
    assert seen >= (8 if where == "neutral" else 4), seen  # at the placement pose the chassis hides two per view
