"""Benchmark: automatic teat identification (issue 17; core/vision/teat_detect.py) on rendered pairs.

Per scene kind (`SCENES`): "lab" — the dummy teat rig and the simulated herd's holed teats; and
"parlour" — the parlour scene's real-looking rounded teats with no hole (drivers/sim/parlour_cow.py).
Each on ≥ 300 held-out stereo pairs (`--quick`: 30) rendered by the simulated floor cameras
(drivers/cameras/sim_camera.py, config/world.toml's lab, noise and blur on; the lab's glints, the
parlour's own lighting, exposure and motion smear), detected as that scene (`detect_teats(scene=)`,
what the console's `detect_scene` setting picks) with the console's calibration
(config/default.toml's [calibration] file) and no prediction, then scored against the world's truth
(used for scoring and for setting the scene only, never by the detector). The figures of a scene
other than the lab are named with its kind in front: `parlour_recall`, `parlour_error_mm_p95`, ...

Held-out seeds. Lab: pair k uses herd cow HELD_OUT_FIRST_COW + k (cows 1000…1299) and scenario
stream rng([HELD_OUT_SCENARIO_SEED, k]); the lab finder was tuned on cows 0–599 with scenario
streams rng([7, k]), k < 400. Parlour: cow PARLOUR_HELD_OUT_FIRST_COW + k (cows 3000…3299) drawn in
the parlour scene, scenario stream rng([PARLOUR_HELD_OUT_SCENARIO_SEED, k]) = rng([27, k]); the
parlour finder and its stereo gates were tuned on cows 0–399 with streams rng([7, k]), k < 400 (the
bench's own scene set-up, `rendered_pairs`). `mothership bench --seed S` shifts cows and streams by
10 000·S. The tests use cows below 100: nothing here was seen while tuning.

Scenarios, drawn per pair (`_scenario`; lab / parlour chances):
- "clear" (25 / 35 %): the cow at the stall's place, the effector out of view;
- "effector" (30 / 35 %): the effector with its four cups (picked from the stand) and the
  calibration marker (a white post with a dark dot) under her udder, 50–300 mm below the placement
  pose and up to 70 mm forward or back, 90 mm to either side — cups, chassis and marker in view, a
  teat often hidden by them in one image;
- "marker" (10 / 10 %): the effector placed so that the calibration marker's dot is in both images
  at about the teats' depth, beside them (a candidate in each image that must not become a teat);
- "out_of_view" (20 / 20 %): she stepped sideways or forward (a sudden movement of 100–240 mm
  that has ended) so one or more tips leave an image; half of these with the effector in view too;
- "rig" (15 % lab only): the dummy teat rig of thesis §2.1.6 with its teats moved about on its joints.
Every pair also has the lab's clutter, the doorframe corner, the hose-nozzle distractor with its
dark bore and the cow's sway at a random instant; the lab's glints on the hole rims (15 % per tip,
§5.2); in the parlour the cow's udder, legs, belly and her tail (hanging into view for 45 % of the
cows), her dirt, hair, lamp and exposure. Her stored pattern (as the console would have it: 20
earlier 1 px selections folded in, server/bench/bench_executor.py's `_stored_pattern` way) is given
in half of the pairs.

Truth, lab: a tip is visible in an image when its whole hole lies inside the image (a hole cut by
the border has no centre to find) and the depth the renderer drew there (a clean render of the same
scene) is the tip face's own at the hole's centre and at four points just inside its rim and four
just outside (0.8 and 1.6 hole radii) — not hidden by a cup, the chassis or another teat, nor right
against the edge of one (the hole then merges with the occluder's dark edge: no rim of face to find
its centre by). Parlour (`_parlour_visibility`): the tip (the lowest point of the rounded end) and
the lower part of the end's outline (±75° about the teat's axis as seen) inside the image, the
drawn depth the end's own at the tip and just inside that outline, and nothing nearer than the end
just outside it (an end whose outline a cup, the tail or another teat crosses has no outline to
find it by).

Figures (per scene): `recall` — of the visible tips that can be reported (seen in both images, or
in one with her pattern given), the fraction reported within FOUND_PX of the true projection (any
label; lab 2 px, parlour 10 px ≈ 3 mm: a parlour tip is not a point on the image to click but
inside the end's outline); `label_accuracy` — of the reported teats near a true tip, the fraction
with its id; `false_teats_per_image` — reported pixels farther than FALSE_PX from every true tip,
per image (lab 3 px, parlour 15 px); `error_mm_median` / `error_mm_p95` — 3-D error of the teats
reported seen in both images against the world's true tips (robot frame); `pattern_error_mm_median`
for teats placed from the pattern (no target); `ms_per_pair_median` — the detector's wall time per
pair with OpenCV on one thread (one core). `MOTHERSHIP_BENCH_DETECT_DUMP=FILE` writes every pair's
record (JSON) there.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.effector import EffectorConstants, flange_pose, folded_joints
from core.frames import invert_transform, transform_points
from core.placement import plan_placement
from core.stereo_rig import StereoRig
from core.teat_pattern import TeatPattern
from core.triangulation import triangulate
from core.vision.teat_detect import detect_teats
from drivers.calibration_files import load_stereo_rig
from drivers.config_files import load_toml
from server.bench.registry import BenchContext, Benchmark, Figure
from server.storage.cows import DEFAULT_ALPHA

BENCH = "detect"
HELD_OUT_FIRST_COW = 1000
HELD_OUT_SCENARIO_SEED = 17
PAIRS, QUICK_PAIRS = 300, 30
FOUND_PX = 2.0          # a reported pixel this near a true projection found that tip
FALSE_PX = 3.0          # ... farther than this from every true tip is a false teat
TARGETS = {"recall": 0.995, "label_accuracy": 0.995, "false_teats_per_image": 0.01, "error_mm_median": 0.5,
           "error_mm_p95": 1.5, "ms_per_pair_median": 150.0}
# Scenario kinds of a scene and the cumulative chance of each (module docstring)
LAB_KINDS = (("clear", 0.25), ("effector", 0.55), ("marker", 0.65), ("out_of_view", 0.85), ("rig", 1.0))
PARLOUR_KINDS = (("clear", 0.35), ("effector", 0.70), ("marker", 0.80), ("out_of_view", 1.0))
PARLOUR_HELD_OUT_FIRST_COW = 3000
PARLOUR_HELD_OUT_SCENARIO_SEED = 27
# A parlour tip has no hole to put a click on to the pixel: found within 10 px (~3 mm at the teats'
# ~750 mm), a false teat farther than 15 px from every true tip (off the smallest teat's end).
PARLOUR_FOUND_PX = 10.0
PARLOUR_FALSE_PX = 15.0
PARLOUR_TARGETS = {"recall": 0.99, "label_accuracy": 0.995, "false_teats_per_image": 0.02, "error_mm_median": 1.5,
                   "error_mm_p95": 4.0, "ms_per_pair_median": 150.0}
PATTERN_MILKINGS = 20
CLICK_SIGMA_PX = 1.0


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@dataclass
class LabScene:
    """The simulated lab, its cameras and an effector the bench places by hand."""

    world: Any
    pair: Any
    source: Any
    rig: StereoRig
    constants: EffectorConstants
    rig_tips: np.ndarray
    t_s: float = 10.0
    frame_id: int = 0


def _lab_scene(seed: int) -> LabScene:
    from drivers.cameras.sim_camera import SimStereoPair  # noqa: PLC0415 - the simulation, for the bench only
    from drivers.sim.clock import ManualClock  # noqa: PLC0415
    from drivers.sim.effector_state import FixedJointState  # noqa: PLC0415
    from drivers.sim.world_config import build_world, load_world_table, render_effects  # noqa: PLC0415

    table = load_world_table()
    constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
    x_L, theta = folded_joints(constants)
    stand = table["cup_stand"]
    T_stand = flange_pose(stand["flange_xyz_mm"], np.radians(float(stand.get("flange_yaw_deg", 0.0))))
    # pads on at the stand: the effector picks its four cups up and keeps them for the whole run
    source = FixedJointState(T_stand, x_L, theta, [True] * 4)
    world = build_world({**table, "seed": seed}, clock=ManualClock(), effector=source, constants=constants)
    world.update(0.0)
    pair = SimStereoPair(world, effects=render_effects(table), seed=seed)
    calibration = load_toml("default.toml").get("calibration", {}).get("file", "calibration/sim_lab.yaml")
    return LabScene(world, pair, source, load_stereo_rig(calibration), constants, world.rig.geometry().tips_mm.copy())


def _scenario(rng: np.random.Generator, kinds: tuple[tuple[str, float], ...] = LAB_KINDS) -> dict[str, Any]:
    roll = rng.random()
    kind = next((name for name, upto in kinds if roll < upto), kinds[-1][0])
    out: dict[str, Any] = {"kind": kind, "pattern": bool(rng.random() < 0.5), "effector_drop_mm": None,
                           "step_mm": None, "t_offset_s": float(rng.uniform(0.0, 6.0)),
                           "marker_seed": int(rng.integers(0, 2**31))}
    if kind == "effector" or (kind == "out_of_view" and rng.random() < 0.5):
        out["effector_drop_mm"] = float(rng.uniform(50.0, 300.0))
        # off the placement's centre (further back towards the robot its chassis hides every teat)
        out["effector_shift_mm"] = [float(rng.uniform(-70.0, 70.0)), float(rng.uniform(-90.0, 90.0))]
    if kind == "out_of_view":
        axis = int(rng.integers(0, 3))   # sideways either way, or forward
        size = float(rng.uniform(100.0, 240.0))
        step = [[0.0, size, 0.0], [0.0, -size, 0.0], [size * 0.8, 0.0, 0.0]][axis]
        out["step_mm"] = [step[0], step[1], float(rng.normal(0.0, 20.0))]
    if kind == "rig":
        out["rig_offsets_mm"] = (rng.normal(0.0, [10.0, 10.0, 4.0], (4, 3))
                                 + rng.normal(0.0, [30.0, 40.0, 20.0], (1, 3))).tolist()
    return out


def _set_scene(lab: LabScene, cow: int, scenario: dict[str, Any], scene: str = "lab") -> float:
    """Put the cow (drawn in `scene`) or the rig and the effector where the scenario says; the
    instant to render."""
    world = lab.world
    lab.t_s += 9.0 + scenario["t_offset_s"]
    t = lab.t_s
    if scenario["kind"] == "rig":
        world.set_teats(lab.rig_tips + np.asarray(scenario["rig_offsets_mm"]))
    else:
        world.new_cow(cow, scene=scene)
        if scenario["step_mm"] is not None:
            world.move_cow("step", scenario["step_mm"], 0.3, t - 1.0)
    x_L, theta = folded_joints(lab.constants)
    if scenario["kind"] == "marker":
        _marker_beside_the_teats(lab, t, np.random.default_rng(scenario["marker_seed"]))
    elif scenario["effector_drop_mm"] is None:
        lab.source.set(T_robot_flange=np.eye(4), x_L_mm=x_L, theta_rad=theta)  # at the robot's base: out of view
    else:
        placement = plan_placement(world.true_tips_robot(t), lab.constants)
        T = np.array(placement.T_robot_flange, dtype=np.float64)
        T[:2, 3] += scenario["effector_shift_mm"]
        T[2, 3] -= scenario["effector_drop_mm"]
        lab.source.set(T_robot_flange=T, x_L_mm=placement.x_L_mm,
                       theta_rad=[solution.theta_rad for solution in placement.arm_solutions])
    return t


def _marker_beside_the_teats(lab: LabScene, t: float, rng: np.random.Generator) -> None:
    """The effector under her udder with the calibration marker's dot in both images at about the
    teats' depth (so it looks hole-sized beside them) and ≥ 60 px from every tip; the last pose
    tried if none is found in 300."""
    world = lab.world
    tips = world.true_tips_robot(t)
    placement = plan_placement(tips, lab.constants)
    tip_px = world.true_pixels(t)
    poses = [invert_transform(T) for T in world.camera_poses(t)]
    tip_depth = float(transform_points(poses[0], tips)[:, 2].mean())
    theta = [solution.theta_rad for solution in placement.arm_solutions]
    for _ in range(300):
        T = np.array(placement.T_robot_flange, dtype=np.float64)
        T[:3, 3] += [rng.uniform(-150.0, 150.0), rng.uniform(-150.0, 150.0), -rng.uniform(20.0, 120.0)]
        lab.source.set(T_robot_flange=T, x_L_mm=placement.x_L_mm, theta_rad=theta)
        dot = world.true_marker_robot(t)[None, :]
        ok = abs(float(transform_points(poses[0], dot)[0, 2]) - tip_depth) < 100.0
        for side, T_camera_robot in zip(("left", "right"), poses):
            model = world.camera_model(side)
            p = transform_points(T_camera_robot, dot)
            px = model.project(p)
            ok = ok and p[0, 2] > 0 and bool(model.contains_pixels(px)[0]) and \
                float(np.nanmin(np.hypot(*(tip_px[side] - px[0]).T))) > 60.0
        if ok:
            return


def _stored_pattern(world: Any, rig: StereoRig, rng: np.random.Generator, t_now: float) -> TeatPattern:
    """Her pattern as the console would have stored it (server/bench/bench_executor.py's way)."""
    T = np.asarray(rig.T_robot_camera, float)
    pattern = None
    for _ in range(PATTERN_MILKINGS):
        pixels = world.true_pixels(t_now - float(rng.uniform(0.0, 8.0)))
        left = pixels["left"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
        right = pixels["right"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
        tips = transform_points(T, triangulate(rig, left, right, method="optimal", sigma_px=CLICK_SIGMA_PX).points_mm)
        pattern = TeatPattern.from_tips(tips) if pattern is None else pattern.updated(tips, DEFAULT_ALPHA)
    assert pattern is not None
    return pattern


def _visibility(lab: LabScene, t: float, frame_id: int) -> dict[str, np.ndarray]:
    """(4,) bool per side: the tip's hole inside the image and not hidden (module docstring)."""
    world = lab.world
    scene = world.scene(t, frame_id)
    geometry = world.teat_geometry(t)
    out = {}
    for side, T_robot_camera in zip(("left", "right"), world.camera_poses(t)):
        T_camera_robot = invert_transform(T_robot_camera)
        _, depth = lab.pair.renderer(side).render_clean(T_camera_robot, scene)
        model = world.camera_model(side)
        visible = np.zeros(4, dtype=bool)
        for i in range(4):
            axis = geometry.axes[i]
            e1 = np.cross(axis, [1.0, 0.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(axis, e1)
            r = geometry.hole_diameter_mm / 2.0
            rim = np.array([[0, 0, 0], r * e1, -r * e1, r * e2, -r * e2])
            camera = transform_points(T_camera_robot, geometry.tips_mm[i] + rim)
            if np.any(camera[:, 2] <= 0):
                continue
            pixels = model.project(camera)
            # the whole hole inside the image (a hole cut by the border has no centre to find)
            if not (np.all(pixels >= 1.0) and np.all(pixels[:, 0] <= model.width_px - 2.0)
                    and np.all(pixels[:, 1] <= model.height_px - 2.0)):
                continue
            # not hidden: the drawn depth is the face's at the centre, four points 0.8 r out and four
            # 1.6 r out (a hole against an occluder's edge has no rim of face to find it by)
            spokes = pixels[1:] - pixels[0]
            probe = np.vstack([pixels[:1], pixels[0] + 0.8 * spokes, pixels[0] + 1.6 * spokes])
            depth_at = np.concatenate([camera[:, 2], camera[1:, 2]])
            cols = np.clip(np.round(probe[:, 0]).astype(int), 0, model.width_px - 1)
            rows = np.clip(np.round(probe[:, 1]).astype(int), 0, model.height_px - 1)
            drawn = depth[rows, cols]
            visible[i] = bool(np.all(np.abs(drawn - depth_at) < 2.0))
        out[side] = visible
    return out


def _parlour_visibility(lab: LabScene, t: float, frame_id: int) -> dict[str, np.ndarray]:
    """(4,) bool per side: the teat's end in view (module docstring): its tip and the lower part of
    its end's outline (±75° about the teat's axis, seen from the camera) inside the image, the
    drawn depth the end sphere's own just inside that outline and at the tip, and nothing nearer
    than the end just outside it (an occluder against the outline hides where it runs)."""
    world = lab.world
    scene = world.scene(t, frame_id)
    geometry = world.teat_geometry(t)
    radii = np.asarray(world.parlour_cow.end_radius_mm, dtype=np.float64)
    phi = np.radians(np.linspace(-75.0, 75.0, 7))
    out = {}
    for side, T_robot_camera in zip(("left", "right"), world.camera_poses(t)):
        T_camera_robot = invert_transform(T_robot_camera)
        _, depth = lab.pair.renderer(side).render_clean(T_camera_robot, scene)
        model = world.camera_model(side)
        R = T_camera_robot[:3, :3]
        visible = np.zeros(4, dtype=bool)
        for i in range(4):
            r = float(radii[i])
            C = transform_points(T_camera_robot, (geometry.tips_mm[i] + [0.0, 0.0, r])[None, :])[0]
            distance = float(np.linalg.norm(C))
            d = C / distance
            if C[2] <= r + 1.0:
                continue
            # the end sphere's outline: the circle of its points whose tangent plane holds the eye
            centre = C - (r * r / distance) * d
            rho = r * np.sqrt(1.0 - (r / distance) ** 2)
            a = R @ geometry.axes[i]
            w = -(a - (a @ d) * d)
            w /= np.linalg.norm(w)
            outline = centre + rho * (np.cos(phi)[:, None] * w + np.sin(phi)[:, None] * np.cross(d, w))
            inside, outside = C + 0.8 * (outline - C), C + 1.25 * (outline - C)
            tip = transform_points(T_camera_robot, geometry.tips_mm[i][None, :])
            probes = np.vstack([tip, inside, outside])
            pixels = model.project(probes)
            if not (np.all(pixels >= 1.0) and np.all(pixels[:, 0] <= model.width_px - 2.0)
                    and np.all(pixels[:, 1] <= model.height_px - 2.0)):
                continue
            cols = np.round(pixels[:, 0]).astype(int)
            rows = np.round(pixels[:, 1]).astype(int)
            drawn = depth[rows, cols].astype(np.float64)
            # the near side of the end sphere along each inside probe's ray
            q = inside / np.linalg.norm(inside, axis=1)[:, None]
            b = q @ C
            near = (b - np.sqrt(np.maximum(b * b - distance**2 + r * r, 0.0))) * q[:, 2]
            on_end = np.abs(drawn[1:8] - near) < 2.0
            visible[i] = bool(abs(drawn[0] - tip[0, 2]) < 2.0 and np.all(on_end)
                              and np.all(drawn[8:] > C[2] - r - 3.0))
        out[side] = visible
    return out


def _marker_in_view(lab: LabScene, t: float) -> bool:
    """Whether the calibration marker's dot is inside both images (it may still be hidden)."""
    world = lab.world
    if not world.draws_marker:
        return False
    dot = world.true_marker_robot(t)[None, :]
    for side, T_robot_camera in zip(("left", "right"), world.camera_poses(t)):
        p = transform_points(invert_transform(T_robot_camera), dot)
        if p[0, 2] <= 0 or not world.camera_model(side).contains_pixels(world.camera_model(side).project(p))[0]:
            return False
    return True


def _score_pair(detection: Any, truth_px: dict[str, np.ndarray], visible: dict[str, np.ndarray],
                truth_tips: np.ndarray, pattern_given: bool, found_px: float = FOUND_PX,
                false_px: float = FALSE_PX) -> dict[str, Any]:
    # fewer than two tips seen in both images: nothing can be placed (the selection needs two), not scored
    placeable = int(np.sum(visible["left"] & visible["right"])) >= 2
    record: dict[str, Any] = {"placeable": placeable, "findable": 0, "found": 0, "labelled": 0, "label_right": 0,
                              "false": 0, "errors_mm": [], "pattern_errors_mm": [], "missed": [], "false_at": [],
                              "wrong_labels": []}
    for side in ("left", "right"):
        other = "right" if side == "left" else "left"
        true_px = truth_px[side]
        reported = detection.pixels(side)
        for k in range(4):          # recall: each visible tip that can be reported
            if not placeable or not visible[side][k] or not (visible[other][k] or pattern_given):
                continue
            record["findable"] += 1
            near = np.hypot(*(reported - true_px[k]).T)
            if np.nanmin(np.where(np.isnan(near), np.inf, near)) <= found_px:
                record["found"] += 1
            else:
                record["missed"].append([side, k + 1])
        for k in range(4):          # labels and false teats: each reported pixel
            if np.isnan(reported[k, 0]):
                continue
            distance = np.hypot(*(true_px - reported[k]).T)
            distance = np.where(np.isnan(distance), np.inf, distance)
            nearest = int(np.argmin(distance))
            if distance[nearest] > false_px:
                record["false"] += 1
                record["false_at"].append([side, k + 1, np.round(reported[k], 1).tolist()])
            elif distance[nearest] <= found_px:
                record["labelled"] += 1
                if nearest == k:
                    record["label_right"] += 1
                else:
                    record["wrong_labels"].append([side, k + 1, nearest + 1])
    for k, teat in enumerate(detection.teats):
        if teat.robot_mm is None:
            continue
        error = float(np.linalg.norm(teat.robot_mm - truth_tips[k]))
        (record["errors_mm"] if teat.source == "stereo" else record["pattern_errors_mm"]).append(round(error, 4))
    return record


@dataclass(frozen=True)
class SceneBench:
    """How one scene kind is benched: its scenario kinds, held-out cows and scenario streams, when
    a reported pixel found a tip or is a false teat, which tips count as visible, its targets."""

    kinds: tuple[tuple[str, float], ...]
    first_cow: int
    scenario_seed: int
    found_px: float
    false_px: float
    visibility: Callable[[LabScene, float, int], dict[str, np.ndarray]]
    targets: dict[str, float]


@dataclass
class RenderedPair:
    """One bench pair: the scenario, the images, the truth (for scoring only) and her pattern."""

    k: int
    cow: int | None
    scenario: dict[str, Any]
    t_s: float
    left: np.ndarray
    right: np.ndarray
    visible: dict[str, np.ndarray]
    pattern: TeatPattern | None
    true_px: dict[str, np.ndarray]
    true_tips: np.ndarray


def rendered_pairs(lab: LabScene, scene: str, spec: SceneBench, count: int, *, first_cow: int,
                   scenario_seed: int, start: int = 0) -> Iterator[RenderedPair]:
    """Pairs k = start … start + count − 1 of a scene: cow first_cow + k, scenario rng([scenario_seed, k])
    (the bench's held-out ones, or a tuning set's)."""
    for k in range(start, start + count):
        cow = first_cow + k
        rng = np.random.default_rng([scenario_seed, k])
        scenario = _scenario(rng, spec.kinds)
        t = _set_scene(lab, cow, scenario, scene)
        lab.frame_id += 1
        left, right = lab.pair.render_pair_at(lab.frame_id, t)
        visible = spec.visibility(lab, t, lab.frame_id)
        pattern = _stored_pattern(lab.world, lab.rig, rng, t) if scenario["pattern"] else None
        yield RenderedPair(k, cow if scenario["kind"] != "rig" else None, scenario, t, left.image, right.image,
                           visible, pattern, lab.world.true_pixels(t), lab.world.true_tips_robot(t))


def _run_scene(ctx: BenchContext, count: int, scene: str) -> tuple[list[dict[str, Any]], list[float]]:
    spec = SCENES[scene]
    lab = _lab_scene(ctx.seed)
    records, times = [], []
    threads = cv2.getNumThreads()
    with lab.pair.left, lab.pair.right:
        for pair in rendered_pairs(lab, scene, spec, count, first_cow=spec.first_cow + 10_000 * ctx.seed,
                                   scenario_seed=spec.scenario_seed + 10_000 * ctx.seed):
            cv2.setNumThreads(1)   # one core
            try:
                started = time.perf_counter()  # wall time: the figure
                detection = detect_teats(pair.left, pair.right, lab.rig, pattern=pair.pattern, scene=scene)
                times.append((time.perf_counter() - started) * 1e3)
            finally:
                cv2.setNumThreads(threads)
            record = _score_pair(detection, pair.true_px, pair.visible, pair.true_tips, pair.pattern is not None,
                                 spec.found_px, spec.false_px)
            record.update(pair=pair.k, cow=pair.cow, scenario=pair.scenario,
                          marker_in_view=_marker_in_view(lab, pair.t_s),
                          visible={side: pair.visible[side].tolist() for side in pair.visible},
                          candidates={side: len(detection.candidates[side]) for side in ("left", "right")},
                          sources=[teat.source for teat in detection.teats],
                          scores=[round(teat.score, 3) for teat in detection.teats], ms=round(times[-1], 2),
                          notes=list(detection.notes))
            if scene == "parlour":
                record["tail_in_view"] = bool(lab.world.parlour_cow.tail_in_view)
            records.append(record)
            if record["missed"] or record["false"] or record["wrong_labels"]:
                _log(f"  detect {scene} pair {pair.k} ({pair.scenario['kind']}, cow {pair.cow}): missed "
                     f"{record['missed']} false {record['false_at']} wrong labels {record['wrong_labels']}")
    return records, times


# Scene kind → how it is benched.
SCENES = {
    "lab": SceneBench(LAB_KINDS, HELD_OUT_FIRST_COW, HELD_OUT_SCENARIO_SEED, FOUND_PX, FALSE_PX, _visibility, TARGETS),
    "parlour": SceneBench(PARLOUR_KINDS, PARLOUR_HELD_OUT_FIRST_COW, PARLOUR_HELD_OUT_SCENARIO_SEED, PARLOUR_FOUND_PX,
                          PARLOUR_FALSE_PX, _parlour_visibility, PARLOUR_TARGETS),
}


def _figures(scene: str, records: list[dict[str, Any]], times: list[float], targets: dict[str, float],
             found_px: float = FOUND_PX, false_px: float = FALSE_PX) -> list[Figure]:
    pairs = len(records)
    findable = sum(r["findable"] for r in records)
    found = sum(r["found"] for r in records)
    labelled = sum(r["labelled"] for r in records)
    right = sum(r["label_right"] for r in records)
    false = sum(r["false"] for r in records)
    errors = np.array([e for r in records for e in r["errors_mm"]])
    pattern_errors = np.array([e for r in records for e in r["pattern_errors_mm"]])
    kinds = {}
    for r in records:
        kinds[r["scenario"]["kind"]] = kinds.get(r["scenario"]["kind"], 0) + 1
    extra = {"pairs": pairs, "scenarios": kinds, "marker_in_view": sum(r["marker_in_view"] for r in records),
             "unplaceable_pairs": sum(not r["placeable"] for r in records),
             "pattern_given": sum(r["scenario"]["pattern"] for r in records)}
    if any("tail_in_view" in r for r in records):
        extra["tail_in_view"] = sum(bool(r.get("tail_in_view")) for r in records)
    recall = found / findable if findable else float("nan")
    label_accuracy = right / labelled if labelled else float("nan")
    false_rate = false / (2 * pairs) if pairs else float("nan")
    median = float(np.median(errors)) if len(errors) else float("nan")
    p95 = float(np.percentile(errors, 95)) if len(errors) else float("nan")
    ms = float(np.median(times)) if times else float("nan")

    def at_least(value: float, key: str) -> tuple[str, bool]:
        return f">= {targets[key]:g}", bool(value >= targets[key])

    def at_most(value: float, key: str) -> tuple[str, bool]:
        return f"<= {targets[key]:g}", bool(value <= targets[key])

    name = f"{scene}_" if scene != "lab" else ""
    rows = [
        ("recall", recall, "", findable, f"visible tips reported within {found_px:g} px of their true projection "
         "(seen in both images, or in one with her pattern given)", at_least(recall, "recall")),
        ("label_accuracy", label_accuracy, "", labelled, "reported tips near a true tip carrying its id (1–4)",
         at_least(label_accuracy, "label_accuracy")),
        ("false_teats_per_image", false_rate, "1/image", 2 * pairs, f"reported pixels > {false_px:g} px from every true tip",
         at_most(false_rate, "false_teats_per_image")),
        ("error_mm_median", median, "mm", len(errors), "3-D error of the teats seen in both images, robot frame",
         at_most(median, "error_mm_median")),
        ("error_mm_p95", p95, "mm", len(errors), "95th percentile of the same", at_most(p95, "error_mm_p95")),
        ("ms_per_pair_median", ms, "ms", len(times), "detector wall time per pair, OpenCV on one thread",
         at_most(ms, "ms_per_pair_median")),
    ]
    figures = [Figure(BENCH, f"{name}{key}", float(value), unit, samples, f"{scene}: {what}", target, passed, extra)
               for key, value, unit, samples, what, (target, passed) in rows]
    figures.append(Figure(BENCH, f"{name}pattern_error_mm_median",
                          float(np.median(pattern_errors)) if len(pattern_errors) else float("nan"), "mm",
                          len(pattern_errors), f"{scene}: 3-D error of the teats placed from her stored pattern "
                          "(seen in one image or none)"))
    figures.append(Figure(BENCH, f"{name}ms_per_pair_p95", float(np.percentile(times, 95)) if times else float("nan"),
                          "ms", len(times), f"{scene}: 95th percentile of the detector's time per pair"))
    return figures


def run(ctx: BenchContext) -> list[Figure]:
    count = QUICK_PAIRS if ctx.quick else PAIRS
    figures: list[Figure] = []
    dump: dict[str, Any] = {}
    for scene, spec in SCENES.items():
        started = time.perf_counter()
        records, times = _run_scene(ctx, count, scene)
        _log(f"  detect {scene}: {len(records)} pairs in {time.perf_counter() - started:.1f} s")
        figures += _figures(scene, records, times, spec.targets, spec.found_px, spec.false_px)
        dump[scene] = records
    path = os.environ.get("MOTHERSHIP_BENCH_DETECT_DUMP")
    if path:
        with open(path, "w") as handle:
            json.dump(dump, handle, indent=1)
    return figures


BENCHMARKS = [Benchmark(BENCH, "automatic teat identification on rendered pairs: recall, labels, false teats, "
                               "3-D error, time (issue 17)", run)]
