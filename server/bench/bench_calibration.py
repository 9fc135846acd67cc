"""Calibration acceptance (issue 7) in simulation: rendered board views → stereo calibration →
camera→robot re-fit on the robot twin → teat tips over the working volume against ground truth.

The world is the default lab (config/world.toml): TRUE cameras = thesis Table 3.1 (1360×1024,
fc ≈ 2590 px, om, T) on the floor; the 8×8-square board (30 mm squares) is rendered with the
renderer's noise (2 DN) and blur (0.6 px) at 20 poses 780–1150 mm away, the teat rig taken down.
The robot twin carries thesis Table 5.4's pose errors (mean −0.44, −0.45, 0.02 mm; σ 0.19–0.34 mm
per move).

Which ground truth. The robot frame is defined by its controller: a point's position "in the
robot frame" is the command that puts the tool on it. On the Table 5.4 robot that is the true
(simulated-world) position minus the mean error, and a constant offset between the simulated
world's robot frame and the controller's is invisible to any robot-referenced calibration (thesis
§6.1 after Table 5.4: the mean error may be the Microscribe→robot transform). So the ACCEPTANCE
figures (`tips_vs_robot_truth_*`) are against the ground truth as the robot realises it; the
`tips_vs_world_truth_*` figures are against the simulated world's frame and carry the 0.63 mm
Table 5.4 offset. `placement_*` shows which one matters: the robot is commanded to put the marker
on each estimated tip and the true distance from the true tip is measured — it is what the
robot-realised figure predicts (exactly so on a robot with the bias but no per-move scatter).

Measurement — the hardware's path: at each pose, after the robot twin reports stopped, a pair is
read from the lab's stereo cameras (drivers/cameras/sim_camera.SimStereoPair on the twin's clock;
the world draws the effector and the marker, drivers/sim/render/marker.py, on the twin's TRUE
flange, with the teat rig in place) and the marker is snapped in both images
(server.calibration.camera_to_robot_procedure.SnapMarkerObserver) near the pixels predicted from
the calibration under test and a camera→robot guess ~5 mm / 0.3° off the mount (~20 px in the
images). A pose where the rig hides the marker is dropped and named (`marker_poses_rejected`). The
true marker position is used only by the oracle cross-check (`marker_image_path_vs_oracle_max_mm`).

Two references for the point-cloud re-fit (server/calibration/camera_to_robot_procedure.py):
"robot" (the controller's positions; automatic) and "microscribe" (the simulated probe on the
marker at every pose; a person with the probe at each of the 24 poses). The probe's frame is
mapped to the robot's either as the lab would have it (`registered`: §2.1.5, the marker probed at
six robot poses far apart, translation only — the robot's bias goes into it) or with the world's
true T_robot_microscribe (`known`: an idealised set-up the lab could not have had).
"""

from __future__ import annotations

import copy
import time

import numpy as np

from core.calibration.stereo_calibration import calibrate_stereo, detect_stereo_views
from core.calibration.uncertainty import triangulation_uncertainty
from drivers.sim.clock import ManualClock
from drivers.sim.microscribe import Microscribe
from drivers.sim.render.effects import Effects
from drivers.sim.robot_physics import TABLE_5_4_MEAN_MM, TABLE_5_4_SIGMA_MM
from drivers.sim.world_config import build_world, load_world_table
from server.bench.registry import Benchmark, BenchContext, Figure
from core.calibration.volume import working_volume_grid
from core.frames import transform_points
from core.frames import make_transform
from scipy.spatial.transform import Rotation
from server.calibration.camera_to_robot_procedure import (
    DEFAULT_CLOUD_POINTS,
    DEFAULT_CLOUD_VISITS,
    poses_for_marker_targets,
    register_microscribe_frame,
    run_axis_method,
    run_point_cloud,
)
from server.calibration.sim_capture import sim_capture_calibration_pairs
from server.calibration.sim_session import (
    DEFAULT_MARKER_FLANGE_MM,
    SimMarkerProbe,
    marker_observer,
    sim_calibration_lab,
    snap_marker_observer,
    tips_in_robot_frame,
    true_tips_over_volume,
)

N_PAIRS = 20
CLOUD_POINTS = DEFAULT_CLOUD_POINTS  # 48 positions, each visited twice (see _spread figures)
CLOUD_VISITS = DEFAULT_CLOUD_VISITS
# The camera→robot guess the procedure predicts the marker's pixels with (and chooses where to go
# from): the mount, ~5 mm and 0.3° off — what a stale transform or a tape-measured mount gives.
GUESS_ERROR = make_transform(Rotation.from_rotvec(np.radians(0.3) * np.array([0.6, -0.8, 0.0])).as_matrix(),
                             [3.0, -3.0, 3.0])
# The axis method's start: the marker near the middle of the working volume.
CLOUD_CENTRE = np.array([[1.0, 0, 0, 1595.0], [0, 1.0, 0, -48.0], [0, 0, 1.0, 550.0], [0, 0, 0, 1.0]])


def guess_T(world) -> np.ndarray:
    return world.mount.T @ GUESS_ERROR


def cloud_targets(rig, T_robot_camera_guess, count: int, seed: int) -> np.ndarray:
    """Marker targets spread through the volume the (believed) cameras see, mapped to the robot with
    a rough T_robot_camera (a guess is enough to choose where to go)."""
    from server.calibration.camera_to_robot_procedure import cloud_targets_camera  # noqa: PLC0415

    return transform_points(T_robot_camera_guess, cloud_targets_camera(rig, count, seed))


def _register_microscribe(lab, rig, seed):
    """§2.1.5: the marker probed at six of the cloud's targets farthest apart (greedy), translation fitted."""
    world, twin, driver = lab.world, lab.twin, lab.robot
    targets = cloud_targets(rig, guess_T(world), CLOUD_POINTS, seed + 500)
    chosen = [int(np.argmax(np.linalg.norm(targets - targets.mean(axis=0), axis=1)))]
    while len(chosen) < 6:
        gap = np.min(np.linalg.norm(targets[:, None, :] - targets[chosen][None, :, :], axis=2), axis=1)
        chosen.append(int(np.argmax(gap)))
    poses = poses_for_marker_targets(targets[chosen], DEFAULT_MARKER_FLANGE_MM)
    return register_microscribe_frame(driver, SimMarkerProbe(world, twin), poses=poses,
                                      marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)


def _tip_figures(label, what, estimate, tips, reachable, target=True) -> list[Figure]:
    """tips_vs_robot_truth_* (the acceptance figure: against the command that puts the tool on each
    true tip) and tips_vs_world_truth_* (against the simulated world's frame: + the Table 5.4 offset)."""
    error = np.linalg.norm(estimate - tips, axis=1)
    error_robot = np.linalg.norm(estimate - reachable, axis=1)
    out = []
    suffix = f"_{label}" if label else ""
    for name, e, against, accept in (
            ("robot", error_robot, "the ground truth as the robot realises it (true − Table 5.4 mean error: the "
             "command that puts the tool on the tip) — ACCEPTANCE", target),
            ("world", error, "the simulated world's frame (the robot's Table 5.4 mean error, 0.63 mm, is in "
             "this figure; no robot-referenced calibration can see it)", False)):
        med, p95 = float(np.median(e)), float(np.percentile(e, 95))
        out.append(Figure("calibration", f"tips_vs_{name}_truth{suffix}_median_mm", med, "mm", len(tips),
                          f"{what}: teat tips over the volume (exact pixels) against {against}",
                          "< 0.5" if accept else None, bool(med < 0.5) if accept else None))
        out.append(Figure("calibration", f"tips_vs_{name}_truth{suffix}_p95_mm", p95, "mm", len(tips),
                          "p95 of the same", "< 1.0" if accept else None, bool(p95 < 1.0) if accept else None))
    return out


def _table(seed: int) -> dict:
    table = load_world_table()
    return {**table, "seed": seed, "render": {**table.get("render", {}), "glint_probability": 0.0}}


def _world(seed: int):
    """The ground-truth world for the truth side of the figures (tips, camera poses, probe)."""
    return build_world(_table(seed), clock=ManualClock())


def _lab(seed: int, twin_seed: int, **robot):
    """The lab the procedure measures in: the robot twin carrying the world's effector and marker,
    the world's stereo cameras (frames read after each stop), the teat rig in place."""
    return sim_calibration_lab(_table(seed), seed=twin_seed, **robot)


def _fit_and_check(lab, rig, tips, left, right, seed, T_robot_microscribe=None, *, probe_world=None,
                   points=CLOUD_POINTS, visits=CLOUD_VISITS, oracle=False):
    """The point-cloud re-fit, the marker snapped in a pair from the lab's cameras after each stop
    (oracle=True: the true projections instead — a cross-check only); T_robot_microscribe given:
    against the probe (of `probe_world`, default the lab's)."""
    world, twin, driver = lab.world, lab.twin, lab.robot
    guess = guess_T(world)
    observer = (marker_observer(world, twin, seed=seed) if oracle else snap_marker_observer(lab, rig, guess))
    targets = cloud_targets(rig, guess, points, seed)
    poses = poses_for_marker_targets(targets, DEFAULT_MARKER_FLANGE_MM)
    probe = dict(reference="microscribe", probe=SimMarkerProbe(probe_world or world, twin),
                 T_robot_microscribe=T_robot_microscribe) if T_robot_microscribe is not None else {}
    cloud = run_point_cloud(driver, observer, rig, poses=poses, marker_flange_mm=DEFAULT_MARKER_FLANGE_MM,
                            visits=visits, speed="fast", **probe)
    estimate = tips_in_robot_frame(rig, cloud.rigid.T_robot_camera, left, right)
    return cloud, estimate


def _placement(lab, estimate, tips, count: int):
    """Command the marker onto each of the first `count` estimated tips (estimates are controller
    coordinates) and measure, in the simulated world, how far the TRUE marker lands from the TRUE tip."""
    twin, driver = lab.twin, lab.robot
    poses = poses_for_marker_targets(estimate[:count], DEFAULT_MARKER_FLANGE_MM)
    landed = []
    for pose in poses:
        driver.move_linear(pose, speed="fast", wait=True)
        flange = twin.physics.flange_pose(twin.clock.now_s())
        landed.append(transform_points(flange, DEFAULT_MARKER_FLANGE_MM[None, :])[0])
    return np.linalg.norm(np.array(landed) - tips[:count], axis=1)


def run(ctx: BenchContext) -> list[Figure]:
    figures: list[Figure] = []
    world = _world(ctx.seed)
    truth = world.true_rig
    started = time.perf_counter()
    capture = sim_capture_calibration_pairs(world, N_PAIRS, seed=ctx.seed)
    render_s = time.perf_counter() - started
    started = time.perf_counter()
    views, failures, size = detect_stereo_views(capture.pairs, capture.board)
    detect_s = time.perf_counter() - started
    calibration = calibrate_stereo(views, capture.board, size)
    rig = calibration.rig
    figures.append(Figure("calibration", "pairs_detected", len(views), "pairs", N_PAIRS,
                          f"rendered pairs with the board found in both images (render {render_s:.0f} s, "
                          f"detect {detect_s:.0f} s)", f"= {N_PAIRS}", len(views) == N_PAIRS))
    figures.append(Figure("calibration", "stereo_rms_px", calibration.rms_px, "px", len(views),
                          "stereo RMS reprojection error on the rendered views"))
    fc_error = max(float(np.max(np.abs(getattr(rig, s).fc / getattr(truth, s).fc - 1.0))) for s in ("left", "right"))
    cc_error = max(float(np.max(np.abs(getattr(rig, s).cc - getattr(truth, s).cc))) for s in ("left", "right"))
    T_error = abs(rig.baseline_mm - truth.baseline_mm)
    figures.append(Figure("calibration", "fc_error_max_pct", 100 * fc_error, "%", 4,
                          "largest |fc/fc_true − 1| of the four focal lengths", "< 0.1", fc_error < 1e-3,
                          extra={"std_px": [rig.left.std.fc.tolist(), rig.right.std.fc.tolist()]}))
    figures.append(Figure("calibration", "cc_error_max_px", cc_error, "px", 4,
                          "largest |cc − cc_true| of the four principal-point coordinates", "< 3", cc_error < 3.0,
                          extra={"std_px": [rig.left.std.cc.tolist(), rig.right.std.cc.tolist()]}))
    figures.append(Figure("calibration", "baseline_error_mm", T_error, "mm", 1, "||T| − |T_true||", "< 0.3",
                          T_error < 0.3, extra={"T_error_mm": (rig.T - truth.T).tolist(), "T_std_mm": rig.T_std.tolist()}))

    tips, left, right = true_tips_over_volume(world)
    reachable = tips - np.asarray(TABLE_5_4_MEAN_MM)  # the commands that put the tool on the true tips
    with _lab(ctx.seed, ctx.seed) as lab:
        cloud, estimate = _fit_and_check(lab, rig, tips, left, right, ctx.seed)
        what = (f"reference robot, {len(cloud.points_camera)} positions × {CLOUD_VISITS} visits, marker snapped "
                "in pairs from the lab's cameras (the world draws it; teat rig in place)")
        figures += _tip_figures("", what, estimate, tips, reachable)
        figures.append(Figure("calibration", "marker_poses_rejected", len(cloud.rejected), "poses", CLOUD_POINTS,
                              "cloud positions dropped because the marker snap or the epipolar check failed "
                              "(e.g. the teat rig hides the marker in the lab's frames)",
                              extra={"rejected": [list(r) for r in cloud.rejected]}))
        # Placement: what the cups would see. Predicted by the robot-realised figure plus the per-move scatter.
        count = min(len(tips), 12 if ctx.quick else 60)
        placed = _placement(lab, estimate, tips, count)
        predicted_vec = estimate[:count] - reachable[:count]
        rng = np.random.default_rng(ctx.seed + 3)
        scatter = rng.normal(0.0, 1.0, (2000, 1, 3)) * np.asarray(TABLE_5_4_SIGMA_MM)
        predicted_median = float(np.median(np.linalg.norm(predicted_vec[None] + scatter, axis=2)))
        world_median = float(np.median(np.linalg.norm(estimate[:count] - tips[:count], axis=1)))
        figures.append(Figure("calibration", "placement_error_median_mm", float(np.median(placed)), "mm", count,
                              "the marker commanded onto each estimated tip: TRUE distance from the TRUE tip (Table "
                              f"5.4 robot). Predicted from tips_vs_robot_truth + per-move σ: {predicted_median:.3f} mm; "
                              f"the world-frame figure would predict ≥ {world_median:.3f} mm",
                              extra={"predicted_from_robot_truth_median_mm": predicted_median,
                                     "world_frame_median_mm": world_median,
                                     "p95_mm": float(np.percentile(placed, 95))}))
    with _lab(ctx.seed, ctx.seed + 4, bias_only=True) as lab_b:
        placed_b = _placement(lab_b, estimate, tips, count)
        predicted_b = np.linalg.norm(estimate[:count] - reachable[:count], axis=1)
        figures.append(Figure("calibration", "placement_vs_robot_truth_prediction_max_mm",
                              float(np.max(np.abs(placed_b - predicted_b))), "mm", count,
                              "on a robot with Table 5.4's mean error and no per-move scatter: largest |placement "
                              "error − tips_vs_robot_truth error| per tip (0: the robot-realised figure IS the "
                              "placement error)", "< 0.01", bool(np.max(np.abs(placed_b - predicted_b)) < 0.01),
                              extra={"placement_median_mm": float(np.median(placed_b)),
                                     "world_frame_median_mm": world_median}))
    with _lab(ctx.seed, ctx.seed) as lab:
        twin, driver = lab.twin, lab.robot
        ortho = float(np.max(cloud.rigid.orthogonality_errors))
        figures.append(Figure("calibration", "point_cloud_orthogonality", ortho, "", 3,
                              "largest eq. 6.7–6.12 orthogonality error of the rigid point-cloud fit", "< 1e-9",
                              ortho < 1e-9, extra={"residual_rms_mm": float(np.sqrt(np.mean(cloud.rigid.residuals_mm ** 2))),
                                                   "affine_orthogonality": cloud.affine.orthogonality_errors.tolist()}))
        axis = run_axis_method(driver, marker_observer(world, twin, seed=ctx.seed), rig, start_pose=CLOUD_CENTRE,
                               marker_flange_mm=DEFAULT_MARKER_FLANGE_MM)
        axis_tips = tips_in_robot_frame(rig, axis.T_robot_camera, left, right)
        figures.append(Figure("calibration", "axis_method_orthogonality", float(np.max(axis.orthogonality_errors)), "",
                              3, "largest orthogonality error of the thesis's axis method (reported as it is)",
                              extra={"errors": axis.orthogonality_errors.tolist(),
                                     "tips_error_median_mm": float(np.median(np.linalg.norm(axis_tips - tips, axis=1))),
                                     "tips_error_max_mm": float(np.max(np.linalg.norm(axis_tips - tips, axis=1)))}))
        # Reference "microscribe": the probe on the marker at every pose of the same cloud.
        registration = _register_microscribe(lab, rig, ctx.seed)
        T_registered = registration.T_robot_microscribe
        _, probe_registered = _fit_and_check(lab, rig, tips, left, right, ctx.seed, T_registered)
        _, probe_known = _fit_and_check(lab, rig, tips, left, right, ctx.seed, world.microscribe.T_robot_microscribe)
        figures += _tip_figures("microscribe_registered", f"reference microscribe, its frame registered from six "
                                "robot poses (§2.1.5; registration − true base "
                                f"{np.round(T_registered[:3, 3] - world.microscribe.base_robot_mm, 2).tolist()} mm)",
                                probe_registered, tips, reachable)
        figures += _tip_figures("microscribe_known", "reference microscribe with the world's TRUE "
                                "T_robot_microscribe (idealised set-up)", probe_known, tips, reachable)
        # What a probe as good everywhere as near its base would give (Table 6.2 error at any reach:
        # near_distance beyond the volume), true frame: the ceiling of the microscribe reference.
        ideal_world = copy.copy(world)
        ideal_world.microscribe = Microscribe(world.microscribe.base_robot_mm, seed=ctx.seed + 7,
                                              near_distance_mm=1e6)
        _, probe_ideal = _fit_and_check(lab, rig, tips, left, right, ctx.seed, world.microscribe.T_robot_microscribe,
                                        probe_world=ideal_world)
        figures += _tip_figures("microscribe_table_6_2_known", "reference microscribe, a probe with Table 6.2's "
                                "error at every reach and the TRUE frame (what neither the sim nor the lab has)",
                                probe_ideal, tips, reachable, target=False)

    with _lab(ctx.seed, ctx.seed, exact=True) as lab:
        _, exact_estimate = _fit_and_check(lab, rig, tips, left, right, ctx.seed)
        exact_error = np.linalg.norm(exact_estimate - tips, axis=1)
        figures.append(Figure("calibration", "tips_error_exact_robot_median_mm", float(np.median(exact_error)), "mm",
                              len(tips), "tips against the TRUE positions with an error-free robot twin (the "
                              "calibration chain alone: rendered images → stereo → re-fit)", "< 0.5",
                              bool(np.median(exact_error) < 0.5)))
        figures.append(Figure("calibration", "tips_error_exact_robot_p95_mm", float(np.percentile(exact_error, 95)),
                              "mm", len(tips), "p95 of the same", "< 1.0", bool(np.percentile(exact_error, 95) < 1.0)))
        _, oracle_estimate = _fit_and_check(lab, rig, tips, left, right, ctx.seed, oracle=True)
        figures.append(Figure("calibration", "marker_image_path_vs_oracle_max_mm",
                              float(np.max(np.linalg.norm(exact_estimate - oracle_estimate, axis=1))), "mm", len(tips),
                              "error-free robot: tips after the re-fit measured by snapping the marker in the lab's "
                              "camera frames vs by the true projections (test oracle): what the image measurement costs"))

    # Repeatability: each recalibration gets its own camera→robot re-fit, once on an error-free robot
    # (what the image subsets alone change) and once on the Table 5.4 robot (plus its per-move noise).
    with _lab(ctx.seed, ctx.seed + 1, exact=True) as lab_x, _lab(ctx.seed, ctx.seed + 2) as lab_n:
        _, reference_exact = _fit_and_check(lab_x, rig, tips, left, right, ctx.seed)
        runs = 3 if ctx.quick else 10
        rng = np.random.default_rng(ctx.seed + 1)
        T_registered_n = _register_microscribe(lab_n, rig, ctx.seed).T_robot_microscribe
        _, probe_reference = _fit_and_check(lab_n, rig, tips, left, right, ctx.seed, T_registered_n)
        exact_dev, noisy_dev, stale_dev, probe_dev = [], [], [], []
        for k in range(runs):
            subset = sorted(rng.choice(len(views), size=15, replace=False))
            again = calibrate_stereo([views[i] for i in subset], capture.board, size).rig
            _, estimate_x = _fit_and_check(lab_x, again, tips, left, right, ctx.seed + 10 + k)
            exact_dev.append(float(np.max(np.linalg.norm(estimate_x - reference_exact, axis=1))))
            _, estimate_n = _fit_and_check(lab_n, again, tips, left, right, ctx.seed + 10 + k)
            noisy_dev.append(float(np.max(np.linalg.norm(estimate_n - estimate, axis=1))))
            _, estimate_p = _fit_and_check(lab_n, again, tips, left, right, ctx.seed + 10 + k, T_registered_n)
            probe_dev.append(float(np.max(np.linalg.norm(estimate_p - probe_reference, axis=1))))
            stale = tips_in_robot_frame(again, cloud.rigid.T_robot_camera, left, right)
            stale_dev.append(float(np.max(np.linalg.norm(stale - estimate, axis=1))))
    figures.append(Figure("calibration", "recalibration_spread_robot_frame_max_mm", max(exact_dev), "mm", runs,
                          f"{runs} recalibrations from 15 of the 20 views, each with its camera→robot re-fit "
                          "(error-free robot): largest distance of a tip over the volume from the full "
                          "calibration's (thesis: up to 7 mm)", "< 0.5", max(exact_dev) < 0.5,
                          extra={"per_run_mm": exact_dev, "median_run_mm": float(np.median(exact_dev))}))
    figures.append(Figure("calibration", "recalibration_spread_table_5_4_robot_max_mm", max(noisy_dev), "mm", runs,
                          f"the same with every re-fit on the Table 5.4 robot ({CLOUD_POINTS} positions × "
                          f"{CLOUD_VISITS} visits, its per-move noise in each fit; reference robot) — ACCEPTANCE",
                          "< 0.5", max(noisy_dev) < 0.5, extra={"per_run_mm": noisy_dev, "median_run_mm": float(np.median(noisy_dev))}))
    figures.append(Figure("calibration", "recalibration_spread_microscribe_max_mm", max(probe_dev), "mm", runs,
                          "the same with every re-fit against the Microscribe (registered frame, its Table "
                          "6.2–6.3 noise in each fit; Table 5.4 robot)", "< 0.5", max(probe_dev) < 0.5,
                          extra={"per_run_mm": probe_dev, "median_run_mm": float(np.median(probe_dev))}))
    figures.append(Figure("calibration", "recalibration_spread_without_refit_max_mm", max(stale_dev), "mm", runs,
                          "the same recalibrations keeping the first T_robot_camera (no re-fit)",
                          extra={"per_run_mm": stale_dev, "median_run_mm": float(np.median(stale_dev))}))
    if not ctx.quick:
        figures += _spread_sources(world, rig, views, capture, size, tips, left, right, estimate, runs, ctx.seed)

    if not ctx.quick:
        figures += _blurred_optics(world, ctx.seed)

    samples = 50 if ctx.quick else 200
    unc = triangulation_uncertainty(rig, calibration.covariance, calibration.parameter_names, sigma_px=1.0,
                                    samples=samples, seed=ctx.seed)
    figures.append(Figure("calibration", "calibration_std_camera_frame_max_mm",
                          float(np.linalg.norm(unc.calibration_std_mm, axis=1).max()), "mm", len(unc.points_mm),
                          "1σ calibration part of a triangulated point over the volume, camera frame",
                          extra={"by_depth": unc.by_depth()}))
    figures.append(Figure("calibration", "calibration_aligned_max_mm", float(unc.calibration_aligned_mm.max()), "mm",
                          len(unc.points_mm), "calibration part left after the rigid (camera→robot) re-fit"))
    figures.append(Figure("calibration", "click_std_max_mm", float(np.linalg.norm(unc.click_std_mm, axis=1).max()),
                          "mm", len(unc.points_mm), "1σ click part for σ = 1 px clicks (thesis §6.3.2)"))
    return figures


def _spread_sources(world, rig, views, capture, size, tips, left, right, estimate, runs, seed) -> list[Figure]:
    """What dominates the recalibration spread on the Table 5.4 robot: the robot fit's own noise
    (the full calibration re-fitted `runs` times: no stereo change at all) and the old default
    (24 positions, one visit) against the new (CLOUD_POINTS × CLOUD_VISITS)."""
    out = []
    with _lab(seed, seed + 2) as lab:
        same = [float(np.max(np.linalg.norm(
            _fit_and_check(lab, rig, tips, left, right, seed + 10 + k)[1] - estimate, axis=1)))
            for k in range(runs)]
        rng = np.random.default_rng(seed + 1)
        old = []
        _, old_reference = _fit_and_check(lab, rig, tips, left, right, seed, points=24, visits=1)
        for k in range(runs):
            subset = sorted(rng.choice(len(views), size=15, replace=False))
            again = calibrate_stereo([views[i] for i in subset], capture.board, size).rig
            _, e = _fit_and_check(lab, again, tips, left, right, seed + 10 + k, points=24, visits=1)
            old.append(float(np.max(np.linalg.norm(e - old_reference, axis=1))))
    out.append(Figure("calibration", "refit_only_spread_table_5_4_robot_max_mm", max(same), "mm", runs,
                      f"{runs} re-fits of the SAME stereo calibration ({CLOUD_POINTS} × {CLOUD_VISITS}, Table 5.4 "
                      "robot): the robot fit's own noise", extra={"per_run_mm": same, "median_run_mm": float(np.median(same))}))
    out.append(Figure("calibration", "recalibration_spread_table_5_4_robot_24x1_max_mm", max(old), "mm", runs,
                      "the recalibration spread with the old default cloud (24 positions, one visit each)",
                      extra={"per_run_mm": old, "median_run_mm": float(np.median(old))}))
    return out


def _blurred_optics(world, seed: int) -> list[Figure]:
    """Softer, noisier optics (blur 1.5 px, noise 4 DN), 12 pairs: does the detector still hold?"""
    truth = world.true_rig
    capture = sim_capture_calibration_pairs(world, 12, seed=seed + 100,
                                            effects=Effects(noise_sigma_dn=4.0, blur_sigma_px=1.5))
    views, _, size = detect_stereo_views(capture.pairs, capture.board)
    rig = calibrate_stereo(views, capture.board, size).rig
    fc = max(float(np.max(np.abs(getattr(rig, s).fc / getattr(truth, s).fc - 1.0))) for s in ("left", "right"))
    cc = max(float(np.max(np.abs(getattr(rig, s).cc - getattr(truth, s).cc))) for s in ("left", "right"))
    T = abs(rig.baseline_mm - truth.baseline_mm)
    what = f"blur 1.5 px, noise 4 DN, 12 pairs ({len(views)} detected)"
    return [Figure("calibration", "blurred_fc_error_max_pct", 100 * fc, "%", 4, what, "< 0.1", fc < 1e-3),
            Figure("calibration", "blurred_cc_error_max_px", cc, "px", 4, what, "< 3", cc < 3.0),
            Figure("calibration", "blurred_baseline_error_mm", T, "mm", 1, what, "< 0.3", T < 0.3)]


BENCHMARKS = [Benchmark("calibration", "issue 7 acceptance: rendered stereo calibration, camera→robot re-fit, "
                        "tips in the robot frame, recalibration spread, uncertainty", run)]
