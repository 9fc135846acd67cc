"""Benchmark: cup application on a moving rotary platform, EXECUTED on the twins (issue 5, Rotary).

Everything runs through the real drivers to their wire-level twins (`build_lab()`) on a virtual clock
(drivers/virtual_clock.py: the drivers' bytes go in-process, with their wire time at the baud rate;
planning takes the modelled `[latency] planning_s`), so the figures are the same on a quiet or a busy
host and the bench runs as fast as the CPU allows, with the default motion limits of config/motion.toml and
`rotary.follow_stall = true` (printed, and in each figure's `extra`). By default the robot
controller tracks the platform from its encoder (`rotary.conveyor_tracking`, TRACK ON:
core/planning/conveyor.py, server/executor/conveyor.py) — the only way the executor runs a rotary
job (the older chain of rest-to-rest MOVEL segments is retired from the executor; its planned
figures are still in the cycle bench).

What a rotary installation does, per stall (`run_rotary_cow`):
- the carousel turns continuously (drivers.sim.herd.Carousel: the stall comes in from upstream,
  passes its origin — config/world.toml [world.cow] stall_origin_mm — and goes on downstream);
  the stall moves `ROTARY_SPEED_MM_S` (0.1 m/s) on a platform of `ROTARY_RADIUS_MM`;
- the job starts (the robot fetches the cups from the stand) while the stall is still far
  upstream, out of the floor cameras' view: `lead_s` before it enters the view (by default the
  retrieval's planned time from where the robot is, + LEAD_MARGIN_S — as a rotary's scheduler
  would start it: the first cow's retrieval starts from home, ≈ 10 s; the next ones from the park
  pose below the stand, ≈ 5.8 s);
- the operator clicks the teats on the images as soon as the stall is in the cameras' view
  (every tip in both images, 40 px from the border) — the stall then being where it is,
  upstream of its origin — true pixels + N(0, 1 px) → `server.estimation.estimate_selection`;
- the teat watch is the console's live tracker from those clicks on the floor cameras' frames
  rendered on the virtual clock (server/tracking_on_demand.py, as in the executor bench), its filter
  in the platform's frame from the encoder (`RotaryPlatform.carry`: core/vision/tip_tracking.py);
  `MOTHERSHIP_BENCH_EXECUTOR_WATCH=truth` puts back the old stand-in (truth carried by the encoder);
- the executor gets the clicked tips and the platform's prediction
  (core.tracking.platform.StallPrediction: the turning frame of RotaryPlatform with the
  installation's ω and centre, the tips carried from the instant they were clicked; the cow's
  own sway is not predicted) carrying the cow's record — her hock width (Table 2.1) — when
  `own_hock` is on, else the worst-case band; it plans the static routine in the platform's
  frame for the instant the controller starts tracking (waiting while the stall is out of reach,
  the carried path inside the workspace), starts tracking, and runs it with the arms following
  the tracked teats; TRACK OFF behind the cow, then park.
Figures per band ("own hock" and "worst case"): attach success (cups on ÷ cups tried), cows
served (all four cups on), cups-on time (teats clicked → cups released) and the robot's cycle
(job start → job end), jobs refused by the planner with their first reason.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from core.planning.limits import MotionLimits
from core.planning.mothership import plan_retrieval
from core.tracking.platform import RotaryPlatform, StallPrediction
from drivers.lab import build_lab
from drivers.virtual_clock import VirtualClock
from drivers.sim.herd import Carousel, Herd
from server.bench.registry import BenchContext, Benchmark, Figure
from server.estimation import estimate_selection
from server.bench.bench_executor import CAMERA_PERIOD_S, TRACKER_LATENCY_S, WATCH, WATCHED_PHASES
from server.executor import JobExecutor, NoValidPlanError, prepare_lab, return_cups_to_stand
from server.tracking_on_demand import OnDemandTracking

BENCH = "rotary"
CLICK_SIGMA_PX = 1.0
ROTARY_SPEED_MM_S = 100.0   # "a typical speed (about 0.1 m/s at the stall)", issue 5
ROTARY_RADIUS_MM = 8000.0
VIEW_MARGIN_PX = 10.0       # a tip this close to the image border is not clicked yet
CLICK_WAIT_S = 3.0          # the operator waits at most this long for every tip to be in both images
LEAD_MARGIN_S = 1.0         # the job starts the retrieval's planned time + this before the stall enters the view


def _env(name: str, default: float) -> float:
    value = os.environ.get(f"MOTHERSHIP_BENCH_ROTARY_{name}")
    return float(value) if value else default


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _wait_clock(clock: Any, t_s: float) -> None:
    clock.sleep_until(t_s)


def in_view(world: Any, t_s: float, margin_px: float = VIEW_MARGIN_PX) -> bool:
    """All four tips inside both floor images (margin_px from the border) at clock time t_s."""
    pixels = world.true_pixels(t_s)
    for side in ("left", "right"):
        model = world.camera_model(side)
        p = pixels[side]
        if not np.all(np.isfinite(p)):
            return False
        if np.any(p < margin_px) or np.any(p[:, 0] > model.width_px - margin_px) or \
                np.any(p[:, 1] > model.height_px - margin_px):
            return False
    return True


def view_entry_upstream_mm(world: Any, carousel: Carousel, cow: int, *, step_mm: float = 5.0,
                           far_mm: float = 2000.0) -> float:
    """How far upstream of its origin this cow's stall is when all her tips enter the cameras' view
    (scanning downstream from `far_mm`); raises if she is never in view."""
    herd = world.herd
    probe_world_cow = herd.cow(cow)
    for upstream in np.arange(far_mm, -far_mm, -step_mm):
        probe_world_cow.carousel = carousel.arriving(float(upstream), 0.0)
        world.cow = probe_world_cow
        if in_view(world, 0.0):
            return float(upstream)
    raise ValueError(f"cow {cow}: her teats are never all in the floor cameras' view on this carousel")


def clicked_tips(lab: Any, limits: MotionLimits, rng: np.random.Generator, t_s: float,
                 sigma_px: float = CLICK_SIGMA_PX) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """The operator's clicks on the images taken at clock time t_s → ((4, 3) tips, robot frame, their
    covariances (4, 3, 3), None), or (None, None, the estimation's reason) when they cannot be triangulated."""
    pixels = lab.world.true_pixels(t_s)
    left = pixels["left"] + rng.normal(0.0, sigma_px, (4, 2))
    right = pixels["right"] + rng.normal(0.0, sigma_px, (4, 2))
    try:
        result = estimate_selection(lab.rig, lab.effector, left, right, method="optimal", sigma_px=max(sigma_px, 0.1),
                                    clearance_mm=limits.clearance_mm)
    except ValueError as error:
        return None, None, str(error)
    covariances = np.array([t.covariance_robot_mm2 for t in result.teats], float)
    return np.asarray(result.tips_robot_mm, float), covariances, None


def platform_teat_watch(world: Any, clock: Any, platform: RotaryPlatform, *, sigma_mm: float = 0.5,
                        latency_s: float = 0.08, seed: int = 0) -> Any:
    """The teat watch of a rotary installation: the tips as the cameras saw them `latency_s` ago
    (world truth + N(0, sigma_mm)), carried to now by the platform's own rotation since then (the
    platform encoder's angle; core.tracking.platform.RotaryPlatform.carry). Without it a reading
    80 ms old is 8 mm behind a stall moving 0.1 m/s — most of the executor's 10 mm teat-movement
    abort. The cow's own sway in the stall still lags by `latency_s` (≈ 0.6 mm at 8 mm/s), so the
    watch says `latency_s = 0` (its readings are of now for the platform's motion)."""
    rng = np.random.default_rng(seed)

    def watch() -> np.ndarray:
        now = clock.now_s()
        seen = world.true_tips_robot(now - latency_s) + rng.normal(0.0, sigma_mm, size=(4, 3))
        return platform.carry(seen, now - latency_s, now)

    watch.latency_s = 0.0  # type: ignore[attr-defined]
    watch.camera_latency_s = float(latency_s)  # type: ignore[attr-defined]
    watch.relative_only = True  # type: ignore[attr-defined]  # its absolute value is the truth: motion only
    return watch


def run_rotary_cow(lab: Any, executor: JobExecutor, limits: MotionLimits, cow: int, rng: np.random.Generator, *,
                   speed_mm_s: float = ROTARY_SPEED_MM_S, radius_mm: float = ROTARY_RADIUS_MM,
                   own_hock: bool = True, lead_s: float | None = None, teats_known_s: float = 5.0,
                   sigma_px: float = CLICK_SIGMA_PX, timeout_s: float = 240.0, recover: bool = True) -> dict[str, Any]:
    """One stall on the turning carousel, executed; returns the job's record (state, cups, times, band).
    recover: after a job that latched the executor (E-stop, fault), reset it and prepare the lab again."""
    world, clock = lab.world, lab.clock
    omega = speed_mm_s / radius_mm
    base = Carousel(radius_mm, omega)
    herd = world.herd
    world.herd = Herd(herd.seed, stall_origin_robot_mm=herd.stall_origin_robot_mm, carousel=base,
                      movement_rate_per_min=herd.movement_rate_per_min, sway_scale=herd.sway_scale)
    try:
        view_mm = view_entry_upstream_mm(world, base, cow)
    except ValueError as error:  # a tall or low udder outside the floor cameras' view: nobody can click it
        world.herd = herd
        return {"cow": cow, "state": "not_seen", "reasons": [str(error)], "cups": [], "own_hock": own_hock}
    start = clock.now_s()
    if lead_s is None:
        lead_s = plan_retrieval(lab.effector, limits, start=executor.device_state()).duration_s + LEAD_MARGIN_S
    # the stall enters the view max(lead_s, teats_known_s) after the job starts
    visible_at = start + max(lead_s, teats_known_s)
    carousel = base.arriving(view_mm, visible_at)
    world.herd = Herd(herd.seed, stall_origin_robot_mm=herd.stall_origin_robot_mm, carousel=carousel,
                      movement_rate_per_min=herd.movement_rate_per_min, sway_scale=herd.sway_scale)
    the_cow = world.new_cow(cow)
    return_cups_to_stand(lab)
    record: dict[str, Any] = {"cow": cow, "hock_width_mm": the_cow.hock_width_mm, "own_hock": own_hock,
                              "view_entry_upstream_mm": view_mm, "start_s": start, "lead_s": round(float(lead_s), 3)}
    centre = world.herd.stall_origin_robot_mm + np.array([radius_mm, 0.0, 0.0])
    platform = RotaryPlatform(omega, centre, reference_time_s=carousel.reference_time_s)
    plans: list[Any] = []
    chained = executor.on_plan

    def on_plan(plan: Any, kind: str) -> None:
        plans.append((plan, kind))
        if chained is not None:
            chained(plan, kind)

    executor.on_plan = on_plan
    try:
        if WATCH == "vision":  # the console's live tracker on rendered frames, in the platform's frame
            tracking = OnDemandTracking(lab.stereo, lambda: lab.rig, clock, period_s=CAMERA_PERIOD_S,
                                        latency_s=TRACKER_LATENCY_S, carry=platform.carry,
                                        wanted=lambda: executor.state()["job_state"] in WATCHED_PHASES)
            watch = tracking.watch
        else:  # MOTHERSHIP_BENCH_EXECUTOR_WATCH=truth: world truth carried by the encoder (the old bench)
            tracking, watch = None, platform_teat_watch(world, clock, platform, seed=cow)
        job_id = executor.start_job(schedule="overlapped", teat_watch=watch)
        _wait_clock(clock, visible_at)
        # The view was found with the sway of another instant: a tip at the image's edge may sway out
        # again. The operator clicks once all four are in both images (within CLICK_WAIT_S).
        while not in_view(lab.world, clock.now_s()) and clock.now_s() < visible_at + CLICK_WAIT_S:
            clock.sleep_s(0.005)
        t_click = clock.now_s()  # the images the operator clicks on are the ones of this instant
        record["clicked_upstream_mm"] = round(float(-carousel.angle_rad(t_click) * radius_mm), 1)
        tips, covariances, why = clicked_tips(lab, limits, rng, t_click, sigma_px)
        try:
            if tips is None:
                raise NoValidPlanError([f"the clicked pixels could not be triangulated: {why}"])
            if tracking is not None:
                tracking.follow(tips, covariances, t_click, cow=str(cow))
            predict = StallPrediction(platform, tips, t_click, the_cow.hock_width_mm if own_hock else None)
            executor.provide_teats(job_id, tips, predict_tips_at=predict)
        except NoValidPlanError as error:
            executor.abort(job_id, "no valid plan")
            job = executor.wait(job_id, 120.0)
            record.update(state="refused", reasons=list(error.reasons), cups=job["cups"],
                          cycle_s=(job["ended_s"] or clock.now_s()) - job["created_s"])
            return record
        job = executor.wait(job_id, timeout_s)
    finally:
        executor.on_plan = chained
    planned = job["planned"]
    applied = [plan for plan, kind in plans if kind == "application"]
    if applied:  # the plan that ran: its band, and how late each step started and ended against it
        plan = applied[-1]
        record["band"] = plan.info.get("band")
        record["application_t0_s"] = plan.t0_s
        by_name = {step.name: step for step in plan.steps}
        record["start_late_s"], record["end_late_s"] = {}, {}
        for row in job["steps"]:
            step = by_name.get(row["name"])
            if step is None or row.get("started_s") is None or float(row["started_s"]) < plan.t0_s - 1e-6:
                continue
            record["start_late_s"][step.name] = round(float(row["started_s"]) - step.start_s, 3)
            if row.get("ended_s") is not None:
                record["end_late_s"][step.name] = round(float(row["ended_s"]) - step.end_s, 3)
        # if everything had run as this plan says: the robot free (behind the cow, tracking off) at its end
        record["planned_cycle_s"] = round(float(plan.end_s) - job["created_s"], 3)
        conveyor = plan.info.get("conveyor")
        if conveyor is not None:
            record["conveyor"] = {k: planned.get(k) for k in ("conveyor_t_on_s", "conveyor_t_on_late_s",
                                                              "conveyor_replan_wall_s", "arm_follow_updates")}
            record["conveyor"]["y_range_mm"] = plan.info.get("conveyor_y_range_mm")
            record["conveyor"]["wait_s"] = plan.info.get("conveyor_wait_s")
    record.update(state=job["state"], reason=job["reason"], cups=job["cups"], cups_on_s=job["cups_on_time_s"],
                  cycle_s=(job["ended_s"] or clock.now_s()) - job["created_s"], errors=job["placement_error_mm"],
                  planning_wall_s=planned.get("planning_wall_s"))
    record["job_id"] = job_id
    if recover and job["state"] != "done" and executor.state()["latched_by"]:
        executor.reset()
        prepare_lab(lab, limits)
    return record


def safe_run_rotary_cow(lab: Any, executor: JobExecutor, limits: MotionLimits, cow: int, rng: np.random.Generator,
                        **kw: Any) -> dict[str, Any]:
    try:
        return run_rotary_cow(lab, executor, limits, cow, rng, **kw)
    except Exception as error:  # noqa: BLE001 - a link that died mid-job: count it (no cup attached), recover, go on
        _log(f"  rotary cow {cow}: {type(error).__name__}: {str(error)[:200]}")
        try:
            if not executor.state()["latched_by"]:
                executor.estop("bench recovery")
            executor.reset()
            prepare_lab(lab, limits)
        except Exception as again:  # noqa: BLE001
            _log(f"  recovery: {type(again).__name__}: {str(again)[:160]}")
        return {"cow": cow, "state": "error", "reason": f"{type(error).__name__}: {error}", "cups": []}


def attached_count(record: dict[str, Any]) -> int:
    return sum(c.get("state") == "attached" for c in (record.get("cups") or []))


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _figures(kind: str, all_rows: list[dict[str, Any]], extra: dict[str, Any], what_band: str) -> list[Figure]:
    # A cow whose teats never all enter the floor cameras' view cannot be clicked: not tried (counted apart).
    rows = [r for r in all_rows if r["state"] != "not_seen"]
    not_seen = len(all_rows) - len(rows)
    attached = sum(attached_count(r) for r in rows)
    total = 4 * len(rows)
    rate = attached / total if total else float("nan")
    served = sum(attached_count(r) == 4 for r in rows)
    states = [r["state"] for r in rows]
    cups_on = [float(r["cups_on_s"]) for r in rows if r.get("cups_on_s") is not None and r["state"] == "done"]
    cycles = [float(r["cycle_s"]) for r in rows if r.get("cycle_s") is not None and r["state"] == "done"]
    robot_s = sum(float(r["cycle_s"]) for r in rows if r.get("cycle_s") is not None)
    refusals = [f"cow {r['cow']}: {(r.get('reasons') or [r.get('reason')])[0]}" for r in rows if r["state"] != "done"]
    ex = {**extra, "states": states, "not_done": refusals[:10],
          "hock_widths_mm": [r.get("hock_width_mm") for r in rows],
          "clicked_upstream_mm": [r.get("clicked_upstream_mm") for r in rows],
          "bands": sorted({str(r.get("band")) for r in rows if r.get("band")})[:3]}
    speed = extra["stall_speed_mm_s"]
    return [
        Figure(BENCH, f"{kind}_attach_success", 100.0 * rate, "%", total,
               f"cups attached of the cups tried, stall {speed:g} mm/s, executed on the twins ({what_band}; "
               f"{states.count('refused')} of {len(rows)} cows refused; {not_seen} more never all in the floor "
               "cameras' view, not tried)",
               target=">= 99 %", passed=bool(rate >= 0.99), extra=ex),
        Figure(BENCH, f"{kind}_cows_served", float(served), "cows", len(rows),
               f"cows with all four cups on ({what_band})"),
        Figure(BENCH, f"{kind}_cows_not_seen", float(not_seen), "cows", len(all_rows),
               "cows whose four tips never were all in both floor images (an operator cannot click them)"),
        Figure(BENCH, f"{kind}_cups_on_median", float(np.median(cups_on)) if cups_on else float("nan"), "s",
               len(cups_on), f"teats clicked → cups released, executed (median; {what_band})",
               target="<= 10 s", passed=bool(cups_on and np.median(cups_on) <= 10.0)),
        Figure(BENCH, f"{kind}_cups_on_p95", _pct(cups_on, 95), "s", len(cups_on), "the same, 95th percentile"),
        Figure(BENCH, f"{kind}_cycle_median", float(np.median(cycles)) if cycles else float("nan"), "s", len(cycles),
               f"robot time per cow, job start (cups fetched) → job end, executed (median; {what_band})"),
        Figure(BENCH, f"{kind}_cycle_p95", _pct(cycles, 95), "s", len(cycles), "the same, 95th percentile"),
        Figure(BENCH, f"{kind}_cows_per_hour", 3600.0 * served / robot_s if robot_s > 0 else float("nan"), "cows/h",
               len(rows), f"cows served with all four cups per hour of one robot's time (every tried cow's cycle "
                          f"counted, a failed one too; {what_band}); the platform's stall pitch caps it beside this"),
    ]


def run(context: BenchContext) -> list[Figure]:
    cows = int(_env("COWS", 6 if context.quick else 20))
    worst_cows = int(_env("WORST_COWS", 3 if context.quick else 6))
    stall_speed = _env("STALL_SPEED_MM_S", ROTARY_SPEED_MM_S)
    worst_speed = _env("WORST_STALL_SPEED_MM_S", 60.0)
    slow_speed = _env("SLOW_STALL_SPEED_MM_S", 50.0)
    slow_cows = int(_env("SLOW_COWS", 2 if context.quick else 6))
    rng = np.random.default_rng([context.seed, 91])
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=context.seed)
    figures: list[Figure] = []
    with clock.participate("bench"):
        lab.connect()
        figures = _run_cows(context, lab, rng, cows, worst_cows, stall_speed, worst_speed, slow_speed, slow_cows)
    return figures


def _run_cows(context: BenchContext, lab: Any, rng: np.random.Generator, cows: int, worst_cows: int,
              stall_speed: float, worst_speed: float, slow_speed: float, slow_cows: int) -> list[Figure]:
    figures: list[Figure] = []
    try:
        limits = replace(MotionLimits.from_mapping(lab.motion_table), rotary_follow_stall=True)
        ws = lab.robot.workspace
        extra = {"limits": limits.to_mapping(), "clock": "virtual", "stall_speed_mm_s": stall_speed,
                 "platform_radius_mm": ROTARY_RADIUS_MM, "click_sigma_px": CLICK_SIGMA_PX, "seed": context.seed,
                 "workspace_y_mm": [ws.y_min_mm, ws.y_max_mm],
                 "lead_s": f"the retrieval's planned time from where the robot is + {LEAD_MARGIN_S:g} s",
                 "host_load_average_at_start": list(os.getloadavg())}
        _log(f"rotary bench: {cows} cows (own hock width) at {stall_speed:g} mm/s + {worst_cows} worst-case-band "
             f"cows at {stall_speed:g} and {worst_speed:g} mm/s; platform radius {ROTARY_RADIUS_MM:g} mm; clock "
             f"virtual; clicks σ {CLICK_SIGMA_PX:g} px when the stall enters the floor cameras' view; "
             f"workspace y {ws.y_min_mm:g}..{ws.y_max_mm:g} mm\nmotion limits (config/motion.toml, "
             f"rotary.follow_stall = true):\n{limits.describe()}")
        prepare_lab(lab, limits)
        executor = JobExecutor(lab, limits)
        try:
            runs = [("own_hock", True, stall_speed, cows, "the cow's own hock width"),
                    ("worst_band", False, stall_speed, worst_cows, "worst-case ±57.5 mm band"),
                    ("worst_band_slow", False, worst_speed, worst_cows,
                     f"worst-case ±57.5 mm band at {worst_speed:g} mm/s"),
                    ("own_hock_slow", True, slow_speed, slow_cows, f"the cow's own hock width at {slow_speed:g} mm/s")]
            for kind, own, speed, n, what in runs:
                if n <= 0:
                    continue
                started = time.perf_counter()  # wall time: reported beside the figures
                rows = []
                for i in range(n):
                    cow = context.seed * 100000 + 50000 + i
                    row = safe_run_rotary_cow(lab, executor, limits, cow, rng, own_hock=own, speed_mm_s=speed)
                    rows.append(row)
                    _log(f"  {kind} cow {cow}: {row['state']}, {attached_count(row)} cups, hock "
                         f"{row.get('hock_width_mm') or float('nan'):.0f} mm, clicked "
                         f"{row.get('clicked_upstream_mm')} mm upstream, cups-on "
                         f"{row.get('cups_on_s') or float('nan'):.2f} s, cycle {row.get('cycle_s') or float('nan'):.1f} s"
                         + (f" — {(row.get('reasons') or [row.get('reason')])[0]}" if row["state"] != "done" else ""))
                figures += _figures(kind, rows, {**extra, "stall_speed_mm_s": speed,
                                                 "wall_s": round(time.perf_counter() - started, 1)}, what)  # wall time: report
        finally:
            executor.close()
        extra["host_load_average_at_end"] = list(os.getloadavg())
        _log(f"host load average: {extra['host_load_average_at_start']} at the start, "
             f"{extra['host_load_average_at_end']} at the end")
    finally:
        lab.close()
    return figures


BENCHMARKS = [Benchmark(BENCH, "rotary platform (0.1 m/s at the stall) executed on the twins: attach success, "
                               "cows served, cups-on and cycle time, own hock width and worst-case band", run)]
