"""Automatic teat identification (core/vision/teat_detect.py, teat_candidates.py, teat_labels.py)
on pairs rendered by the simulated lab's cameras: the world's truth is used here to set the scene and
to check, never by the detector."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.effector import EffectorConstants, flange_pose, folded_joints
from core.frames import invert_transform, transform_points
from core.placement import plan_placement
from core.teat_pattern import TeatPattern
from core.vision.teat_candidates import CANDIDATE_FINDERS, find_candidates
from core.vision.teat_detect import detect_teats
from core.vision.teat_labels import HERD_TEMPLATE_MM, label_tips
from drivers.calibration_files import load_stereo_rig
from drivers.cameras.sim_camera import SimStereoPair
from drivers.config_files import load_toml
from drivers.sim.clock import ManualClock
from drivers.sim.effector_state import FixedJointState
from drivers.sim.world import RenderSettings
from drivers.sim.world_config import build_world, load_world_table, render_effects


class Lab:
    """The simulated lab with the effector placed by hand and the console's calibration."""

    def __init__(self) -> None:
        table = load_world_table()
        self.constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
        self.x_L, self.theta = folded_joints(self.constants)
        stand = table["cup_stand"]
        T_stand = flange_pose(stand["flange_xyz_mm"], np.radians(float(stand.get("flange_yaw_deg", 0.0))))
        self.source = FixedJointState(T_stand, self.x_L, self.theta, [True] * 4)   # picks the cups up
        self.world = build_world({**table, "seed": 0}, clock=ManualClock(), effector=self.source,
                                 constants=self.constants)
        self.world.update(0.0)
        self.pair = SimStereoPair(self.world, effects=render_effects(table), seed=0)
        self.rig = load_stereo_rig("calibration/sim_lab.yaml")
        self.rig_tips = self.world.rig.geometry().tips_mm.copy()
        self.t_s = 1.0
        self.frame_id = 0
        self.effector_away()

    def effector_away(self) -> None:
        self.source.set(T_robot_flange=np.eye(4), x_L_mm=self.x_L, theta_rad=self.theta)

    def render(self, *, frame_id: int | None = None, t_s: float | None = None):
        if t_s is None:
            self.t_s += 3.7
        if frame_id is None:
            self.frame_id += 1
        t = self.t_s if t_s is None else t_s
        left, right = self.pair.render_pair_at(self.frame_id if frame_id is None else frame_id, t)
        return left.image, right.image, t

    def projections(self, points_robot: np.ndarray, t: float) -> dict[str, np.ndarray]:
        out = {}
        for side, T in zip(("left", "right"), self.world.camera_poses(t)):
            out[side] = self.world.camera_model(side).project(transform_points(invert_transform(T), points_robot))
        return out


@pytest.fixture(scope="module")
def lab():
    lab = Lab()
    with lab.pair.left, lab.pair.right:
        yield lab


def _check_four(detection, truth_tips, truth_px, *, tol_mm=0.5, tol_px=1.0):
    for k, teat in enumerate(detection.teats):
        assert teat.id == k + 1
        assert teat.source == "stereo", (k, teat.source, detection.notes)
        assert np.linalg.norm(teat.robot_mm - truth_tips[k]) < tol_mm, (k, teat.robot_mm, truth_tips[k])
        for side in ("left", "right"):
            pixel = teat.left if side == "left" else teat.right
            assert np.hypot(*(pixel - truth_px[side][k])) < tol_px, (side, k, pixel, truth_px[side][k])
        assert 0.0 <= teat.score <= 1.0


@pytest.mark.parametrize("cow", [3, 11, 27, 42, 58, 77])
def test_the_four_teats_of_seeded_cows_are_found_and_labelled_1_to_4(lab, cow):
    lab.world.new_cow(cow)
    left, right, t = lab.render()
    detection = detect_teats(left, right, lab.rig)
    _check_four(detection, lab.world.true_tips_robot(t), lab.world.true_pixels(t))
    assert detection.scene == "lab" and not detection.unused


def test_the_doorframe_the_clutter_and_the_hose_nozzle_are_no_candidates(lab):
    """The lab's teat-like hose nozzle (a dark 5 mm bore in a 24 mm end) is in both images; with
    the four teats it and the rest of the lab give no candidate."""
    world = lab.world
    nozzle = np.asarray(world.layout.distractor_tip_mm, dtype=np.float64)[None, :]
    for cow in (3, 40):
        world.new_cow(cow)
        left, right, t = lab.render()
        where = lab.projections(nozzle, t)
        for side, image in (("left", left), ("right", right)):
            assert world.camera_model(side).contains_pixels(where[side])[0], "the nozzle is not in view"
            candidates = find_candidates(image)
            assert len(candidates) == 4, [c.pixel for c in candidates]
            assert min(np.hypot(*(c.pixel - where[side][0])) for c in candidates) > 20.0


def test_labels_follow_the_cow_numbering_rear_and_left(lab):
    """1, 3 rear (smaller robot x), 1, 2 on her left (+y): the numbering of ARCHITECTURE.md."""
    lab.world.new_cow(5)
    left, right, _ = lab.render()
    tips = np.array([t.robot_mm for t in detect_teats(left, right, lab.rig).teats])
    assert max(tips[0, 0], tips[2, 0]) < min(tips[1, 0], tips[3, 0])
    assert tips[0, 1] > tips[2, 1] and tips[1, 1] > tips[3, 1]


@settings(max_examples=12, deadline=None)
@given(teat=st.integers(0, 3), d=st.tuples(*[st.floats(-6.0, 6.0)] * 3))
def test_a_teat_moved_by_d_moves_its_estimate_by_d(lab, teat, d):
    """The dummy rig: one teat moved d mm on its joint; the estimate moves by d (same frame's glints and noise)."""
    d = np.array(d)
    tips = lab.rig_tips.copy()
    lab.world.set_teats(tips)
    before_l, before_r, t = lab.render(frame_id=10_000, t_s=50.0)
    moved = tips.copy()
    moved[teat] += d
    lab.world.set_teats(moved)
    after_l, after_r, _ = lab.render(frame_id=10_000, t_s=50.0)
    before = detect_teats(before_l, before_r, lab.rig)
    after = detect_teats(after_l, after_r, lab.rig)
    lab.world.set_teats(tips)
    for k in range(4):
        shift = after.teats[k].robot_mm - before.teats[k].robot_mm
        expected = d if k == teat else np.zeros(3)
        assert np.linalg.norm(shift - expected) < 0.25, (k, shift, expected)


def test_glints_on_every_hole_rim_never_become_teats(lab):
    world = lab.world
    saved = world.render_settings
    world.render_settings = dataclasses.replace(saved, glint_probability=1.0)
    try:
        for cow in (8, 19, 64):
            world.new_cow(cow)
            left, right, t = lab.render()
            detection = detect_teats(left, right, lab.rig)
            assert [len(detection.candidates[s]) for s in ("left", "right")] == [4, 4]
            _check_four(detection, world.true_tips_robot(t), world.true_pixels(t), tol_mm=1.0)
    finally:
        world.render_settings = saved


def _marker_in_view_pose(lab, t: float):
    """A flange pose under her udder with the calibration marker in both images at about the teats'
    depth (so its dot looks hole-sized), clear of the teats."""
    world = lab.world
    tips = world.true_tips_robot(t)
    placement = plan_placement(tips, lab.constants)
    tip_px = world.true_pixels(t)
    T_camera_robot = invert_transform(world.camera_poses(t)[0])
    tip_depth = transform_points(T_camera_robot, tips)[:, 2].mean()
    rng = np.random.default_rng(3)
    for _ in range(2000):
        T = np.array(placement.T_robot_flange, dtype=np.float64)
        T[:3, 3] += [rng.uniform(-150.0, 150.0), rng.uniform(-150.0, 150.0), -rng.uniform(20.0, 120.0)]
        lab.source.set(T_robot_flange=T, x_L_mm=placement.x_L_mm,
                       theta_rad=[s.theta_rad for s in placement.arm_solutions])
        dot = world.true_marker_robot(t)
        depth = transform_points(T_camera_robot, dot[None, :])[0, 2]
        px = lab.projections(dot[None, :], t)
        inside = all(world.camera_model(s).contains_pixels(px[s])[0] for s in ("left", "right"))
        clear = all(np.min(np.hypot(*(tip_px[s] - px[s][0]).T)) > 90.0 for s in ("left", "right"))
        if inside and clear and abs(depth - tip_depth) < 80.0:
            return px
    raise AssertionError("no effector pose puts the marker in view")


def test_the_calibration_marker_never_becomes_a_teat(lab):
    """The marker (a white post, a dark 3 mm dot) looks like a teat's end in each image: it is a
    candidate there, and refused on its stereo size."""
    world = lab.world
    checked = 0
    for cow in (2, 31, 50):
        world.new_cow(cow)
        lab.t_s += 3.7
        t = lab.t_s
        marker_px = _marker_in_view_pose(lab, t)
        left, right, _ = lab.render(t_s=t)
        detection = detect_teats(left, right, lab.rig)
        lab.effector_away()
        near = {s: [c for c in detection.candidates[s] if np.hypot(*(c.pixel - marker_px[s][0])) < 3.0]
                for s in ("left", "right")}
        if not (near["left"] and near["right"]):
            continue  # hidden by the chassis or a cup here
        checked += 1
        for teat in detection.teats:
            for side in ("left", "right"):
                pixel = teat.left if side == "left" else teat.right
                if pixel is not None:
                    assert np.hypot(*(pixel - marker_px[side][0])) > 10.0, (teat.id, side)
        truth = world.true_tips_robot(t)
        for k, teat in enumerate(detection.teats):
            if teat.robot_mm is not None:
                assert np.linalg.norm(teat.robot_mm - truth[k]) < 1.0
    assert checked >= 1, "the marker was a candidate in both images of no pair: the test checked nothing"


def _hide(image: np.ndarray, pixel: np.ndarray, radius_px: float = 60.0, level: int = 60) -> np.ndarray:
    out = image.copy()
    vv, uu = np.mgrid[0:out.shape[0], 0:out.shape[1]]
    out[(uu - pixel[0]) ** 2 + (vv - pixel[1]) ** 2 <= radius_px**2] = level
    return out


def test_a_teat_seen_in_one_image_is_missing_without_a_pattern_and_placed_from_hers(lab):
    world = lab.world
    world.new_cow(14)
    left, right, t = lab.render()
    truth, truth_px = world.true_tips_robot(t), world.true_pixels(t)
    right = _hide(right, truth_px["right"][2])   # teat 3 hidden in the right image
    alone = detect_teats(left, right, lab.rig)
    assert [teat.source for teat in alone.teats] == ["stereo", "stereo", "missing", "stereo"]
    missing = alone.teats[2]
    assert missing.left is None and missing.right is None and missing.robot_mm is None and missing.score == 0.0
    pattern = TeatPattern.from_tips(truth + np.random.default_rng(0).normal(0.0, 0.3, (4, 3)))
    placed = detect_teats(left, right, lab.rig, pattern=pattern)
    assert [teat.source for teat in placed.teats] == ["stereo", "stereo", "pattern", "stereo"]
    teat = placed.teats[2]
    assert teat.right is None and np.hypot(*(teat.left - truth_px["left"][2])) < 1.0
    assert np.linalg.norm(teat.robot_mm - truth[2]) < 3.0
    assert 0.0 < teat.score < placed.teats[0].score


def test_an_empty_pair_gives_four_missing_teats(lab):
    blank = np.full((lab.rig.left.height_px, lab.rig.left.width_px), 120, np.uint8)
    detection = detect_teats(blank, blank, lab.rig)
    assert [t.source for t in detection.teats] == ["missing"] * 4
    assert np.isnan(detection.pixels("left")).all()


def test_the_scene_picks_the_candidate_finder():
    assert "lab" in CANDIDATE_FINDERS
    with pytest.raises(ValueError, match="scene"):
        find_candidates(np.zeros((10, 10), np.uint8), scene="nowhere")


@pytest.mark.parametrize("yaw_deg", [-30.0, 0.0, 25.0])
def test_label_tips_numbers_any_order_and_leaves_a_stray_point_out(yaw_deg):
    rng = np.random.default_rng(int(yaw_deg) + 50)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tips = (HERD_TEMPLATE_MM * [1.1, 0.9, 1.0] + rng.normal(0.0, 4.0, (4, 3))) @ R.T + [1650.0, 60.0, 670.0]
    stray = tips.mean(axis=0) + [-20.0, 150.0, -130.0]
    order = rng.permutation(5)
    points = np.vstack([tips, stray])[order]
    labelling = label_tips(points)
    assert [int(order[i]) for i in labelling.index] == [0, 1, 2, 3]
    assert labelling.unused == (int(np.flatnonzero(order == 4)[0]),)
    assert np.all(labelling.confidence > 0.9)
    # with her pattern the same
    pattern = TeatPattern.from_tips(tips)
    assert [int(order[i]) for i in label_tips(points, pattern=pattern).index] == [0, 1, 2, 3]
