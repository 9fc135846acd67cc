"""The fast renderer draws exactly the images of the reference renderer.

The reference, `CameraRenderer(camera, full_frame=True)`, keeps no cache of any kind (background,
rig layer, patches, last frame, blur) and casts every primitive over the whole frame. The fast
path casts each primitive only inside its screen-space bounds, keeps the background per camera
pose, the rig layer per key, a primitive's patch while it does not change, and redraws (and
re-blurs) only around what changed since the last frame. The tolerance is zero — images and
depth maps must be identical: every kernel is per-ray elementwise arithmetic, so a pixel gets the
same bits whichever rectangle it is cast in; the bounds are conservative; the compositor keeps the
scene's drawing order; OpenCV's 8-bit Gaussian is integer arithmetic. Any difference is a bug
(a bound too tight, a stale cache), not rounding.

The scene's own contract is kept: a rig layer with an unchanged `rig_key` is the same layer (the
world draws the udder at the cow's mean place and re-keys it when that moves 5 mm), so frames here
reuse the rig primitives of the first frame with that key.
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest

from core.camera import CameraModel
from core.effector import EffectorConstants, folded_joints
from core.frames import invert_transform, rotation_from_rotvec
from core.placement import plan_placement
from drivers.config_files import load_toml
from drivers.sim.clock import ManualClock
from drivers.sim.effector_state import FixedJointState, JointState
from drivers.sim.render import holes
from drivers.sim.render.effects import Effects, _noise_bank, add_noise
from drivers.sim.render.gauss import blur_part, blur_u8, kernel
from drivers.sim.render.primitives import Box, Cylinder, GlintPatch, Quad, checker_texture
from drivers.sim.render.renderer import CameraRenderer, Scene
from drivers.sim.world import checkerboard_pose_in_view
from drivers.sim.world_config import build_world, load_world_table, render_effects
from tests.drivers.sim.world_fixtures import default_world

pytestmark = pytest.mark.slow  # the reference casts every primitive over the whole frame (~1 s a frame)


def _assert_same_frames(world, frames, *, effects: Effects, side: str = "left") -> CameraRenderer:
    """Render `frames` — (t_s, "clean" | "effects", before) with `before(world)` run first, if given —
    with a fast and a reference renderer of one camera; the images (and clean depths) must be equal."""
    fast = CameraRenderer(world.camera_model(side))
    full = CameraRenderer(world.camera_model(side), full_frame=True)
    rigs: dict = {}
    for k, (t, mode, before) in enumerate(frames):
        if before is not None:
            before(world)
        T = invert_transform(world.camera_poses(t)[0 if side == "left" else 1])
        scene = world.scene(t, k + 1)
        scene = Scene(scene.static_key, scene.static, scene.rig_key, rigs.setdefault(scene.rig_key, scene.rig),
                      scene.dynamic, scene.lighting)
        if mode == "clean":
            (a, depth_a), (b, depth_b) = fast.render_clean(T, scene), full.render_clean(T, scene)
            np.testing.assert_array_equal(depth_a, depth_b, err_msg=f"depth, frame {k} (t={t})")
        else:
            a = fast.render(T, scene, effects, np.random.default_rng([k, 1]))
            b = full.render(T, scene, effects, np.random.default_rng([k, 1]))
        differ = np.argwhere(a != b)
        assert len(differ) == 0, f"frame {k} (t={t}, {mode}): {len(differ)} pixels differ, first at {differ[:3]}"
    return fast


def _cow_world():
    """The bench's cow scene: a swaying cow, the effector with its cups and marker under the udder."""
    table = load_world_table()
    constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
    x_L, theta = folded_joints(constants)
    source = FixedJointState(np.eye(4), x_L, theta, [True] * 4)
    world = build_world(table, clock=ManualClock(), effector=source, constants=constants)
    world.new_cow(0)
    placement = plan_placement(world.true_tips_robot(0.0), world.constants)
    source.set(T_robot_flange=placement.T_robot_flange, x_L_mm=placement.x_L_mm,
               theta_rad=[s.theta_rad for s in placement.arm_solutions])
    return world, source, render_effects(table)


def test_cow_with_the_effector_in_view_is_drawn_exactly_as_the_reference():
    world, source, effects = _cow_world()
    T_place = source.joint_state(0.0).T_robot_flange

    def lower(mm: float):
        def move(world) -> None:
            T = T_place.copy()
            T[2, 3] -= mm
            source.set(T_robot_flange=T)
        return move

    # still effector (its patch reused), then moving (re-cast), noise and blur on two frames running
    fast = _assert_same_frames(world, [(0.0, "clean", None), (0.1, "clean", None), (0.2, "clean", lower(15.0)),
                                       (0.3, "effects", lower(25.0)), (0.4, "effects", None)], effects=effects)
    patches = {p.grey.size for _, p in fast._frames._entries if p is not None}
    assert max(patches) > 100_000, "the effector should fill a good part of the view"
    _assert_same_frames(world, [(0.5, "clean", lower(0.0)), (0.6, "effects", None)], effects=effects, side="right")


def test_rig_with_glints_and_the_checkerboard_are_drawn_exactly_as_the_reference():
    world = default_world(glint_probability=1.0)
    effects = Effects(noise_sigma_dn=2.0, blur_sigma_px=0.6)
    T_left, _ = world.camera_poses(0.0)

    def board(distance_mm: float):
        return lambda world: world.place_checkerboard(checkerboard_pose_in_view(
            T_left, distance_mm, world.checkerboard, tilt_deg=(10.0, -8.0), offset_mm=(30.0, 0.0)))

    _assert_same_frames(world, [(0.0, "clean", None), (0.0, "effects", None), (0.0, "effects", None),
                                (0.0, "clean", board(640.0)), (0.0, "effects", None), (0.0, "effects", board(700.0))],
                        effects=effects)
    world.place_checkerboard(None)
    _assert_same_frames(world, [(0.0, "effects", None), (0.0, "effects", None)], effects=effects, side="right")


def test_effector_cameras_moving_and_stopping_are_drawn_exactly_as_the_reference():
    table = copy.deepcopy(load_world_table())
    table["cameras"]["mount"] = "effector"
    base = default_world()
    tips = base.true_tips_robot(0.0)
    x_L, theta = folded_joints(base.constants)
    final = plan_placement(tips, base.constants).T_robot_flange
    source = FixedJointState(final, x_L, theta)
    world = build_world(table, clock=ManualClock(), effector=source)
    axis = world.camera_poses(0.0)[0][:3, 2]

    def approach(t: float) -> JointState:  # along the line of sight at 100 mm/s, stopping at t = 1 s
        T = final.copy()
        T[:3, 3] -= axis * (800.0 - 100.0 * min(t, 1.0))
        return JointState(T, x_L, theta, [False] * 4)

    source.follow(approach)
    # moving (coarse background), then still (the same pose twice: the fine background)
    _assert_same_frames(world, [(0.0, "clean", None), (0.5, "effects", None), (1.0, "effects", None),
                                (1.2, "clean", None), (1.4, "effects", None)], effects=Effects())


def _small_camera() -> CameraModel:
    """A small camera with strong barrel distortion: bounds must follow the distortion exactly."""
    return CameraModel(np.array([300.0, 305.0]), np.array([162.0, 118.0]), 0.001,
                       np.array([-0.32, 0.12, 0.002, -0.001, 0.0]), 320, 240)


def _random_primitives(rng: np.random.Generator) -> list:
    prims: list = []
    for _ in range(14):
        centre = np.array([rng.uniform(-500, 500), rng.uniform(-400, 400), rng.uniform(-100, 1200)])
        R = rotation_from_rotvec(rng.normal(size=3))
        coarse = bool(rng.random() < 0.3)
        kind = rng.integers(0, 4)
        if kind == 0:
            prims.append(Cylinder(centre, R[:, 2], rng.uniform(20, 400), rng.uniform(5, 60), coarse=coarse,
                                  hole_radius_mm=float(rng.choice([0.0, 2.0, 4.0])), cap_albedo=0.9))
        elif kind == 1:
            prims.append(Box(centre, R, rng.uniform(5, 300, size=3), albedo=rng.uniform(0.2, 0.9), coarse=coarse,
                             specular=20.0))
        elif kind == 2:
            texture = checker_texture(rng.uniform(10, 60), (8, 8)) if rng.random() < 0.5 else None
            prims.append(Quad(centre, R[:, 0], R[:, 1], (-rng.uniform(50, 900), rng.uniform(50, 900),
                                                        -rng.uniform(50, 900), rng.uniform(50, 900)),
                              texture=texture, focal_px=300.0, coarse=coarse))
        else:
            prims.append(GlintPatch(centre, R[:, 2], rng.uniform(2, 20), rng.uniform(-np.pi, np.pi)))
    return prims


@pytest.mark.parametrize("seed", range(6))
def test_screen_space_bounds_miss_nothing_under_strong_distortion(seed):
    """Random cylinders, boxes, quads and glints — some crossing the camera's plane or off screen,
    some cast coarsely — in all three layers of a strongly distorted camera."""
    rng = np.random.default_rng(seed)
    camera = _small_camera()
    fast, full = CameraRenderer(camera), CameraRenderer(camera, full_frame=True)
    static, rig = _random_primitives(rng), _random_primitives(rng)
    first = _random_primitives(rng)
    for dynamic in (first, first, _random_primitives(rng)):  # the second frame repeats the first
        scene = Scene(("random", seed), static, ("rig", seed), rig, dynamic)
        (a, depth_a), (b, depth_b) = fast.render_clean(np.eye(4), scene), full.render_clean(np.eye(4), scene)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(depth_a, depth_b)


def test_only_the_rim_of_a_hole_needs_its_sub_rays(monkeypatch):
    """Supersampling only the hole's rim (holes.py) gives the image of supersampling the whole tip face."""
    world = default_world(glint_probability=0.0)
    for side in ("left", "right"):
        T = invert_transform(world.camera_poses(0.0)[0 if side == "left" else 1])
        rim, _ = CameraRenderer(world.camera_model(side)).render_clean(T, world.scene(0.0, 1))
        with monkeypatch.context() as patch:
            patch.setattr(holes, "RHO_SLACK_MM", 1000.0)  # every tip-face pixel is "on the rim"
            whole, _ = CameraRenderer(world.camera_model(side)).render_clean(T, world.scene(0.0, 1))
        np.testing.assert_array_equal(rim, whole)


def test_noise_is_the_bank_added_with_saturation():
    """The 8-bit passes of effects.add_noise are clip(image + noise), noise from the seeded bank."""
    image = np.random.default_rng(0).integers(0, 256, size=(96, 128)).astype(np.uint8)
    image[:8], image[8:16] = 0, 255
    effects = Effects(noise_sigma_dn=3.0, blur_sigma_px=0.0)
    noisy = add_noise(image, effects, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    room, down = _noise_bank(image.shape, 3.0)
    k = int(rng.integers(0, room.shape[0]))
    dv, du = (int(x) for x in rng.integers(0, 64, size=2))
    noise = 255 - room[k, dv:dv + 96, du:du + 128].astype(int) - down[k, dv:dv + 96, du:du + 128].astype(int)
    np.testing.assert_array_equal(noisy, np.clip(image.astype(int) + noise, 0, 255))
    assert 2.5 < noise.std() < 3.5


@pytest.mark.parametrize("sigma", [0.3, 0.6, 1.0, 2.5])
def test_numpy_gaussian_is_opencvs_bit_for_bit(sigma):
    """The re-blur of the changed parts (gauss.py) gives exactly cv2.GaussianBlur's pixels there."""
    assert kernel(sigma) is not None, "the fixed-point kernel should reproduce OpenCV's (else cv2 is used)"
    rng = np.random.default_rng(int(sigma * 10))
    image = rng.integers(0, 256, size=(240, 320)).astype(np.uint8)
    image[:20, :30], image[-15:, -40:] = 255, 0
    whole = cv2.GaussianBlur(image, (0, 0), sigma)
    np.testing.assert_array_equal(blur_u8(image, sigma), whole)
    boxes = [(0, 240, 0, 320), (0, 3, 0, 5), (237, 240, 300, 320), (100, 101, 0, 320)]
    boxes += [tuple(sorted(rng.integers(0, 241, 2))) + tuple(sorted(rng.integers(0, 321, 2))) for _ in range(30)]
    for v0, v1, u0, u1 in boxes:
        if v0 < v1 and u0 < u1:
            np.testing.assert_array_equal(blur_part(image, (v0, v1, u0, u1), sigma), whole[v0:v1, u0:u1])
