"""Planned cups-on cycle time of the mothership routine on seeded cows (issue 5, planning half).

For each cow the planner (core/planning/mothership.py) builds the whole cycle twice, with the
motion limits of config/motion.toml (printed, and carried in every figure's `extra`):
- "sequential": the thesis's flow chart (Fig. 2.10) — retrieval starts when the teats are
  known, then approach, linear axes, servos, rise, release, each after the last;
- "overlapped": retrieval starts when the stall arrives (t = 0) and the arms move while the
  robot travels, as early as the legs envelope allows.
Cups-on time = from "teats known" to "cups released" (end of the release step). `parked_*`: the steady
state of the executor bench — the previous job parked the robot below the stand ([park]) and the
teats are known 5 s after the stall arrives (TEATS_KNOWN_S). Otherwise the teats are
taken as known when the overlapped retrieval ends (detection and clicking take at least that
long: the operator has `retrieval_s` seconds); a second overlapped figure takes them as known at
t = 0 (nothing left to hide the retrieval behind). These are PLANNED times from the trapezoidal
profiles the twins also move by; the executed-on-twins figures come from the executor's bench.

Rotary (`rotary_*`): the same cows on a platform of 6 m radius turning so that the stall moves
0.1 m/s (towards −y), `rotary.follow_stall = true`, the teats known when the udder is
`ROTARY_UPSTREAM_MM` upstream (+y) of the stall origin, the default workspace. For each cow:
the application alone from neutral for both schedules (teats known → cups released, retrieval
hidden), the overlapped whole cycle (teats known, with the cow upstream, as the retrieval ends),
and the overlapped application with the cow's own hock width (drawn from Table 2.1: N(184, 40)
mm clipped to 115–256) instead of the worst case. A plan counts as valid when the planner makes
it (tracking moves within the legs band, the whole routine inside the workspace) and `validate`
accepts it; refusals are listed with their first reason. `rotary_tracking_excursion_*`: the
largest horizontal distance between the rest-to-rest tracking segments and the stall-relative
path (`core.planning.plan.tracking_lag_mm`). These four are the older design (a controller
without tracking: RobotTrack segment chains). `rotary_conveyor_*`: the default design — the
controller tracks the platform (TRACK ON at t = 0, the robot at neutral; core/planning/conveyor.py),
the application is the static plan in the platform's frame with the cow's own hock width, both
schedules, valid when `conveyor_plan_reasons` finds nothing (in C, and the carried path with an
abort's retract reserve inside the workspace).

Cows (our own generator, thesis Table 2.1 and §2.1.3): lowest rear tip 426 ± 63 mm above the
deck clipped to 291–552; rear teats N(90, 15) mm apart clipped 60–120; front gap ≈ 2 × rear
(× N(2, 0.15), clipped 120–220); front–rear N(130, 15) clipped 100–160; front tips N(4, 3) mm
higher clipped 0–10; per-teat jitter N(0, 3) mm; yaw U(−15°, 15°); the udder centre at the
stall origin of config/world.toml ([world.cow] stall_origin_mm; default [1660, 57, 250]) with
N(0, 20) mm of standing-position scatter in x and y.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from core.effector import EffectorConstants
from core.planning.limits import MotionLimits
from dataclasses import replace

from core.planning.conveyor import conveyor_plan_reasons, is_conveyor_plan, plan_conveyor_application
from core.planning.mothership import cups_on_time_s, park_state, plan_application, plan_cycle, plan_retrieval
from core.planning.plan import tracking_lag_mm, validate
from core.workspace import Workspace
from core.tracking.platform import RotaryPlatform
from drivers.config_files import load_toml
from server.bench.registry import BenchContext, Benchmark, Figure

BENCH = "cycle"
ROTARY_BENCH = "cycle_rotary"
CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
DEFAULT_STALL_ORIGIN_MM = (1660.0, 57.0, 250.0)
DEFAULT_WORKSPACE = Workspace(200.0, 1900.0, -1200.0, 1200.0, 100.0, 1500.0)
TARGET_MEDIAN_S = 10.0  # a human's time in a working rotary parlour (thesis §1.1)
TEATS_KNOWN_S = 5.0     # the executor bench's "teats known" 5 s after the stall arrives (an operator clicking)
ROTARY_SPEED_MM_S = 100.0  # "a typical speed (about 0.1 m/s at the stall)", issue 5
ROTARY_RADIUS_MM = 6000.0
ROTARY_UPSTREAM_MM = 1450.0  # teats known with the udder this far upstream (+y) of the stall origin


def _stall_origin_mm() -> np.ndarray:
    path = CONFIG_DIR / "world.toml"
    if path.exists():
        table = load_toml(path).get("world", {}).get("cow", {})
        if "stall_origin_mm" in table:
            return np.asarray(table["stall_origin_mm"], float)
    return np.asarray(DEFAULT_STALL_ORIGIN_MM)


def _workspace() -> Workspace:
    path = CONFIG_DIR / "default.toml"
    if path.exists():
        robot = load_toml(path).get("devices", {}).get("robot", {})
        keys = ("x_min_mm", "x_max_mm", "y_min_mm", "y_max_mm", "z_min_mm", "z_max_mm")
        if all(k in robot for k in keys):
            return Workspace(*(float(robot[k]) for k in keys))
    return DEFAULT_WORKSPACE


def random_cow_tips(rng: np.random.Generator, stall_origin_mm: np.ndarray) -> np.ndarray:
    """(4, 3) robot-frame tips of one cow (module docstring for the distributions)."""
    height = float(np.clip(rng.normal(426.0, 63.0), 291.0, 552.0))
    rear_gap = float(np.clip(rng.normal(90.0, 15.0), 60.0, 120.0))
    front_gap = float(np.clip(rear_gap * rng.normal(2.0, 0.15), 120.0, 220.0))
    front_rear = float(np.clip(rng.normal(130.0, 15.0), 100.0, 160.0))
    front_higher = float(np.clip(rng.normal(4.0, 3.0), 0.0, 10.0))
    local = np.array([
        [-front_rear / 2, rear_gap / 2, 0.0],
        [front_rear / 2, front_gap / 2, front_higher],
        [-front_rear / 2, -rear_gap / 2, 0.0],
        [front_rear / 2, -front_gap / 2, front_higher],
    ])
    local += rng.normal(0.0, 3.0, size=(4, 3))
    local[:, 2] -= min(local[0, 2], local[2, 2])  # the lower rear tip is the Table 2.1 height
    yaw = math.radians(rng.uniform(-15.0, 15.0))
    c, s = math.cos(yaw), math.sin(yaw)
    xy = local[:, :2] - local[:, :2].mean(axis=0)
    rotated = np.column_stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]])
    centre = stall_origin_mm[:2] + rng.normal(0.0, 20.0, size=2)
    return np.column_stack([rotated + centre, stall_origin_mm[2] + height + local[:, 2]])


def _stats(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    return float(np.median(values)), float(np.percentile(values, 95))


def run(context: BenchContext) -> list[Figure]:
    count = 40 if context.quick else 240
    constants = EffectorConstants.from_mapping(load_toml(CONFIG_DIR / "effector.toml"))
    limits = MotionLimits.from_mapping(load_toml(CONFIG_DIR / "motion.toml"))
    workspace = _workspace()
    stall = _stall_origin_mm()
    print(f"cycle: motion limits (config/motion.toml):\n{limits.describe()}", file=sys.stderr, flush=True)
    print(f"cycle: workspace {workspace}, stall origin {stall.tolist()} mm", file=sys.stderr, flush=True)

    rng = np.random.default_rng([context.seed, 5])
    seq, ovl, ovl_at_zero, seq_app, retrieval = [], [], [], [], []
    parked_ovl, parked_seq, parked_retrieval = [], [], []
    parked = park_state(constants, limits) if limits.park_at_stand else None
    reachable, refused, not_slower = 0, [], 0
    for index in range(count):
        tips = random_cow_tips(rng, stall)
        probe = plan_cycle(tips, constants, limits, schedule="overlapped", teats_known_s=0.0)
        if not probe.ok:
            refused.append(f"cow {index}: {probe.reasons[0]}")
            continue
        known = float(probe.info["retrieval_s"])
        plans = {
            "overlapped": plan_cycle(tips, constants, limits, schedule="overlapped", teats_known_s=known),
            "sequential": plan_cycle(tips, constants, limits, schedule="sequential", teats_known_s=known),
        }
        checks = [validate(p, workspace, constants=constants, limits=limits) for p in (*plans.values(), probe)]
        bad = [r for c in checks for r in c.reasons]
        if bad:
            refused.append(f"cow {index}: {bad[0]}")
            continue
        reachable += 1
        t_ovl = cups_on_time_s(plans["overlapped"], known)
        t_seq = cups_on_time_s(plans["sequential"], known)
        ovl.append(t_ovl)
        seq.append(t_seq)
        ovl_at_zero.append(cups_on_time_s(probe, 0.0))
        seq_app.append(plans["sequential"].step("release").end_s - plans["sequential"].step("approach").start_s)
        retrieval.append(known)
        not_slower += t_ovl <= t_seq + 1e-9
        if parked is not None:
            # the steady state: the last job parked below the stand; teats known 5 s after the stall arrives
            cycles = {k: plan_cycle(tips, constants, limits, schedule=k, teats_known_s=TEATS_KNOWN_S, start=parked)
                      for k in ("overlapped", "sequential")}
            if all(c.ok and validate(c, workspace, constants=constants, limits=limits).ok for c in cycles.values()):
                parked_ovl.append(cups_on_time_s(cycles["overlapped"], TEATS_KNOWN_S))
                parked_seq.append(cups_on_time_s(cycles["sequential"], TEATS_KNOWN_S))
                parked_retrieval.append(float(cycles["overlapped"].info["retrieval_s"]))

    for line in refused[:5]:
        print(f"cycle: refused {line}", file=sys.stderr)
    extra = {"limits": limits.to_mapping(), "workspace": vars(workspace), "stall_origin_mm": stall.tolist(),
             "refused": refused[:20]}
    n = reachable
    m_seq, p_seq = _stats(seq)
    m_ovl, p_ovl = _stats(ovl)
    m_zero, p_zero = _stats(ovl_at_zero)
    m_app, p_app = _stats(seq_app)
    m_ret, _ = _stats(retrieval)
    ratio = m_ovl / m_seq if n else math.nan
    ratio_app = m_ovl / m_app if n else math.nan
    what = "planned, teats known → cups released"
    parked_figures = []
    if parked is not None:
        m_p, p_p = _stats(parked_ovl)
        m_ps, p_ps = _stats(parked_seq)
        m_pr, _ = _stats(parked_retrieval)
        parked_what = f"{what}, robot parked below the stand, teats known {TEATS_KNOWN_S:g} s after the stall arrives"
        parked_figures = [
            Figure(BENCH, "parked_overlapped_median", m_p, "s", len(parked_ovl), f"{parked_what}, overlapped",
                   target=f"≤ {TARGET_MEDIAN_S:g} s", passed=bool(m_p <= TARGET_MEDIAN_S), extra=extra),
            Figure(BENCH, "parked_overlapped_p95", p_p, "s", len(parked_ovl), f"the same, 95th percentile", extra=extra),
            Figure(BENCH, "parked_sequential_median", m_ps, "s", len(parked_seq), f"{parked_what}, sequential",
                   extra=extra),
            Figure(BENCH, "parked_sequential_p95", p_ps, "s", len(parked_seq), "the same, 95th percentile", extra=extra),
            Figure(BENCH, "parked_retrieval_median", m_pr, "s", len(parked_retrieval),
                   "retrieval from the park pose (rise into contact → neutral)", extra=extra),
        ]
    return parked_figures + [
        Figure(BENCH, "reachable_fraction", n / count, "", count, "cows whose cycle plans are reachable and valid",
               target="≥ 0.99", passed=n / count >= 0.99, extra=extra),
        Figure(BENCH, "overlapped_median", m_ovl, "s", n, f"{what}, overlapped (teats known as retrieval ends)",
               target=f"≤ {TARGET_MEDIAN_S:g} s", passed=bool(m_ovl <= TARGET_MEDIAN_S), extra=extra),
        Figure(BENCH, "overlapped_p95", p_ovl, "s", n, f"{what}, overlapped (95th percentile)", extra=extra),
        Figure(BENCH, "sequential_median", m_seq, "s", n, f"{what}, sequential Fig. 2.10 (retrieval after)",
               extra=extra),
        Figure(BENCH, "sequential_p95", p_seq, "s", n, f"{what}, sequential (95th percentile)", extra=extra),
        Figure(BENCH, "ratio_median", ratio, "", n, "overlapped / sequential median cups-on time", extra=extra),
        Figure(BENCH, "sequential_application_median", m_app, "s", n,
               "sequential from approach start to cups released (retrieval excluded)", extra=extra),
        Figure(BENCH, "ratio_application_median", ratio_app, "", n,
               "overlapped / sequential-without-retrieval median (the arms' overlap alone)", extra=extra),
        Figure(BENCH, "overlapped_teats_at_0_median", m_zero, "s", n,
               f"{what}, overlapped, teats known at t = 0 (retrieval not hidden)", extra=extra),
        Figure(BENCH, "overlapped_teats_at_0_p95", p_zero, "s", n, "the same, 95th percentile", extra=extra),
        Figure(BENCH, "retrieval_median", m_ret, "s", n, "retrieval (stand → neutral), time detection has",
               extra=extra),
        Figure(BENCH, "overlapped_never_slower", not_slower / n if n else math.nan, "", n,
               "fraction of cows where overlapped ≤ sequential", target="= 1", passed=n > 0 and not_slower == n,
               extra=extra),
    ]


def _rotary_platform(tips0: np.ndarray, reference_time_s: float) -> RotaryPlatform:
    return RotaryPlatform.from_radius(ROTARY_SPEED_MM_S / ROTARY_RADIUS_MM, ROTARY_RADIUS_MM, tips0.mean(axis=0),
                                      reference_time_s=reference_time_s)


def _rotary_predictor(tips0: np.ndarray, reference_time_s: float):
    platform = _rotary_platform(tips0, reference_time_s)

    def predict(t_s: float) -> np.ndarray:
        T = platform.T_robot_stall(t_s)
        return tips0 @ T[:3, :3].T + T[:3, 3]
    return predict


def run_rotary(context: BenchContext) -> list[Figure]:
    count = 8 if context.quick else 24
    constants = EffectorConstants.from_mapping(load_toml(CONFIG_DIR / "effector.toml"))
    limits = replace(MotionLimits.from_mapping(load_toml(CONFIG_DIR / "motion.toml")), rotary_follow_stall=True)
    workspace = _workspace()
    stall = _stall_origin_mm()
    print(f"cycle_rotary: stall {ROTARY_SPEED_MM_S:g} mm/s on a {ROTARY_RADIUS_MM:g} mm platform, teats known "
          f"{ROTARY_UPSTREAM_MM:g} mm upstream; motion limits (config/motion.toml, rotary.follow_stall = true):\n"
          f"{limits.describe()}", file=sys.stderr, flush=True)
    known_cycle = plan_retrieval(constants, limits).duration_s
    rng = np.random.default_rng([context.seed, 55])
    kinds = ("sequential", "overlapped", "cycle", "own_hock", "conveyor_sequential", "conveyor_overlapped")
    times: dict[str, list[float]] = {k: [] for k in kinds}
    refused: dict[str, list[str]] = {k: [] for k in kinds}
    excursion: list[float] = []
    for index in range(count):
        tips = random_cow_tips(rng, stall)
        tips[:, 1] += ROTARY_UPSTREAM_MM
        hock = float(np.clip(rng.normal(184.0, 40.0), 115.0, 256.0))
        plans = {
            "sequential": plan_application(tips, constants, limits, schedule="sequential",
                                           predict_tips_at=_rotary_predictor(tips, 0.0), workspace=workspace),
            "overlapped": plan_application(tips, constants, limits, schedule="overlapped",
                                           predict_tips_at=_rotary_predictor(tips, 0.0), workspace=workspace),
            "cycle": plan_cycle(tips, constants, limits, schedule="overlapped", teats_known_s=known_cycle,
                                predict_tips_at=_rotary_predictor(tips, known_cycle), workspace=workspace),
            "own_hock": plan_application(tips, constants, limits, schedule="overlapped", hock_width_mm=hock,
                                         predict_tips_at=_rotary_predictor(tips, 0.0), workspace=workspace),
        }
        platform = _rotary_platform(tips, 0.0)
        for schedule in ("sequential", "overlapped"):
            plans[f"conveyor_{schedule}"] = plan_conveyor_application(
                _rotary_predictor(tips, 0.0), platform.centre_mm[:2], platform.omega_rad_s, constants, limits,
                t_on_s=0.0, schedule=schedule, workspace=workspace, hock_width_mm=hock)
        for kind, plan in plans.items():
            if is_conveyor_plan(plan):
                reasons = list(plan.reasons) or conveyor_plan_reasons(plan, workspace, constants)
            else:
                reasons = list(plan.reasons) or list(validate(plan, workspace, constants=constants, limits=limits).reasons)
            if reasons:
                refused[kind].append(f"cow {index}: {reasons[0]}")
                continue
            times[kind].append(cups_on_time_s(plan, known_cycle if kind == "cycle" else 0.0))
            if kind == "overlapped":
                excursion.append(max(tracking_lag_mm(plan, limits).values()))
    for kind in kinds:
        for line in refused[kind][:3]:
            print(f"cycle_rotary: {kind} refused {line}", file=sys.stderr)
    extra = {"limits": limits.to_mapping(), "workspace": vars(workspace), "stall_origin_mm": stall.tolist(),
             "stall_speed_mm_s": ROTARY_SPEED_MM_S, "platform_radius_mm": ROTARY_RADIUS_MM,
             "upstream_mm": ROTARY_UPSTREAM_MM, "refused": {k: v[:10] for k, v in refused.items()}}
    what = {"sequential": "application from neutral, sequential", "overlapped": "application from neutral, overlapped",
            "cycle": "whole overlapped cycle, teats known as retrieval ends",
            "own_hock": "application, overlapped, the cow's own hock width",
            "conveyor_sequential": "controller tracking the platform: application from neutral, sequential, own hock",
            "conveyor_overlapped": "controller tracking the platform: application from neutral, overlapped, own hock"}
    figures = []
    for kind in kinds:
        n = len(times[kind])
        median, p95 = _stats(times[kind])
        figures.append(Figure(ROTARY_BENCH, f"rotary_{kind}_valid_fraction", n / count, "", count,
                              f"0.1 m/s stall: {what[kind]} — planned and valid", target="≥ 0.99",
                              passed=n / count >= 0.99, extra=extra))
        figures.append(Figure(ROTARY_BENCH, f"rotary_{kind}_median", median, "s", n,
                              f"0.1 m/s stall: {what[kind]} — planned teats known → cups released (median)",
                              target=f"≤ {TARGET_MEDIAN_S:g} s" if kind != "sequential" else None,
                              passed=bool(median <= TARGET_MEDIAN_S) if kind != "sequential" else None, extra=extra))
        figures.append(Figure(ROTARY_BENCH, f"rotary_{kind}_p95", p95, "s", n, f"the same, 95th percentile", extra=extra))
    ex_median, ex_max = (float(np.median(excursion)), float(np.max(excursion))) if excursion else (math.nan, math.nan)
    figures.append(Figure(ROTARY_BENCH, "rotary_tracking_excursion_median", ex_median, "mm", len(excursion),
                          "overlapped: largest distance of the tracking segments from the stall-relative path "
                          "(per plan, median)", extra=extra))
    figures.append(Figure(ROTARY_BENCH, "rotary_tracking_excursion_max", ex_max, "mm", len(excursion),
                          "the same, worst plan", extra=extra))
    return figures


BENCHMARKS = [
    Benchmark(BENCH, "planned cups-on time, sequential vs overlapped schedule, 240 seeded cows", run),
    Benchmark(ROTARY_BENCH, "planned cups-on time and validity with the stall moving 0.1 m/s, 24 seeded cows",
              run_rotary),
]
