"""The parlour scene (drivers/sim/parlour_cow.py, drivers/sim/render/parlour.py): real-looking teats
with no hole, each tip's truth the lowest point of its rounded end; the lab scene untouched.

Where the truth is seen: the floor cameras look up at the teats (~45°), so the lowest point of a
rounded end (its normal −z) faces them and is seen INSIDE the teat's outline, some pixels above the
outline's bottom (the sphere's silhouette, whose normals are perpendicular to the view). The tests
check both: the truth projects onto the lowest point of the rendered surface (read back from the
depth buffer), and the outline's bottom is where the end sphere's silhouette projects.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from core.frames import invert_transform
from drivers.cameras.sim_camera import SimStereoPair
from drivers.errors import ConfigError
from drivers.sim.clock import ManualClock
from drivers.sim.render.effects import Effects
from drivers.sim.render.rays import pixel_rays
from drivers.sim.render.renderer import CameraRenderer, Scene
from drivers.sim.render.worker import RenderWorker
from drivers.sim.world_config import build_world, load_world_table, render_effects
from tests.drivers.sim.world_fixtures import default_world

SIDES = ("left", "right")
Z = np.array([0.0, 0.0, 1.0])
WINDOW_PX = 60


def _parlour_world(cow: int = 3):
    world = default_world()
    world.new_cow(cow, scene="parlour")
    return world


def _clean(world, side: str, t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    T = world.camera_poses(t_s)[SIDES.index(side)]
    return CameraRenderer(world.camera_model(side)).render_clean(invert_transform(T), world.scene(t_s, 1))


def _end_pixels(world, side: str, depth: np.ndarray, i: int, t_s: float = 0.0):
    """Around teat i's true pixel: (window origin (u0, v0), robot-frame points (H, W, 3) of the window,
    mask of the pixels on the teat's end sphere)."""
    T = world.camera_poses(t_s)[SIDES.index(side)]
    tip = world.true_tips_robot(t_s)[i]
    r1 = float(world.parlour_cow.end_radius_mm[i])
    u, v = np.round(world.true_pixels(t_s)[side][i]).astype(int)
    win = (slice(v - WINDOW_PX, v + WINDOW_PX + 1), slice(u - WINDOW_PX, u + WINDOW_PX + 1))
    rays = pixel_rays(world.camera_model(side))[win]
    d = depth[win].astype(np.float64)
    points = np.dstack([rays[..., 0] * d, rays[..., 1] * d, d]) @ T[:3, :3].T + T[:3, 3]
    with np.errstate(invalid="ignore"):
        on_end = np.abs(np.linalg.norm(points - (tip + r1 * Z), axis=2) - r1) < 0.2
    return (u - WINDOW_PX, v - WINDOW_PX), points, on_end


def _lowest_point_px(origin, points, on_end) -> np.ndarray:
    """Sub-pixel (u, v) where the rendered end is lowest (robot z): a quadratic fitted to z over the
    5×5 pixels around the lowest one."""
    z = np.where(on_end, points[..., 2], np.inf)
    v, u = np.unravel_index(np.argmin(z), z.shape)
    dv, du = np.mgrid[-2:3, -2:3]
    patch = z[v - 2:v + 3, u - 2:u + 3].ravel()
    assert np.all(np.isfinite(patch)), "the lowest point must be inside the end, not on its outline"
    A = np.column_stack([np.ones(25), du.ravel(), dv.ravel(), du.ravel() ** 2, (du * dv).ravel(), dv.ravel() ** 2])
    c = np.linalg.lstsq(A, patch, rcond=None)[0]
    offset = np.linalg.solve([[2 * c[3], c[4]], [c[4], 2 * c[5]]], -c[1:3])
    return np.array([origin[0] + u + offset[0], origin[1] + v + offset[1]])


# --- the lab, unchanged --------------------------------------------------------------------------


def test_the_lab_scene_is_the_default_and_draws_what_it_drew():
    """scene = "lab" in the config, or asked per cow, renders bit for bit what the default does."""
    effects = render_effects(load_world_table())
    table = copy.deepcopy(load_world_table())
    assert table.get("scene", "lab") == "lab"
    table["scene"] = "lab"
    explicit = build_world(table, clock=ManualClock())
    default = default_world()
    without = copy.deepcopy(load_world_table())
    without.pop("scene", None)
    absent = build_world(without, clock=ManualClock())
    pairs = [SimStereoPair(w, effects=effects, seed=4) for w in (default, explicit, absent)]
    for stage in ("rig", "cow"):
        if stage == "cow":
            default.new_cow(3)
            explicit.new_cow(3, scene="lab")
            absent.new_cow(3)
        for frame_id in (1, 2):
            t_s = 0.2 * frame_id
            frames = [p.render_pair_at(frame_id, t_s) for p in pairs]
            for other in frames[1:]:
                for a, b in zip(frames[0], other):
                    assert np.array_equal(a.image, b.image), f"{stage} frame {frame_id} {a.name}"
        assert all(w.scene_kind == "lab" for w in (default, explicit, absent))
    scene = default.scene(1.0, 9)
    assert scene.kind == "lab" and scene.look is None
    # the lab's cow is the herd's: tips at the centres of the holes, the herd's teats
    np.testing.assert_array_equal(default.true_tips_robot(0.0), explicit.true_tips_robot(0.0))


def test_the_scene_setting_is_checked():
    table = copy.deepcopy(load_world_table())
    table["scene"] = "barn"
    with pytest.raises(ConfigError, match=r"world\.scene.*'barn'.*\['lab', 'parlour'\]"):
        build_world(table, clock=ManualClock())
    table["scene"] = "parlour"
    table["mode"] = "cow"
    world = build_world(table, clock=ManualClock())
    assert world.default_scene == "parlour" and world.scene_kind == "parlour"
    assert world.new_cow(4, scene="lab") is world.cow and world.scene_kind == "lab"
    world.use_rig()
    assert world.scene_kind == "lab"  # the rig is always the lab's
    with pytest.raises(ValueError, match="scene"):
        world.new_cow(1, scene="barn")


# --- the parlour scene ---------------------------------------------------------------------------


def test_parlour_teats_are_drawn_per_cow_in_the_ranges_from_the_herds_tips():
    world = default_world()
    for cow in range(12):
        herd_tips = world.herd.cow(cow).udder.tips_mm
        world.new_cow(cow, scene="parlour")
        teats = world.cow.udder
        np.testing.assert_array_equal(teats.tips_mm, herd_tips)  # the herd places the tips
        assert np.all((teats.lengths_mm >= 30.0) & (teats.lengths_mm <= 70.0))
        assert np.all((teats.diameters_mm >= 15.0) & (teats.diameters_mm <= 30.0))
        tilt = np.degrees(np.arccos(teats.axes[:, 2]))
        assert np.all(tilt <= 25.0 + 1e-9)
        look = world.parlour_cow
        assert np.all(2.0 * look.end_radius_mm >= 0.7 * teats.diameters_mm - 1e-9)
        assert look.hock_width_mm == world.cow.hock_width_mm


def test_the_truth_is_the_lowest_point_of_the_rendered_teat_end():
    world = _parlour_world(3)
    truth = world.true_pixels(0.0)
    tips = world.true_tips_robot(0.0)
    offsets = []
    for side in SIDES:
        _, depth = _clean(world, side)
        T_camera_robot = invert_transform(world.camera_poses(0.0)[SIDES.index(side)])
        for i in range(4):
            origin, points, on_end = _end_pixels(world, side, depth, i)
            assert on_end.sum() > 200, f"{side} teat {i + 1}: its end is not in view"
            low = _lowest_point_px(origin, points, on_end)
            assert np.linalg.norm(low - truth[side][i]) < 0.5, (side, i, low, truth[side][i])
            # the truth is ON the drawn surface: the pixel nearest it sees the tip within a pixel's size
            u, v = np.round(truth[side][i]).astype(int) - origin
            assert np.linalg.norm(points[v, u] - tips[i]) < 0.5
            # and the outline's bottom is the end sphere's silhouette (within 1 px), below the truth
            r1 = float(world.parlour_cow.end_radius_mm[i])
            n = np.random.default_rng(i).normal(size=(20000, 3))
            n /= np.linalg.norm(n, axis=1)[:, None]
            n = n[n @ world.teat_geometry(0.0).axes[i] < 0.0]
            sphere = (tips[i] + r1 * Z + r1 * n) @ T_camera_robot[:3, :3].T + T_camera_robot[:3, 3]
            silhouette_v = world.camera_model(side).project(sphere)[:, 1].max()
            bottom_v = origin[1] + np.nonzero(on_end)[0].max()
            assert abs(bottom_v - silhouette_v) <= 1.0, (side, i, bottom_v, silhouette_v)
            offsets.append(silhouette_v - truth[side][i][1])
    # seen from below at ~45°, the lowest point is well inside the outline (several pixels above its bottom)
    assert min(offsets) > 3.0


def test_no_dark_hole_at_the_tip_in_the_parlour_but_one_in_the_lab():
    effects = render_effects(load_world_table())
    parlour = _parlour_world(3)
    lab = default_world()
    lab.new_cow(3, scene="lab")
    for world, expect_hole in ((parlour, False), (lab, True)):
        pair = SimStereoPair(world, effects=effects, seed=1)
        frames = dict(zip(SIDES, pair.render_pair_at(1, 0.0)))
        truth = world.true_pixels(0.0)
        for side in SIDES:
            image = frames[side].image.astype(float)
            for i in range(4):
                u, v = np.round(truth[side][i]).astype(int)
                tip = image[v - 1:v + 2, u - 1:u + 2].mean()
                ring = image[v - 8:v + 9, u - 8:u + 9]
                yy, xx = np.mgrid[-8:9, -8:9]
                around = np.median(ring[(np.hypot(xx, yy) > 5) & (np.hypot(xx, yy) < 8)])
                if expect_hole:
                    assert tip < 0.6 * around, (side, i, tip, around)
                else:
                    assert tip > 0.8 * around and tip > 30.0, (side, i, tip, around)


def test_two_cows_differ_in_light_exposure_and_teat_size():
    a, b = _parlour_world(3), _parlour_world(7)
    look_a, look_b = a.parlour_cow, b.parlour_cow
    assert not np.allclose(look_a.lamp_offset_mm, look_b.lamp_offset_mm)
    assert look_a.exposure != look_b.exposure and look_a.teat_skin != look_b.teat_skin
    assert not np.allclose(a.cow.udder.diameters_mm, b.cow.udder.diameters_mm)
    assert not np.allclose(a.cow.udder.lengths_mm, b.cow.udder.lengths_mm)
    # and in the image: the end of teat 1 (its size in pixels and its brightness)
    stats = []
    for world in (a, b):
        image, depth = _clean(world, "left")
        origin, _, on_end = _end_pixels(world, "left", depth, 0)
        v, u = np.nonzero(on_end)
        stats.append((on_end.sum(), float(np.median(image[v + origin[1], u + origin[0]]))))
    (area_a, grey_a), (area_b, grey_b) = stats
    assert abs(area_a - area_b) > 0.1 * max(area_a, area_b) or abs(grey_a - grey_b) > 5.0, stats


def test_the_same_cow_is_the_same_image():
    effects = render_effects(load_world_table())
    images = []
    for _ in range(2):
        world = _parlour_world(5)
        pair = SimStereoPair(world, effects=effects, seed=2)
        images.append([f.image for t in (0.0, 0.4) for f in pair.render_pair_at(int(t * 10) + 1, t)])
    for x, y in zip(*images):
        assert np.array_equal(x, y)
    other = _parlour_world(6)
    pair = SimStereoPair(other, effects=effects, seed=2)
    assert not np.array_equal(pair.render_pair_at(1, 0.0)[0].image, images[0][0])


def test_the_scene_says_parlour_and_carries_its_look():
    world = _parlour_world(3)
    scene = world.scene(0.5, 4)
    assert scene.kind == "parlour" and scene.look is not None and len(scene.look.smears) == 4
    again = pickle.loads(pickle.dumps(scene))  # what the render worker receives
    assert again.kind == "parlour" and again.look == scene.look
    with pytest.raises(ValueError, match="kind"):
        Scene(scene.static_key, scene.static, scene.rig_key, scene.rig, kind="barn")


def test_a_fast_moving_teat_is_smeared_along_its_motion():
    world = _parlour_world(3)
    world.move_cow("kick", (0.0, 60.0, 0.0), 0.6, t_s=0.0)  # sideways, ~300 mm/s at its fastest
    effects = Effects.clean()
    T = invert_transform(world.camera_poses(0.15)[0])
    renderer = CameraRenderer(world.camera_model("left"))
    scene = world.scene(0.15, 1)
    sharp, _ = renderer.render_clean(T, scene)
    smeared = renderer.render(T, scene, effects)
    u, v = np.round(world.true_pixels(0.15)["left"][0]).astype(int)
    box = (slice(v - 40, v + 40), slice(u - 60, u + 60))

    def edge_strength(image):
        return float(np.abs(np.diff(image[box].astype(float), axis=1)).max())

    assert edge_strength(smeared) < 0.8 * edge_strength(sharp)


def test_the_render_worker_draws_the_parlour_as_in_process():
    world = _parlour_world(3)
    effects = render_effects(load_world_table())
    here = SimStereoPair(world, effects=effects, seed=5)
    models = {side: world.camera_model(side) for side in SIDES}
    worker = RenderWorker(models)
    try:
        for frame_id in (1, 2, 3):
            t_s = 0.2 * frame_id
            scene = world.scene(t_s, frame_id)
            jobs = [here._job(side, frame_id, t_s, scene, None) for side in SIDES]
            there = worker.render(jobs)
            for side, image in zip(SIDES, there):
                ours = here.render(side, frame_id, t_s, scene=scene).image
                assert np.array_equal(ours, image), f"{side} frame {frame_id}"
    finally:
        worker.close()


@pytest.mark.slow
def test_the_parlour_fast_path_draws_the_reference_bit_for_bit():
    """As tests/drivers/sim/test_render_fast_path.py for the lab: patches, caches and incremental
    compositing and blur draw what casting everything over the whole frame draws."""
    world = _parlour_world(2)
    effects = render_effects(load_world_table())
    fast = CameraRenderer(world.camera_model("right"))
    full = CameraRenderer(world.camera_model("right"), full_frame=True)
    T = invert_transform(world.camera_poses(0.0)[1])
    rig = None
    for k, t_s in enumerate((0.0, 0.3)):
        scene = world.scene(t_s, k + 1)
        rig = rig or scene.rig  # one rig layer per key (the world re-keys it when the cow moves)
        scene = Scene(scene.static_key, scene.static, scene.rig_key, rig, scene.dynamic, scene.lighting,
                      kind=scene.kind, look=scene.look)
        a = fast.render(T, scene, effects, np.random.default_rng([k, 1]))
        b = full.render(T, scene, effects, np.random.default_rng([k, 1]))
        assert np.array_equal(a, b), f"frame {k}: {np.count_nonzero(a != b)} pixels differ"
