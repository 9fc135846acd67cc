"""Benchmark: the mothership routine EXECUTED on the twins (issue 5) — cups-on time, attach success,
placement error per teat and E-stop latency (the rotary platform: server/bench/bench_rotary.py).

Everything runs through the real drivers to their wire-level twins (`build_lab()`) on a virtual clock
(drivers/virtual_clock.py: the drivers' bytes go in-process with their wire time at the baud rate,
planning takes the modelled `[latency] planning_s`, time jumps to the next event when every thread
waits), so the same seed gives the same per-cow outcomes on a quiet or a busy host, as fast as the
CPU allows; with the default motion limits of config/motion.toml (printed to stderr and kept in each
figure's `extra`). `MOTHERSHIP_BENCH_EXECUTOR_DUMP=FILE` writes every cow's record (JSON) there.

Per simulated cow (world.new_cow(seed), cow mode: the herd's udders, sway, stall on the deck):
- the job starts when the stall arrives (retrieval begins); the teats become known
  `MOTHERSHIP_BENCH_EXECUTOR_TEATS_KNOWN_S` = 5 s later (an operator clicking eight points, or
  detection) — for the sequential schedule (thesis Fig. 2.10: nothing moves before the teats are
  known) they are given at the start, which changes nothing in its figure;
- "operator-like" clicks: the world's true pixels of the four tips in both images at that instant
  plus N(0, 1 px) per coordinate → `server.estimation.estimate_selection` (triangulation with the
  software's calibration, robot frame, placement) → `provide_teats`;
- the devices carry the thesis's error models (robot Table 5.4, linear Table 5.1, revolute
  Tables 5.2/5.3 — drivers/sim); the teat watch is the console's own live tracker
  (server/live_tracking.py, issue 15) started from those clicks and measuring the floor cameras'
  frames rendered on the worker's virtual clock at the cameras' 15 fps (server/tracking_on_demand.py;
  an estimate handed out 80 ms after its frame; frames rendered only while the job's decisions read
  the watch, retrieval to the top of the rise): the executor counts the udder's motion from the click
  instant with it (relative to the clicks) and the arms follow that motion from the end of the
  approach to the top of the rise (server/executor/following.py). `MOTHERSHIP_BENCH_EXECUTOR_WATCH=
  truth` puts back the bench's old stand-in (world truth 80 ms late + 0.5 mm noise) to compare;
- after each job whose cups left their pads the robot parks below the stand ([park]), so from the
  second cow on a retrieval starts with the rise into contact;
- figures: cups-on time ("teats known" → end of the release step) median and p95 for both
  schedules and the ratio of the medians; the same figure as planned (the profiles' durations)
  so the executor's own overhead is visible; attach success over all cups of both schedules;
  the horizontal placement error per teat at the top of the stroke (true joints vs true tips);
- cows partly out of the floor cameras' view (a true tip outside an image at the click instant:
  the operator marks it not visible there and the estimation places it from the cow's stored
  pattern fitted to her other clicks, `_stored_pattern` / core/pattern_fit.py; a tip outside
  both images, or clicks that do not fit the pattern, refuse the job with the estimation's own
  reason) as their own figures, and attach success over ALL cows (`attach_success`), over the
  cows with every tip in both images (`attach_success_clickable`), over the jobs that ran
  (`attach_success_jobs_run`) and on the pattern-placed teats (`attach_success_pattern_placed`);
- a cup no teat went into at the top of the rise is tried again before its pad lets go
  (server/executor/reattach.py, `[application] reattach_attempts`): `attach_success_first_rise`
  is what the first rise alone attached, `reattach_jobs` / `reattach_cups_recovered` what the
  retries did (their time is in the cups-on figures);
- every cup not attached with its cause (`_miss_causes`: click error, late commands under load,
  fast sway, sudden movement, following / device residual; lost at the crossing or in the
  insertion), one line each on stderr and counted in `cups_not_attached_*` figures.

E-stop latency: a real-time measurement, so on its own lab on a real-time clock (its drivers on ptys
to the twins, `MOTHERSHIP_BENCH_EXECUTOR_SPEED`, default 4×): jobs E-stopped during the approach
(robot, linear axes and servos busy), from the request to the last of the six stop commands written
(executor.estop's StopReport) in wall time.

Rotary: moved to server/bench/bench_rotary.py (`mothership bench --only rotary`).

NOTE on the virtual clock: the executed times are the devices' motion, the links' wire time and the
modelled planning latency; what the host's CPU costs is not in them (the wall time of the run is
reported beside the figures). The planned figures are the devices' profiles alone.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from core.frames import transform_points
from core.planning.limits import MotionLimits
from core.teat_pattern import TeatPattern
from core.triangulation import triangulate
from drivers.config_files import load_toml
from drivers.lab import build_lab, load_lab_config
from drivers.clock import RealTimeClock
from drivers.virtual_clock import VirtualClock
from drivers.sim.herd import Herd
from server.bench.registry import BenchContext, Benchmark, Figure
from server.estimation import estimate_selection
from server.bench.executor_misses import _in_view, _miss_causes, _miss_figures  # noqa: F401 - tests use them here
from server.tracking_on_demand import OnDemandTracking
from server.storage.cows import DEFAULT_ALPHA
from server.executor import JobExecutor, NoValidPlanError, prepare_lab, return_cups_to_stand, sim_teat_watch

BENCH = "executor"
# The E-stop part's real-time clock (the cows run on a virtual one): the latency is wall time from the
# request to the last stop written, which the clock's speed does not change (measured: median 5.4 ms at
# 4×, 6.8 ms at 8×, both max < 17 ms); 8× shortens the approach each E-stop waits for (64 s → 37 s for 20).
DEFAULT_SPEED = 8.0
# Cows run on this many processes, each its own lab and virtual clock (a fixed split: cow i on worker
# i % workers), so the figures depend on the seed and this number, never on the host's load. Three on
# a two-core host: a worker's threads pass the clock's token through the OS scheduler, so one worker
# leaves its core idle ~12 % of the time; a third fills those gaps (measured: 1.43 s a cow against 1.70).
DEFAULT_WORKERS = 3
CLICK_SIGMA_PX = 1.0
# The teat watch the executor reads (issue 15): "vision", the console's live tracker
# (server/live_tracking.py) on frames rendered on each worker's virtual clock
# (server/tracking_on_demand.py), at the cameras' rate with a modelled frame → estimate latency; or
# "truth", the world's tips late and noisy (server/executor/teat_watch.py), the bench before issue 15.
WATCH = os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_WATCH", "vision")
# How the teats become known (issue 17): "clicks", an operator's eight clicks (N(0, 1 px) on the true
# tips); "detect", the console's detector (core/vision/teat_detect.py) on the pair rendered at that
# instant, its pixels confirmed as they are and estimated as POST /selection does. SCENE: the cows
# drawn as the lab's dummy teats ("lab") or realistic ones ("parlour", drivers/sim/parlour_cow.py).
TEATS = os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_TEATS", "clicks")
SCENE = os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_SCENE", "lab")
DETECT_FRAME_ID = 3_000_000_000
# MOTHERSHIP_BENCH_EXECUTOR_TRACE=1: each record (in the dump) also keeps what the tracker gave per
# pair and the world's tips on a 20 Hz grid over the job, for replaying the teat track's prediction
# offline (scoring data only: nothing in a job reads it).
TRACE = bool(os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_TRACE"))
# MOTHERSHIP_BENCH_EXECUTOR_SCHEDULES=overlapped: each cow run on the console's own schedule only (half
# the work; the sequential figures and the ratio are then NaN) — for the end-to-end runs of issue 17.
SCHEDULES = tuple(s.strip() for s in os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_SCHEDULES",
                                                    "overlapped,sequential").split(",") if s.strip())
if not SCHEDULES or set(SCHEDULES) - {"overlapped", "sequential"}:
    raise ValueError(f"MOTHERSHIP_BENCH_EXECUTOR_SCHEDULES={','.join(SCHEDULES)!r}: give overlapped, "
                     "sequential or both, comma-separated")
CAMERA_PERIOD_S = 1.0 / 15.0      # the console's camera rate (15 fps)
TRACKER_LATENCY_S = 0.08          # exposure + transfer + the tracker's ~10 ms (as the truth watch's 80 ms)
# The job states whose decisions read the watch (server/executor/safety.py: fresh teats while
# retrieving; the teat-movement abort and the arm follower from the approach to the rise's top).
WATCHED_PHASES = ("idle", "waiting_for_teats", "retrieving", "approaching", "positioning", "applying")


def _env(name: str, default: float) -> float:
    value = os.environ.get(f"MOTHERSHIP_BENCH_EXECUTOR_{name}")
    return float(value) if value else default


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _wait_clock(lab: Any, t_s: float) -> None:
    lab.clock.sleep_until(t_s)


def _clicked_tips(lab: Any, limits: MotionLimits, rng: np.random.Generator,
                  at_s: float | None = None, cow: int | None = None) -> tuple[np.ndarray | None, str | None]:
    """(tips (4, 3) robot frame, None), or (None, the estimation's reason): `_clicked_selection`'s tips."""
    tips, _, why = _clicked_selection(lab, limits, rng, at_s, cow)
    return tips, why


def _clicked_selection(lab: Any, limits: MotionLimits, rng: np.random.Generator, at_s: float | None = None,
                       cow: int | None = None) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """(tips (4, 3) robot frame, their covariances (4, 3, 3), None), or (None, None, the estimation's
    reason) when the clicks cannot be made into tips. The operator clicks each tip that is inside an
    image (N(0, 1 px), kept inside the image: nobody clicks beyond its edge) and marks the others not
    visible; then the estimation places those from the cow's stored pattern (`_stored_pattern`)."""
    t = lab.clock.now_s() if at_s is None else at_s
    if TEATS == "detect":
        return _detected_selection(lab, limits, t, cow)
    pixels = lab.world.true_pixels(t)
    clicks, pattern = {}, None
    for side in ("left", "right"):
        model = lab.world.camera_model(side)
        true = np.asarray(pixels[side], float)
        seen = model.contains_pixels(np.nan_to_num(true, nan=-1e9))
        noisy = true + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
        noisy[:, 0] = np.clip(noisy[:, 0], 0.0, model.width_px - 1.0)
        noisy[:, 1] = np.clip(noisy[:, 1], 0.0, model.height_px - 1.0)
        noisy[~seen] = np.nan
        clicks[side] = noisy
    if np.isnan(clicks["left"]).any() or np.isnan(clicks["right"]).any():
        pattern = _stored_pattern(lab, np.random.default_rng([int(cow or 0), 7]))
    try:
        result = estimate_selection(lab.rig, lab.effector, clicks["left"], clicks["right"], method="optimal",
                                    sigma_px=CLICK_SIGMA_PX, cow_pattern=pattern, clearance_mm=limits.clearance_mm)
    except ValueError as error:
        return None, None, str(error)
    if result.misid is not None and result.misid.status == "rejected":
        return None, None, result.misid.reason
    covariances = np.array([t.covariance_robot_mm2 for t in result.teats], float)
    return np.asarray(result.tips_robot_mm, float), covariances, None


def _detected_selection(lab: Any, limits: MotionLimits, t: float,
                        cow: int | None) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """As `_clicked_selection`, with the detector's pixels on the pair rendered at clock time t in place
    of the clicks (a teat it did not find in an image: not visible there, placed from her pattern)."""
    from core.vision.teat_detect import detect_teats  # noqa: PLC0415

    left, right = lab.stereo.render_pair_at(DETECT_FRAME_ID + int(t * 1000), t)
    pattern = _stored_pattern(lab, np.random.default_rng([int(cow or 0), 7]))
    found = detect_teats(left.image, right.image, lab.rig, pattern=pattern, scene=SCENE, sigma_px=CLICK_SIGMA_PX)
    pixels = {side: np.array([getattr(teat, side) if getattr(teat, side) is not None else [np.nan, np.nan]
                              for teat in found.teats], float) for side in ("left", "right")}
    try:
        result = estimate_selection(lab.rig, lab.effector, pixels["left"], pixels["right"], method="optimal",
                                    sigma_px=CLICK_SIGMA_PX, cow_pattern=pattern, clearance_mm=limits.clearance_mm)
    except ValueError as error:
        return None, None, f"detection: {error}"
    if result.misid is not None and result.misid.status == "rejected":
        return None, None, f"detection: {result.misid.reason}"
    covariances = np.array([tip.covariance_robot_mm2 for tip in result.teats], float)
    return np.asarray(result.tips_robot_mm, float), covariances, None


# The stored pattern of a cow (server/storage/cows.py): first measured from one selection, then
# moved 10 % of the way to each application's tips (DEFAULT_ALPHA) over the previous milkings.
PATTERN_MILKINGS = 20


def _stored_pattern(lab: Any, rng: np.random.Generator) -> TeatPattern:
    """Her pattern as the console would have stored it: PATTERN_MILKINGS earlier selections with
    1 px clicks at other instants (other sway phases), each triangulated with the software's
    calibration, folded in with the console's update. The herd's udders do not change between
    milkings, so its error is the stored estimates' own (≈ 0.3 of one selection's)."""
    world, rig = lab.world, lab.rig
    T = np.asarray(rig.T_robot_camera, float)
    pattern = None
    for k in range(PATTERN_MILKINGS):
        pixels = world.true_pixels(float(rng.uniform(0.0, 600.0)))
        left = pixels["left"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
        right = pixels["right"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
        tips = transform_points(T, triangulate(rig, left, right, method="optimal", sigma_px=CLICK_SIGMA_PX).points_mm)
        pattern = TeatPattern.from_tips(tips) if pattern is None else pattern.updated(tips, DEFAULT_ALPHA)
    assert pattern is not None
    return pattern


def _tips_out_of_view(world: Any, at_s: float) -> list[str]:
    """The true tips outside a floor camera's image at clock time at_s ("right[0] at (612, -10) px of
    1280×1024"): an operator cannot click a teat that is not in the image. Empty: all in both."""
    pixels = world.true_pixels(at_s)
    out = []
    for side in ("left", "right"):
        model = world.camera_model(side)
        px = np.asarray(pixels[side], float)
        inside = model.contains_pixels(np.nan_to_num(px, nan=-1e9))  # NaN: behind the camera
        for k in np.flatnonzero(~inside):
            out.append(f"{side}[{k}] at ({px[k, 0]:.0f}, {px[k, 1]:.0f}) px of {model.width_px}×{model.height_px}")
    return out


def _run_cow(lab: Any, executor: JobExecutor, limits: MotionLimits, schedule: str, cow: int, teats_known_s: float,
             rng: np.random.Generator) -> dict[str, Any]:
    world = lab.world
    start = lab.clock.now_s()
    known_at = start + (teats_known_s if schedule == "overlapped" else 0.0)
    world.new_cow(cow, scene=SCENE)
    return_cups_to_stand(lab)
    if WATCH == "vision":  # the console's live tracker on frames rendered on this lab's clock
        tracking = OnDemandTracking(lab.stereo, lambda: lab.rig, lab.clock, period_s=CAMERA_PERIOD_S,
                                    latency_s=TRACKER_LATENCY_S,
                                    wanted=lambda: executor.state()["job_state"] in WATCHED_PHASES, scene=SCENE)
        watch = tracking.watch
    else:  # MOTHERSHIP_BENCH_EXECUTOR_WATCH=truth: the world's tips 80 ms late + 0.5 mm (the old bench)
        tracking, watch = None, sim_teat_watch(world, lab.clock, sigma_mm=0.5, seed=cow)
    job_id = executor.start_job(schedule=schedule, teat_watch=watch)
    _wait_clock(lab, known_at)
    seen_at = lab.clock.now_s()  # the images the operator clicks in
    out_of_view = _tips_out_of_view(world, seen_at)
    tips, covariances, why = _clicked_selection(lab, limits, rng, seen_at, cow)
    record: dict[str, Any] = {"cow": cow, "schedule": schedule, "job_id": job_id, "out_of_view": out_of_view}
    try:
        if tips is None:
            raise NoValidPlanError([f"the clicked pixels could not be triangulated: {why}"])
        if tracking is not None:
            tracking.follow(tips, covariances, seen_at, cow=str(cow))
        executor.provide_teats(job_id, tips, observed_at_s=seen_at)
    except NoValidPlanError as error:
        executor.abort(job_id, "no valid plan")
        job = executor.wait(job_id, 120.0)
        record.update(state="refused", reasons=list(error.reasons), cups=job["cups"])
        return record
    job = executor.wait(job_id, 120.0)
    planned = job["planned"]
    if schedule == "overlapped":
        planned_on = max(0.0, planned["retrieval_s"] - teats_known_s) + planned["application_to_release_s"]
    else:
        planned_on = planned["retrieval_s"] + planned["application_to_release_s"]
    steps = {row["name"]: row for row in job["steps"]}
    from_neutral = (steps["release"]["ended_s"] - steps["approach"]["started_s"]
                    if "release" in steps and "approach" in steps else None)
    record.update(state=job["state"], reason=job["reason"], cups=job["cups"], cups_on_s=job["cups_on_time_s"],
                  planned_cups_on_s=planned_on, errors=job["placement_error_mm"], from_neutral_s=from_neutral,
                  planned_from_neutral_s=planned["application_to_release_s"],
                  arm_follow=planned.get("arm_follow"),
                  tracked_shift_mm=planned.get("tracked_shift_mm"), park=planned.get("park"),
                  teat_watch=planned.get("teat_watch"),
                  retrieval_steps=[s["name"] for s in job["steps"] if s["phase"] == "retrieving"],
                  reattach=planned.get("reattach"),
                  click_error_mm=np.round(tips - world.true_tips_robot(seen_at), 3).tolist(),
                  seen_at_s=round(seen_at, 4), **_cow_motion(world.cow, start, steps, planned.get("reattach")))
    if tracking is not None:
        record["tracker"] = _tracker_against_truth(world, tracking, steps)
        if TRACE:
            record["trace"] = _trace(world, tracking, job["steps"], start)
    if job["state"] != "done" and executor.state()["latched_by"]:
        _recover(lab, executor, limits)
    return record


def _tracker_against_truth(world: Any, tracking: Any, steps: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Scoring only: each rendered pair's estimate against the world's tips at its instant, per tip
    measured there (its error per axis, how it was seen), and the tips the pair did not measure while
    the cameras can see them (before the approach) — the tracker's σ, bias and lost-tip rate."""
    approach = (steps.get("approach") or {}).get("started_s")
    errors: list[list[float]] = []
    views: list[str] = []
    lost = seen = 0
    for t, tips, measured, tip_views, _sigma in tracking.pairs:
        truth = world.true_tips_robot(t)
        for i in range(4):
            if measured[i]:
                errors.append(np.round(tips[i] - truth[i], 4).tolist())
                views.append(tip_views[i] or "stereo")
        if approach is None or t < approach:
            seen += 4
            lost += int(4 - np.count_nonzero(measured))
    span = (tracking.pairs[-1][0] - tracking.pairs[0][0]) if len(tracking.pairs) > 1 else 0.0
    return {"errors_mm": errors, "views": views, "lost_before_approach": lost, "tips_before_approach": seen,
            "pairs": len(tracking.pairs), "span_s": round(span, 3)}


def _trace(world: Any, tracking: Any, job_steps: list[dict[str, Any]], start_s: float) -> dict[str, Any]:
    """Scoring data for offline replays (TRACE): each pair's (t, tips, σ, measured) and the true tips on a grid."""
    ends = [s.get("ended_s") for s in job_steps if s.get("ended_s") is not None]
    end_s = max(ends) if ends else start_s
    grid = np.arange(start_s, end_s + 1e-9, 0.05)
    return {"pairs": [[round(t, 4), np.round(tips, 4).tolist(), np.round(sigma, 4).tolist(), measured.tolist()]
                      for t, tips, measured, _views, sigma in tracking.pairs],
            "truth": [[round(float(t), 4), np.round(world.true_tips_robot(float(t)), 4).tolist()] for t in grid],
            "steps": [[s["name"], s.get("started_s"), s.get("ended_s")] for s in job_steps]}


def _tracker_figures(rows: list[dict[str, Any]]) -> list[Figure]:
    """The live tracker against the truth over every rendered pair of every job (issue 15 item 5)."""
    tracked = [r["tracker"] for r in rows if r.get("tracker")]
    errors = np.array([e for t in tracked for e in t["errors_mm"]], float).reshape(-1, 3)
    views = [v for t in tracked for v in t["views"]]
    if not len(errors):
        return []
    stereo = np.array([v == "stereo" for v in views])
    lost = sum(t["lost_before_approach"] for t in tracked)
    seen = sum(t["tips_before_approach"] for t in tracked)
    pairs = sum(t["pairs"] for t in tracked)
    span = sum(t["span_s"] for t in tracked)
    norm = np.linalg.norm(errors, axis=1)
    extra = {"sigma_mm_xyz": np.round(errors.std(axis=0), 4).tolist(), "bias_mm_xyz": np.round(errors.mean(axis=0), 4).tolist(),
             "stereo_sigma_mm_xyz": np.round(errors[stereo].std(axis=0), 4).tolist() if stereo.any() else None,
             "single_image_sigma_mm_xyz": np.round(errors[~stereo].std(axis=0), 4).tolist() if (~stereo).any() else None,
             "single_image_share": round(float(np.mean(~stereo)), 4),
             "error_median_mm": _percentile(list(norm), 50), "error_p95_mm": _percentile(list(norm), 95),
             "lost_tips_before_approach": lost, "tips_before_approach": seen,
             "latency_ms": 1000.0 * TRACKER_LATENCY_S}
    out = [Figure(BENCH, f"tracker_sigma_{axis}_mm", float(errors[:, k].std()), "mm", len(errors),
                  f"the live tracker's estimate of a measured tip against the truth at its frame, {axis} (σ; every "
                  "rendered pair of every job, stereo and single-image)", extra=extra if k == 0 else {})
           for k, axis in enumerate("xyz")]
    out += [Figure(BENCH, f"tracker_bias_{axis}_mm", float(errors[:, k].mean()), "mm", len(errors),
                   f"the same, mean error {axis}") for k, axis in enumerate("xyz")]
    out.append(Figure(BENCH, "tracker_error_p95", _percentile(list(norm), 95), "mm", len(norm),
                      "the same, 3-D error (95th percentile)"))
    out.append(Figure(BENCH, "tracker_lost_tip_rate", 100.0 * lost / seen if seen else float("nan"), "%", seen,
                      "tips a pair did not measure before the approach (when nothing of the effector hides them)"))
    out.append(Figure(BENCH, "tracker_rate_hz", pairs / span if span > 0 else float("nan"), "pairs/s", pairs,
                      f"pairs measured per second of tracking (the cameras' {1.0 / CAMERA_PERIOD_S:g} fps; frame → "
                      f"estimate latency modelled {1000.0 * TRACKER_LATENCY_S:g} ms — the console measures its own, "
                      "bench --only console tracker_latency_ms_median)"))
    return out


def _cow_motion(cow: Any, start_s: float, steps: dict[str, dict[str, Any]],
                reattach: dict[str, Any] | None = None) -> dict[str, Any]:
    """What the cow did that can cost a cup: her sway (amplitudes, and the udder's horizontal speed
    during the rise, sampled every 20 ms) and whether a sudden movement (a step or kick) lasted
    during the job; and how late the rise ran against its planned duration (host load)."""
    out: dict[str, Any] = {"sway_amplitude_mm": np.round(cow.sway_amplitude_mm, 3).tolist(),
                           "sway_period_s": np.round(cow.sway_period_s, 3).tolist()}
    rise = steps.get("rise")
    if rise is not None:
        # with retries (server/executor/reattach.py) the rise step holds them too: the sway that
        # decided the final capture is the last retry's, the overrun is the first rise's own
        attempts = (reattach or {}).get("attempts") or []
        first_end = attempts[0]["started_s"] if attempts else rise["ended_s"]
        last_start = attempts[-1]["started_s"] if attempts else rise["started_s"]
        ts = np.arange(last_start, rise["ended_s"] + 1e-9, 0.02)
        w = 2.0 * np.pi / cow.sway_period_s
        velocity = cow.sway_amplitude_mm * w * np.cos(np.outer(ts, w) + cow.sway_phase_rad)  # (K, 3) mm/s
        out["sway_speed_rise_mm_s"] = round(float(np.max(np.hypot(velocity[:, 0], velocity[:, 1]))), 3)
        out["rise_overrun_s"] = round(first_end - rise["started_s"] - rise["planned_duration_s"], 4)
    end = steps["release"]["ended_s"] if "release" in steps else start_s + 60.0
    out["sudden_movement"] = bool(cow.moving_between(start_s, end))
    return out


def _safe_run_cow(lab: Any, executor: JobExecutor, limits: MotionLimits, schedule: str, cow: int,
                  teats_known_s: float, rng: np.random.Generator) -> dict[str, Any]:
    try:
        return _run_cow(lab, executor, limits, schedule, cow, teats_known_s, rng)
    except Exception as error:  # noqa: BLE001 - a link that died mid-job: count it (no cup attached), recover, go on
        _log(f"  cow {cow} {schedule}: {type(error).__name__}: {str(error)[:160]}")
        if not executor.state()["latched_by"]:
            executor.estop("bench recovery")
        _recover(lab, executor, limits)
        return {"cow": cow, "schedule": schedule, "state": "error", "reason": f"{type(error).__name__}: {error}",
                "cups": []}


def _recover(lab: Any, executor: JobExecutor, limits: MotionLimits) -> None:
    """After a fault (on a loaded host the EPOS twins' 30 ms frame timeout drops frames): reset, or
    reconnect the devices, home again and go to neutral, so the next cow starts clean."""
    for attempt in range(3):
        try:
            executor.reset()
            prepare_lab(lab, limits)
            return
        except Exception as error:  # noqa: BLE001 - keep the benchmark going, say what happened
            _log(f"  recovery attempt {attempt + 1}: {type(error).__name__}: {str(error)[:160]}")
            for device in lab.devices:
                try:
                    if not device.is_connected or attempt > 0:
                        device.disconnect()
                        device.connect()
                except Exception:  # noqa: BLE001
                    pass
            lab.clock.sleep_s(0.5)
    executor.reset()


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _attached(records: list[dict[str, Any]]) -> tuple[int, int]:
    cups = [c for r in records for c in (r.get("cups") or [])]
    return sum(c["state"] == "attached" for c in cups), 4 * len(records)


def run(context: BenchContext) -> list[Figure]:
    cows = int(_env("COWS", 20 if context.quick else 200))
    estops = int(_env("ESTOPS", 5 if context.quick else 20))
    speed = _env("SPEED", DEFAULT_SPEED)
    teats_known_s = _env("TEATS_KNOWN_S", 5.0)
    still_cows = int(_env("STILL_COWS", 5 if context.quick else 50))
    workers = max(1, int(_env("WORKERS", DEFAULT_WORKERS)))
    dump = os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_DUMP")
    limits = MotionLimits.from_mapping(load_toml(load_lab_config().get("motion", {}).get("file", "motion.toml")))
    settings = {"limits": limits.to_mapping(), "clock": "virtual", "workers": workers, "cows": cows,
                "teats_known_s": teats_known_s, "click_sigma_px": CLICK_SIGMA_PX, "seed": context.seed,
                "teats": TEATS, "scene": SCENE, "schedules": list(SCHEDULES),
                "host_load_average_at_start": list(os.getloadavg())}
    _log(f"executor bench: {cows} cows × {'/'.join(SCHEDULES)} + {still_cows} still cows on {workers} worker(s), each its own "
         f"lab on a virtual clock; {estops} E-stops on a {speed:g}× real-time clock over ptys; teats known "
         f"{teats_known_s:g} s after the stall arrives; clicks σ {CLICK_SIGMA_PX:g} px\n"
         f"motion limits (config/motion.toml):\n{limits.describe()}")
    started = time.perf_counter()  # wall time: reported, never decides
    parts = [(context.seed, k, workers, cows, still_cows, teats_known_s) for k in range(workers)]
    if workers == 1:
        results = [_run_worker(*parts[0])]
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(_run_worker, *zip(*parts)))
    records: dict[str, list[dict[str, Any]]] = {"sequential": [], "overlapped": []}
    for schedule in records:
        records[schedule] = sorted((r for part in results for r in part[schedule]), key=lambda r: r["index"])
    still = sorted((r for part in results for r in part["still"]), key=lambda r: r["index"])
    settings["wall_s_cows"] = round(time.perf_counter() - started, 1)  # wall time: reported
    settings["host_load_average_after_cows"] = list(os.getloadavg())
    _log(f"{cows} cows × {'/'.join(SCHEDULES)} + {still_cows} still cows in {settings['wall_s_cows']:.0f} s wall; host load "
         f"average: {settings['host_load_average_at_start']} at the start, "
         f"{settings['host_load_average_after_cows']} after")
    if dump:
        with open(dump, "w") as handle:
            json.dump({"settings": settings, "records": records, "still": still}, handle)
    figures = _cycle_figures(records, settings)
    figures += _attach_figures(records, settings)
    figures += _miss_figures(records)
    attached, total = _attached(still)
    figures.append(Figure(BENCH, "attach_success_no_sway", 100.0 * attached / max(total, 1), "%", total,
                          "cups attached on the first cows of the same herd with their sway switched off "
                          "(device errors + clicks only)", extra=settings))
    for n in range(4):
        errors = [r["errors"][n]["horizontal_mm"] for r in still if r.get("errors")]
        figures.append(Figure(BENCH, f"placement_error_no_sway_teat{n + 1}_mean",
                              float(np.mean(errors)) if errors else float("nan"), "mm", len(errors),
                              f"teat {n + 1}, no sway: horizontal error (mean)",
                              extra={"sigma_mm": float(np.std(errors)) if errors else None}))
    figures += _estop_bench(context, speed, estops, settings)
    return figures


def _run_worker(seed: int, worker: int, workers: int, cows: int, still_cows: int,
                teats_known_s: float) -> dict[str, list[dict[str, Any]]]:
    """One worker's share — cows i with i % workers == worker, both schedules, then its still cows — on
    its own lab and virtual clock. Its outcomes depend only on the seed, the worker count and its index."""
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=seed + 1000 * worker)
    rng = np.random.default_rng([seed, worker])
    out: dict[str, list[dict[str, Any]]] = {"sequential": [], "overlapped": [], "still": []}
    with clock.participate(f"bench-worker-{worker}"):
        lab.connect()
        try:
            limits = MotionLimits.from_mapping(lab.motion_table)
            prepare_lab(lab, limits)
            executor = JobExecutor(lab, limits)
            started = time.perf_counter()  # wall time: progress only
            mine = [i for i in range(cows) if i % workers == worker]
            for n, i in enumerate(mine):
                cow = seed * 100000 + i
                for schedule in SCHEDULES:
                    out[schedule].append({"index": i, **_safe_run_cow(lab, executor, limits, schedule, cow,
                                                                      teats_known_s, rng)})
                if (n + 1) % 10 == 0:
                    _log(f"  worker {worker}: {n + 1}/{len(mine)} cows, "
                         f"{time.perf_counter() - started:.0f} s wall")  # wall time: progress
            # the same routine on cows that stand perfectly still (no sway): what the devices and clicks allow
            herd = lab.world.herd
            lab.world.herd = Herd(herd.seed, stall_origin_robot_mm=herd.stall_origin_robot_mm, sway_scale=0.0)
            for i in (i for i in range(still_cows) if i % workers == worker):
                out["still"].append({"index": i, **_safe_run_cow(lab, executor, limits, "overlapped",
                                                                 seed * 100000 + i, teats_known_s, rng)})
            lab.world.herd = herd
            executor.close()
        finally:
            lab.close()
    return out


def _estop_bench(context: BenchContext, speed: float, estops: int, settings: dict[str, Any]) -> list[Figure]:
    """The E-stop latency on a real-time lab (drivers on ptys): a wall-time figure by nature."""
    if estops <= 0:
        return []
    lab = build_lab(clock=RealTimeClock(speed), seed=context.seed)
    lab.connect()
    try:
        limits = MotionLimits.from_mapping(lab.motion_table)
        prepare_lab(lab, limits)
        executor = JobExecutor(lab, limits)
        try:
            return _estop_figures(lab, executor, limits, estops, {**settings, "estop_clock_speed": speed})
        finally:
            executor.close()
    finally:
        lab.close()


def _cycle_figures(records: dict[str, list[dict[str, Any]]], settings: dict[str, Any]) -> list[Figure]:
    out: list[Figure] = []
    medians = {}
    for schedule, rows in records.items():
        times = [r["cups_on_s"] for r in rows if r.get("state") == "done" and r.get("cups_on_s") is not None]
        planned = [r["planned_cups_on_s"] for r in rows if r.get("state") == "done"]
        medians[schedule] = float(np.median(times)) if times else float("nan")
        target = "<= 10 s" if schedule == "overlapped" else None
        out.append(Figure(BENCH, f"cups_on_{schedule}_median", medians[schedule], "s", len(times),
                          f"teats known → cups released, {schedule}, executed on the twins (median)",
                          target=target, passed=(medians[schedule] <= 10.0) if target else None, extra=settings))
        out.append(Figure(BENCH, f"cups_on_{schedule}_p95", _percentile(times, 95), "s", len(times),
                          f"teats known → cups released, {schedule}, executed (95th percentile)"))
        out.append(Figure(BENCH, f"cups_on_{schedule}_planned_median", _percentile(planned, 50), "s", len(planned),
                          f"the same, as planned (device profiles only; the executed minus this is overhead)"))
        overhead = [r["cups_on_s"] - r["planned_cups_on_s"] for r in rows
                    if r.get("state") == "done" and r.get("cups_on_s") is not None]
        neutral = [r["from_neutral_s"] for r in rows if r.get("state") == "done" and r.get("from_neutral_s")]
        neutral_planned = [r["planned_from_neutral_s"] for r in rows if r.get("state") == "done"]
        out.append(Figure(BENCH, f"approach_to_release_{schedule}_median", _percentile(neutral, 50), "s", len(neutral),
                          f"start of the approach (cups at neutral) → cups released, {schedule}, executed (median; "
                          f"planned {_percentile(neutral_planned, 50):.2f} s): the cups-on time when the teats "
                          "are known only after the retrieval"))
        out.append(Figure(BENCH, f"cups_on_{schedule}_overhead_median", _percentile(overhead, 50), "s", len(overhead),
                          f"executed − planned cups-on time, {schedule} (links, threads, planning × clock speed)"))
        other = [r for r in rows if r.get("state") != "done"]
        if other:
            out.append(Figure(BENCH, f"jobs_not_done_{schedule}", float(len(other)), "jobs", len(rows),
                              f"{schedule} jobs that did not end 'done': "
                              + ", ".join(sorted({r.get("state", "?") for r in other})),
                              extra={"jobs": [{"cow": r.get("cow"), "state": r.get("state"),
                                               "reason": str(r.get("reason") or r.get("reasons"))[:300]}
                                              for r in other]}))
    out.append(Figure(BENCH, "cups_on_ratio_overlapped_to_sequential", medians["overlapped"] / medians["sequential"],
                      "", len(records["overlapped"]), "median overlapped / median sequential cups-on time",
                      extra=settings))
    return out


def _unseen_teats(record: dict[str, Any]) -> list[int]:
    """Teat indices 0..3 outside an image ("right[0] at (...)" in `out_of_view`)."""
    return sorted({int(text.split("[", 1)[1].split("]", 1)[0]) for text in record.get("out_of_view") or []})


def _attach_figures(records: dict[str, list[dict[str, Any]]], settings: dict[str, Any]) -> list[Figure]:
    rows = records["overlapped"] + records["sequential"]
    attached, total = _attached(rows)
    rate = attached / total if total else float("nan")
    clickable = [r for r in rows if _in_view(r)]
    c_attached, c_total = _attached(clickable)
    c_rate = c_attached / c_total if c_total else float("nan")
    ran = [r for r in rows if r.get("state") == "done"]
    r_attached, r_total = _attached(ran)
    hidden = [r for r in rows if not _in_view(r)]
    placed = [(r, n) for r in hidden if r.get("state") == "done" for n in _unseen_teats(r)]
    p_attached = sum(r["cups"][n]["state"] == "attached" for r, n in placed)
    out = [Figure(BENCH, "attach_success", 100.0 * rate, "%", total,
                  "cups attached over ALL cows, both schedules (a job refused counts as four cups not attached; "
                  "a tip outside one image is placed from her stored pattern), 1 px clicks, thesis device errors",
                  target=">= 99 %",
                  passed=rate >= 0.99, extra=settings),
           Figure(BENCH, "attach_success_clickable", 100.0 * c_rate, "%", c_total,
                  "cups attached over the cows with all four tips in both floor cameras' images at the click "
                  "instant, both schedules", target=">= 99 %", passed=c_rate >= 0.99),
           Figure(BENCH, "attach_success_jobs_run", 100.0 * r_attached / r_total if r_total else float("nan"), "%",
                  r_total, "cups attached in the jobs that ran to the end ('done'), both schedules"),
           Figure(BENCH, "cows_out_of_view", float(len(hidden)), "jobs", len(rows),
                  "cows partly out of the floor cameras' view: jobs (both schedules) where a true tip was outside "
                  f"a camera's image at the click instant ({len({r['cow'] for r in hidden})} distinct cows); the "
                  "operator marks those teats not visible there", extra={"jobs": [{"cow": r["cow"], "schedule": r["schedule"],
                                                                 "state": r.get("state"),
                                                                 "outside": r["out_of_view"]} for r in hidden]}),
           Figure(BENCH, "attach_success_pattern_placed", 100.0 * p_attached / len(placed) if placed else float("nan"),
                  "%", len(placed), "cups on teats outside one floor camera's image, marked not visible and placed "
                  "from the cow's stored pattern fitted to the other clicks (core/pattern_fit.py), jobs that ran")]
    for n in range(4):
        errors = [e[n]["horizontal_mm"] for r in rows if r.get("errors") for e in [r["errors"]]]
        dx = [e[n]["dx_mm"] for r in rows if r.get("errors") for e in [r["errors"]]]
        dy = [e[n]["dy_mm"] for r in rows if r.get("errors") for e in [r["errors"]]]
        cups = [c for r in rows for c in (r.get("cups") or []) if c["cup"] == n + 1]
        teat_rate = sum(c["state"] == "attached" for c in cups) / len(cups) if cups else float("nan")
        out.append(Figure(BENCH, f"placement_error_teat{n + 1}_mean", float(np.mean(errors)) if errors else float("nan"),
                          "mm", len(errors), f"teat {n + 1}: horizontal cup-to-tip error at the top of the stroke "
                          "(mean; Table 5.5: means up to 3.4 mm)",
                          extra={"sigma_mm": float(np.std(errors)) if errors else None,
                                 "dx_mean_mm": float(np.mean(dx)) if dx else None,
                                 "dy_mean_mm": float(np.mean(dy)) if dy else None,
                                 "dx_sigma_mm": float(np.std(dx)) if dx else None,
                                 "dy_sigma_mm": float(np.std(dy)) if dy else None,
                                 "p95_mm": _percentile(errors, 95), "attach_rate": teat_rate}))
        out.append(Figure(BENCH, f"placement_error_teat{n + 1}_sigma", float(np.std(errors)) if errors else float("nan"),
                          "mm", len(errors), f"teat {n + 1}: σ of the horizontal error (Table 5.5: σ 0.7–1.2 mm)"))
        out.append(Figure(BENCH, f"attach_rate_teat{n + 1}", 100.0 * teat_rate, "%", len(cups),
                          f"teat {n + 1}: cups attached"))
    pooled = [e[n]["horizontal_mm"] for r in rows if r.get("errors") for e in [r["errors"]] for n in range(4)]
    out.append(Figure(BENCH, "placement_error_horizontal_p95", _percentile(pooled, 95), "mm", len(pooled),
                      "horizontal cup-to-tip error at the top of the stroke, every cup of the jobs that reached it "
                      "(95th percentile; issue 15)", target="<= 2.5 mm",
                      passed=bool(pooled) and _percentile(pooled, 95) <= 2.5,
                      extra={"median_mm": _percentile(pooled, 50), "p99_mm": _percentile(pooled, 99)}))
    # what decides a capture: the horizontal miss where the opening rises through the tip's height,
    # and the worst distance during the insertion after it (drivers/sim/cup_physics.py `capture`)
    miss = [e.get("capture_miss_mm") for r in rows for e in (r.get("errors") or []) if e.get("capture_miss_mm") is not None]
    after = [e.get("capture_max_after_mm") for r in rows for e in (r.get("errors") or [])
             if e.get("capture_max_after_mm") is not None]
    out.append(Figure(BENCH, "capture_miss_mean", float(np.mean(miss)) if miss else float("nan"), "mm", len(miss),
                      "horizontal cup-to-tip distance where the opening rises through the tip height (mean; "
                      "capture radius 5 mm)", extra={"sigma_mm": float(np.std(miss)) if miss else None,
                                                     "p95_mm": _percentile(miss, 95), "p99_mm": _percentile(miss, 99),
                                                     "over_5_mm": int(sum(m > 5.0 for m in miss))}))
    out.append(Figure(BENCH, "capture_max_after_p95", _percentile(after, 95), "mm", len(after),
                      "largest cup-to-tip distance from the crossing to the 20 mm insertion (95th percentile)",
                      extra={"over_5_mm": int(sum(m > 5.0 for m in after))}))
    out += _reattach_figures(ran)
    out += _tracker_figures(rows)
    follows = [r["arm_follow"] for r in rows if r.get("arm_follow")]
    if follows:
        per_s = [sum(f["updates"].values()) / max(f["span_s"], 1e-9) for f in follows]
        link = [v for f in follows for v in f["link_ms"].values()]
        out.append(Figure(BENCH, "arm_follow_updates_per_s_median", float(np.median(per_s)), "1/s", len(per_s),
                          "arm-following commands per clock second, all five drives (median over jobs)",
                          extra={"servo_link_ms_median": float(np.median(link)) if link else None,
                                 "lead_ms_median": float(np.median([f["lead_ms_mean"] for f in follows
                                                                    if f.get("lead_ms_mean") is not None] or [np.nan]))}))
    reasons = [r.get("reason") or "" for r in rows if r.get("state") == "aborted"]
    if reasons:
        out.append(Figure(BENCH, "aborted_jobs", float(len(reasons)), "jobs", len(rows),
                          "jobs aborted (both schedules): " + "; ".join(sorted(set(x[:60] for x in reasons)))[:300]))
    return out


def _reattach_figures(ran: list[dict[str, Any]]) -> list[Figure]:
    """What the retries of missed cups did (server/executor/reattach.py), in the jobs that ran:
    the success the first rise alone would have had, the jobs that made a retry, the cups the
    retries put on, and the cups-on time of those jobs."""
    first_missed = sum(len((r.get("reattach") or {}).get("first_missed_cups") or []) for r in ran)
    retried = [r for r in ran if (r.get("reattach") or {}).get("attempts")]
    recovered = sum(sum(1 for n in r["reattach"]["first_missed_cups"] if r["cups"][n - 1]["state"] == "attached")
                    for r in retried)
    # the price of a retry: the cups that had gone on are pulled off with it and must go on again
    lost = sum(sum(1 for c in r["cups"] if c["cup"] not in r["reattach"]["first_missed_cups"]
                   and c["state"] != "attached") for r in retried)
    total = 4 * len(ran)
    times = [r["cups_on_s"] for r in retried if r.get("cups_on_s") is not None]
    attempts = [len(r["reattach"]["attempts"]) for r in retried]
    # a job without a retry record either had all four in at the first top or ran no retry at all
    # (reattach_attempts = 0, no sensor, rotary): then its final misses were first-rise misses too
    unretried_misses = sum(sum(c["state"] != "attached" for c in r["cups"]) for r in ran if not r.get("reattach"))
    first_rate = (total - first_missed - unretried_misses) / total if total else float("nan")
    return [Figure(BENCH, "attach_success_first_rise", 100.0 * first_rate, "%", total,
                   "cups whose sensor showed a teat inside at the top of the FIRST rise, jobs that ran (what the "
                   "routine would attach without retries)"),
            Figure(BENCH, "reattach_jobs", float(len(retried)), "jobs", len(ran),
                   "jobs that lowered the cups and rose again for a missed cup (server/executor/reattach.py)",
                   extra={"attempts": attempts, "cups_first_missed": first_missed,
                          "cups_on_s_median_of_these": float(np.median(times)) if times else None}),
            Figure(BENCH, "reattach_cups_recovered", float(recovered), "cups", first_missed,
                   "cups missed at the first top that a retry put on"),
            Figure(BENCH, "reattach_cups_lost", float(lost), "cups", 4 * len(retried) - first_missed,
                   "cups that had gone on at the first top, pulled off by a retry for another cup and not on "
                   "again at the end")]


# Why a cup did not attach (`_miss_causes`): thresholds of the classification, not of the routine.
def _estop_figures(lab: Any, executor: JobExecutor, limits: MotionLimits, count: int,
                   settings: dict[str, Any]) -> list[Figure]:
    latencies = []
    for i in range(count):
        lab.world.use_rig()
        return_cups_to_stand(lab)
        job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot(), schedule="overlapped")
        executor.wait_for_state(job_id, "approaching", 60.0)
        lab.clock.sleep_s(0.002 * (i % 10) * lab.clock.speed)  # spread the request over the move
        report = executor.estop("bench")
        executor.wait(job_id, 30.0)
        if report["latency_ms"] is not None and not report["errors"]:
            latencies.append(report["latency_ms"])
        executor.reset()
        prepare_lab(lab, limits)
    median, p99 = _percentile(latencies, 50), _percentile(latencies, 99)
    return [
        Figure(BENCH, "estop_latency_median", median, "ms", len(latencies),
               "E-stop request → last of the six stop commands written (median), during the approach"),
        Figure(BENCH, "estop_latency_max", float(max(latencies)) if latencies else float("nan"), "ms", len(latencies),
               "E-stop request → last stop command written (worst)", target="< 50 ms",
               passed=bool(latencies) and max(latencies) < 50.0, extra=settings),
    ]


BENCHMARKS = [Benchmark("executor", "mothership routine executed on the twins: cups-on time (sequential vs "
                                    "overlapped), attach success, placement error per teat, E-stop latency",
                        run)]
