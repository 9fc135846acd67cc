"""Benchmark: the mothership routine EXECUTED on the twins (issue 5) — cups-on time, attach success,
placement error per teat and E-stop latency (the rotary platform: server/bench/bench_rotary.py).

Everything runs through the real drivers on ptys to their wire-level twins (`build_lab()`), on an
accelerated clock (RealTimeClock, default 4× — `MOTHERSHIP_BENCH_EXECUTOR_SPEED`; see DEFAULT_SPEED for
why not 10×), with the
default motion limits of config/motion.toml (printed to stderr and kept in each figure's `extra`).

Per simulated cow (world.new_cow(seed), cow mode: the herd's udders, sway, stall on the deck):
- the job starts when the stall arrives (retrieval begins); the teats become known
  `MOTHERSHIP_BENCH_EXECUTOR_TEATS_KNOWN_S` = 5 s later (an operator clicking eight points, or
  detection) — for the sequential schedule (thesis Fig. 2.10: nothing moves before the teats are
  known) they are given at the start, which changes nothing in its figure;
- "operator-like" clicks: the world's true pixels of the four tips in both images at that instant
  plus N(0, 1 px) per coordinate → `server.estimation.estimate_selection` (triangulation with the
  software's calibration, robot frame, placement) → `provide_teats`;
- the devices carry the thesis's error models (robot Table 5.4, linear Table 5.1, revolute
  Tables 5.2/5.3 — drivers/sim); a teat watch (world truth 80 ms late + 0.5 mm noise, 20 Hz) stands
  in for the camera tracker: the executor counts the udder's motion from the click instant with it
  (relative to the clicks, so it never corrects the click's own error) and the arms follow that
  motion from the end of the approach to the top of the rise (server/executor/following.py);
- after each job whose cups left their pads the robot parks below the stand ([park]), so from the
  second cow on a retrieval starts with the rise into contact;
- figures: cups-on time ("teats known" → end of the release step) median and p95 for both
  schedules and the ratio of the medians; the same figure as planned (the profiles' durations)
  so the executor's own overhead is visible; attach success over all cups of both schedules;
  the horizontal placement error per teat at the top of the stroke (true joints vs true tips).

E-stop latency: jobs E-stopped during the approach (robot, linear axes and servos busy), from the
request to the last of the six stop commands written (executor.estop's StopReport).

Rotary: moved to server/bench/bench_rotary.py (`mothership bench --only rotary`).

NOTE on the accelerated clock: every wall-clock millisecond the drivers and the executor spend
between steps (serial round trips, thread wake-ups, planning) counts `speed` times in simulated
time, and the host's load adds to it, so the executed times are an upper bound of what the same
code would do at 1×; the planned figures are the devices' own time.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

import numpy as np

from core.planning.limits import MotionLimits
from drivers.lab import build_lab
from drivers.sim.clock import RealTimeClock
from drivers.sim.herd import Herd
from server.bench.registry import BenchContext, Benchmark, Figure
from server.estimation import estimate_selection
from server.executor import JobExecutor, NoValidPlanError, prepare_lab, return_cups_to_stand, sim_teat_watch

BENCH = "executor"
# 4× (it was 10×): at 10× on the shared 2-core host a servo command (three EPOS object writes, a dozen
# pty handshakes with its twin) took 20–90 ms of wall time, i.e. 0.2–0.9 s of clock time, so the arm
# following re-aimed each drive only 1–2 times per clock second and the cups were dragged off the
# swaying teats during the insertion (77 % attached in a 6-cow run); at 4× the same command is
# ~0.1 s of clock time (still several times a real RS-232 link's ~10 ms). Every millisecond of wall
# time counts `speed` times in the executed figures, so a slower clock also shrinks the executor's
# overhead towards what 1× would show — the planned figures, printed beside, do not change.
DEFAULT_SPEED = 4.0
CLICK_SIGMA_PX = 1.0


def _env(name: str, default: float) -> float:
    value = os.environ.get(f"MOTHERSHIP_BENCH_EXECUTOR_{name}")
    return float(value) if value else default


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _wait_clock(lab: Any, t_s: float) -> None:
    while lab.clock.now_s() < t_s:
        time.sleep(0.001)


def _clicked_tips(lab: Any, limits: MotionLimits, rng: np.random.Generator,
                  at_s: float | None = None) -> np.ndarray | None:
    pixels = lab.world.true_pixels(lab.clock.now_s() if at_s is None else at_s)
    left = pixels["left"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
    right = pixels["right"] + rng.normal(0.0, CLICK_SIGMA_PX, (4, 2))
    try:
        result = estimate_selection(lab.rig, lab.effector, left, right, method="optimal", sigma_px=CLICK_SIGMA_PX,
                                    clearance_mm=limits.clearance_mm)
    except ValueError:
        return None
    return np.asarray(result.tips_robot_mm, float)


def _run_cow(lab: Any, executor: JobExecutor, limits: MotionLimits, schedule: str, cow: int, teats_known_s: float,
             rng: np.random.Generator) -> dict[str, Any]:
    world = lab.world
    start = lab.clock.now_s()
    known_at = start + (teats_known_s if schedule == "overlapped" else 0.0)
    world.new_cow(cow)
    return_cups_to_stand(lab)
    watch = sim_teat_watch(world, lab.clock, sigma_mm=0.5, seed=cow)
    job_id = executor.start_job(schedule=schedule, teat_watch=watch)
    _wait_clock(lab, known_at)
    seen_at = lab.clock.now_s()  # the images the operator clicks in
    tips = _clicked_tips(lab, limits, rng, seen_at)
    record: dict[str, Any] = {"cow": cow, "schedule": schedule, "job_id": job_id}
    try:
        if tips is None:
            raise NoValidPlanError(["the clicked pixels could not be triangulated"])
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
                  last_look_shift_mm=planned.get("last_look_shift_mm"), arm_follow=planned.get("arm_follow"),
                  tracked_shift_mm=planned.get("tracked_shift_mm"), park=planned.get("park"),
                  retrieval_steps=[s["name"] for s in job["steps"] if s["phase"] == "retrieving"])
    if job["state"] != "done" and executor.state()["latched_by"]:
        _recover(lab, executor, limits)
    return record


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
            time.sleep(0.5)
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
    dump = os.environ.get("MOTHERSHIP_BENCH_EXECUTOR_DUMP")
    rng = np.random.default_rng(context.seed)

    lab = build_lab(clock=RealTimeClock(speed), seed=context.seed)
    lab.connect()
    figures: list[Figure] = []
    try:
        limits = MotionLimits.from_mapping(lab.motion_table)
        settings = {"limits": limits.to_mapping(), "clock_speed": speed, "cows": cows, "teats_known_s": teats_known_s,
                    "click_sigma_px": CLICK_SIGMA_PX, "seed": context.seed,
                    "host_load_average_at_start": list(os.getloadavg())}
        _log(f"executor bench: {cows} cows × 2 schedules, {estops} E-stops; clock {speed:g}×; "
             f"teats known {teats_known_s:g} s after the stall arrives; clicks σ {CLICK_SIGMA_PX:g} px\n"
             f"motion limits (config/motion.toml):\n{limits.describe()}")
        prepare_lab(lab, limits)
        executor = JobExecutor(lab, limits)
        records: dict[str, list[dict[str, Any]]] = {"sequential": [], "overlapped": []}
        started = time.perf_counter()
        for i in range(cows):
            cow = context.seed * 100000 + i
            for schedule in ("overlapped", "sequential"):
                records[schedule].append(_safe_run_cow(lab, executor, limits, schedule, cow, teats_known_s, rng))
            if dump:
                with open(dump, "w") as handle:
                    json.dump({"settings": settings, "records": records}, handle)
            if (i + 1) % 10 == 0:
                done = [r["cups_on_s"] for r in records["overlapped"] if r.get("cups_on_s") is not None]
                _log(f"  {i + 1}/{cows} cows, {time.perf_counter() - started:.0f} s wall; overlapped median so far "
                     f"{np.median(done) if done else float('nan'):.2f} s")
        settings["host_load_average_after_cows"] = list(os.getloadavg())
        _log(f"host load average: {settings['host_load_average_at_start']} at the start, "
             f"{settings['host_load_average_after_cows']} after the cows")
        figures += _cycle_figures(records, settings)
        figures += _attach_figures(records, settings)
        figures += _estop_figures(lab, executor, limits, estops, settings)

        # the same routine on cows that stand perfectly still (no sway): what the devices and the clicks allow
        herd = lab.world.herd
        lab.world.herd = Herd(herd.seed, stall_origin_robot_mm=herd.stall_origin_robot_mm, sway_scale=0.0)
        still = [_safe_run_cow(lab, executor, limits, "overlapped", context.seed * 100000 + i, teats_known_s, rng)
                 for i in range(still_cows)]
        lab.world.herd = herd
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
        executor.close()

    finally:
        lab.close()
    return figures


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


def _attach_figures(records: dict[str, list[dict[str, Any]]], settings: dict[str, Any]) -> list[Figure]:
    rows = records["overlapped"] + records["sequential"]
    attached, total = _attached(rows)
    rate = attached / total if total else float("nan")
    out = [Figure(BENCH, "attach_success", 100.0 * rate, "%", total,
                  f"cups attached, both schedules, 1 px clicks, thesis device errors", target=">= 99 %",
                  passed=rate >= 0.99, extra=settings)]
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


def _estop_figures(lab: Any, executor: JobExecutor, limits: MotionLimits, count: int,
                   settings: dict[str, Any]) -> list[Figure]:
    latencies = []
    for i in range(count):
        lab.world.use_rig()
        return_cups_to_stand(lab)
        job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot(), schedule="overlapped")
        executor.wait_for_state(job_id, "approaching", 60.0)
        time.sleep(0.002 * (i % 10))  # spread the request over the move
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
