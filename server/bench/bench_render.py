"""Render speed of the simulated stereo pair: frames per second per camera, both cameras running.

Issue 3's target: both cameras together at ≥ 15 frames/s each on the 2-core machine. Measured on
the default lab (config/world.toml) with noise and blur on, reading pairs as the server does
(`SimStereoPair.read_pair`, the two cameras rendered in two threads):
- rig: the dummy teat rig (static teats: the cached layer) — the floor-camera lab as used;
- cow: a swaying cow (four teats re-cast every frame) with the effector and cups in view;
- effector cameras: the pair on the effector while the robot approaches (the background moves);
- checkerboard: calibration frames with the 8×8 board filling most of the view.

Per-frame CPU (`*_cpu_ms_per_frame_median`): the median over ≥ 20 frames of each camera of the
process CPU time of one camera's frame (world.scene, render, effects), the cameras read one after
the other in this thread. CPU time depends far less than wall time on the machine's other load,
but not at all is too much to hope for: on the 2-core VM, with another test series sharing the
cores, it moves by tens of per cent from one minute to the next (compare runs made together). The
cow scene has a target (≤ 10 ms a frame, issue: the cow with the effector in view); the same scene
with the effector rising under the udder every frame (nothing of it can be reused from the last
frame) is `cow_effector_rising_cpu_ms_per_frame_median`.
"""

from __future__ import annotations

import time

import numpy as np

from core.effector import flange_pose, folded_joints
from core.placement import plan_placement
from drivers.cameras.sim_camera import SimStereoPair
from drivers.sim.clock import ManualClock
from drivers.sim.effector_state import FixedJointState, JointState
from drivers.sim.world import checkerboard_pose_in_view
from drivers.sim.world_config import build_world, load_world_table, render_effects
from server.bench.registry import BenchContext, Benchmark, Figure

TARGET_FPS = 15.0
TARGET_COW_FRAME_MS = 10.0


def _pairs_per_second(pair: SimStereoPair, clock: ManualClock, count: int) -> tuple[float, list[float], float]:
    """(pairs per wall-clock second, wall durations, CPU seconds per pair — both threads)."""
    pair.read_pair()  # warm: ray maps, background cache
    durations = []
    cpu_started = time.process_time()
    for _ in range(count):
        clock.advance_s(1.0 / 15.0)
        started = time.perf_counter()
        left, right = pair.read_pair()
        durations.append(time.perf_counter() - started)
        assert left.frame_id == right.frame_id
    cpu_per_pair = (time.process_time() - cpu_started) / count
    return 1.0 / float(np.mean(durations)), durations, cpu_per_pair


def _cpu_per_frame(pair: SimStereoPair, clock: ManualClock, count: int) -> list[float]:
    """CPU seconds of each of `count` frames of each camera (left then right, in this thread)."""
    samples = []
    for _ in range(count):
        clock.advance_s(1.0 / 15.0)
        for camera in (pair.left, pair.right):
            started = time.process_time()
            camera.read()
            samples.append(time.process_time() - started)
    return samples


def _frame_figure(name: str, samples: list[float], what: str, *, target_ms: float | None = None) -> Figure:
    value = float(np.median(samples)) * 1000.0
    return Figure("render", name, value, "ms", len(samples),
                  f"{what}: median CPU time of one camera's frame (scene, render, noise and blur), each camera read "
                  "in turn in one thread", target=None if target_ms is None else f"<= {target_ms:g}",
                  passed=None if target_ms is None else value <= target_ms,
                  extra={"min_ms": float(np.min(samples)) * 1000.0,
                         "p90_ms": float(np.percentile(samples, 90)) * 1000.0})


def _cpu_figure(name: str, cpu_s: float, samples: int) -> Figure:
    return Figure("render", name, cpu_s * 1000.0, "ms", samples,
                  "CPU time per stereo pair (both threads): the cost independent of other load on the machine; "
                  "one free core gives about 1000/this pairs/s, two (the cameras render in parallel) up to twice that")


def _world(seed: int, *, effector: bool):
    table = load_world_table()
    clock = ManualClock()
    source = None
    if effector:
        from core.effector import EffectorConstants
        from drivers.config_files import load_toml

        constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
        x_L, theta = folded_joints(constants)
        source = FixedJointState(np.eye(4), x_L, theta, [True] * 4)
        world = build_world({**table, "seed": seed}, clock=clock, effector=source, constants=constants)
    else:
        world = build_world({**table, "seed": seed}, clock=clock)
    return world, clock, source, render_effects(table)


def run(ctx: BenchContext) -> list[Figure]:
    count = 10 if ctx.quick else 40
    frames = max(20, count)  # per camera, for the per-frame medians
    figures = []

    world, clock, _, effects = _world(ctx.seed, effector=False)
    pair = SimStereoPair(world, effects=effects, seed=ctx.seed)
    with pair.left, pair.right:
        fps, samples, cpu = _pairs_per_second(pair, clock, count)
        per_frame = _cpu_per_frame(pair, clock, frames)
    figures.append(Figure("render", "rig_fps_per_camera", fps, "frame/s", len(samples),
                          "default lab, teat rig, noise+blur: frames/s of EACH camera, both rendered per instant",
                          target=f">= {TARGET_FPS:g}", passed=fps >= TARGET_FPS))
    figures.append(_cpu_figure("rig_cpu_ms_per_pair", cpu, len(samples)))
    figures.append(_frame_figure("rig_cpu_ms_per_frame_median", per_frame, "default lab, teat rig"))

    world, clock, source, effects = _world(ctx.seed, effector=True)
    world.new_cow(ctx.seed)
    placement = plan_placement(world.true_tips_robot(0.0), world.constants)
    source.set(T_robot_flange=placement.T_robot_flange, x_L_mm=placement.x_L_mm,
               theta_rad=[s.theta_rad for s in placement.arm_solutions])
    pair = SimStereoPair(world, effects=effects, seed=ctx.seed)
    with pair.left, pair.right:
        world.update(0.0)
        fps, samples, cpu = _pairs_per_second(pair, clock, count)
        per_frame = _cpu_per_frame(pair, clock, frames)
        # then the effector rising 40 mm under the udder at 20 mm/s: it, its cups and the marker are
        # re-cast every frame
        T_place, t0 = placement.T_robot_flange, clock.now_s()
        theta = [solution.theta_rad for solution in placement.arm_solutions]

        def rising(t: float) -> JointState:
            T = T_place.copy()
            T[2, 3] -= 40.0 - 20.0 * ((t - t0) % 2.0)
            return JointState(T, placement.x_L_mm, theta, [True] * 4)

        source.follow(rising)
        rising_per_frame = _cpu_per_frame(pair, clock, frames)
    figures.append(Figure("render", "cow_effector_fps_per_camera", fps, "frame/s", len(samples),
                          "swaying cow (teats re-cast each frame), effector and 4 cups under the udder",
                          target=f">= {TARGET_FPS:g}", passed=fps >= TARGET_FPS))
    figures.append(_cpu_figure("cow_effector_cpu_ms_per_pair", cpu, len(samples)))
    figures.append(_frame_figure("cow_effector_cpu_ms_per_frame_median", per_frame,
                                 "swaying cow, effector and 4 cups under the udder", target_ms=TARGET_COW_FRAME_MS))
    figures.append(_frame_figure("cow_effector_rising_cpu_ms_per_frame_median", rising_per_frame,
                                 "swaying cow, effector and cups rising under the udder (all re-cast each frame)",
                                 target_ms=TARGET_COW_FRAME_MS))

    # cameras on the effector while the robot approaches at 100 mm/s (§5.4): the background moves
    table = load_world_table()
    table = {**table, "seed": ctx.seed, "cameras": {**table["cameras"], "mount": "effector"}}
    clock = ManualClock()
    constants = world.constants
    x_L, theta = folded_joints(constants)
    tips = world.true_tips_robot(0.0)
    source = FixedJointState(np.eye(4), x_L, theta)
    source.follow(lambda t: JointState(flange_pose(tips.mean(axis=0) + [-900.0 + 100.0 * t, 0.0, -300.0], 0.0),
                                       x_L, theta, [False] * 4))
    moving = build_world(table, clock=clock, effector=source, constants=constants)
    moving.use_rig()
    pair = SimStereoPair(moving, effects=effects, seed=ctx.seed)
    with pair.left, pair.right:
        fps, samples, cpu = _pairs_per_second(pair, clock, count)
        per_frame = _cpu_per_frame(pair, clock, frames)
    figures.append(Figure("render", "effector_cameras_moving_fps_per_camera", fps, "frame/s", len(samples),
                          "cameras on the effector approaching the rig at 100 mm/s (background re-cast each frame)",
                          target=f">= {TARGET_FPS:g}", passed=fps >= TARGET_FPS))
    figures.append(_cpu_figure("effector_cameras_moving_cpu_ms_per_pair", cpu, len(samples)))
    figures.append(_frame_figure("effector_cameras_moving_cpu_ms_per_frame_median", per_frame,
                                 "cameras on the effector approaching the rig"))

    world, clock, _, effects = _world(ctx.seed, effector=False)
    T_left, _ = world.camera_poses(0.0)
    world.place_checkerboard(checkerboard_pose_in_view(T_left, 760.0, world.checkerboard, tilt_deg=(10.0, -8.0)))
    pair = SimStereoPair(world, effects=effects, seed=ctx.seed)
    with pair.left, pair.right:
        fps, samples, _ = _pairs_per_second(pair, clock, max(3, count // 4))
        per_frame = _cpu_per_frame(pair, clock, frames)
    figures.append(Figure("render", "checkerboard_fps_per_camera", fps, "frame/s", len(samples),
                          "calibration frames: 8x8 board at 760 mm (anti-aliased squares, most of the image)"))
    figures.append(_frame_figure("checkerboard_cpu_ms_per_frame_median", per_frame,
                                 "calibration frames, the board held still at 760 mm"))
    return figures


BENCHMARKS = [Benchmark("render", "simulated stereo cameras: frames/s per camera with both rendering", run)]
