"""A second rise on a rotary platform, planned like the first: where the cups wait, and whether it fits.

Why: on the rotary platform (core/planning/conveyor.py) the floor cameras see a stall for only ~2 s
before the effector, coming in under the udder, hides the tips; the cups then rise blind and a
sway the tracker could not pin down in 2 s puts all four 5–7 mm off. The retry (server/executor/
reattach_rotary.py) lowers the cups until the cameras see the tips past them, waits for the live
tracker to measure them again, and rises again from the fresh estimate. Two things decide it,
both pure and here:

- `sight_clear_drop_mm`: how far below the rise's start the cups must go for every camera → tip
  line of sight to pass above every cup. At the rise's start the cup openings are only the
  clearance (30 mm) below the tips: the front tips' lines pass through the rear cups, so the
  stroke alone does not uncover them. The cups are vertical cylinders of `cup_radius_mm` (+ the
  margin) around the tips' xy; a line that crosses a cup's disc descends towards the camera, so
  the cup is out of it when its opening is below the line where the line leaves the disc on the
  camera's side. (The chassis is a cup length below the openings and is not modelled here.)
- `conveyor_reattach_plan`: the plan as it would run with the retry inserted after the rise — the
  cups down to the re-measure pose (fast), a wait for the tracker (its timeout: the budget), back
  up to the rise's start (fast), the rise again (slow) — and every step that came after the rise
  shifted by what the retry and the lateness so far cost. `conveyor_plan_reasons` on that plan
  (validated in C with the limits the plan was made with, its carried path against the whole
  robot-frame box, the abort's retract reserve after the shifted routine) says whether the
  platform's remaining workspace still holds it: the same check the plan itself passed.

Pure (core/): no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.planning.conveyor import conveyor_plan_reasons, is_conveyor_plan
from core.planning.limits import MotionLimits
from core.planning.model import Plan, Step, Wait
from core.planning.step_builders import robot_step
from core.validation import as_array, as_finite_scalar, as_points, as_transform

__all__ = ["sight_clear_drop_mm", "conveyor_reattach_plan", "conveyor_reattach_reasons", "rise_start_pose",
           "REATTACH_STEP_PREFIX"]

REATTACH_STEP_PREFIX = "reattach"


def sight_clear_drop_mm(tips_mm: ArrayLike, cameras_mm: ArrayLike, cups_xy_mm: ArrayLike, cup_top_z_mm: float,
                        cup_radius_mm: float, *, margin_mm: float = 10.0) -> float:
    """How far (mm, >= 0) the cups must go down from openings at `cup_top_z_mm` so that no line of
    sight from a camera centre (K, 3) to a tip (N, 3) passes through a cup: vertical cylinders of
    radius `cup_radius_mm` + `margin_mm` about `cups_xy_mm` (M, 2), reaching down from their
    openings. A camera level with or above a tip has no line that descends: ValueError."""
    tips = as_points("tips_mm", tips_mm)
    cameras = as_points("cameras_mm", cameras_mm)
    cups = np.atleast_2d(np.asarray(cups_xy_mm, float))
    if cups.ndim != 2 or cups.shape[1] != 2 or not np.all(np.isfinite(cups)):
        raise ValueError(f"cups_xy_mm: expected (M, 2) finite cup centres, got shape {cups.shape}")
    top = as_finite_scalar("cup_top_z_mm", cup_top_z_mm)
    radius = as_finite_scalar("cup_radius_mm", cup_radius_mm, positive=True) + max(float(margin_mm), 0.0)
    lowest_allowed = math.inf
    for c in cameras:
        for p in tips:
            if c[2] >= p[2]:
                raise ValueError(f"cameras_mm: a camera at z = {c[2]:.1f} mm is not below the tip at "
                                 f"z = {p[2]:.1f} mm; "
                                 "the cups cannot be lowered out of its line of sight")
            d = c - p                       # from the tip towards the camera, s in [0, 1]
            h2 = float(d[0] ** 2 + d[1] ** 2)
            for q in cups:
                if h2 < 1e-12:              # a camera straight below the tip: every cup under it is in the way
                    exit_s = 1.0 if np.hypot(*(p[:2] - q)) <= radius else None
                else:
                    # where the line's horizontal track is within `radius` of the cup's axis
                    f = p[:2] - q
                    b = float(f @ d[:2])
                    disc = b * b - h2 * (float(f @ f) - radius * radius)
                    if disc < 0:
                        continue
                    s1 = (-b + math.sqrt(disc)) / h2
                    s0 = (-b - math.sqrt(disc)) / h2
                    if s1 < 0.0 or s0 > 1.0:
                        continue
                    exit_s = min(s1, 1.0)
                if exit_s is None:
                    continue
                lowest_allowed = min(lowest_allowed, float(p[2] + exit_s * d[2]))
    if not math.isfinite(lowest_allowed):
        return 0.0
    return max(0.0, top - lowest_allowed)


def conveyor_reattach_plan(plan: Plan, *, start_s: float, T_top: ArrayLike, T_rise_start: ArrayLike,
                           T_remeasure: ArrayLike, measure_s: float, limits: MotionLimits, attempt: int = 1,
                           rise_step: str = "rise") -> Plan:
    """`plan` (a conveyor plan, clock times) with a retry inserted after `rise_step`, starting at clock
    time `start_s` (no earlier than the rise's planned end): down from `T_top` to `T_remeasure` (fast),
    `measure_s` waiting for the tracker, up to `T_rise_start` (fast), the rise to `T_top` (slow); the
    steps after the rise follow it, shifted. Step names: f"reattach{attempt}_down" etc."""
    if not is_conveyor_plan(plan):
        raise ValueError("plan: not a conveyor plan (no info['conveyor']); the retry is planned in its frame C")
    try:
        rise = plan.step(rise_step)
    except KeyError as error:
        raise ValueError(f"rise_step: {error.args[0]}") from None
    top, start, low = (as_transform(k, v) for k, v in (("T_top", T_top), ("T_rise_start", T_rise_start),
                                                         ("T_remeasure", T_remeasure)))
    wait_s = as_finite_scalar("measure_s", measure_s)
    if wait_s < 0:
        raise ValueError(f"measure_s: must be >= 0, got {wait_s}")
    name = f"{REATTACH_STEP_PREFIX}{int(attempt)}"
    local: MotionLimits = plan.info.get("conveyor_limits", limits)
    # the retry's steps: each after the one before, from the rise (or the previous retry)
    last = _last_robot_step_before_release(plan, rise)
    t = max(as_finite_scalar("start_s", start_s), last.end_s)
    chain = [robot_step(f"{name}_down", "applying", top, low, "fast", local, after=(last.name,)),
             Step(f"{name}_remeasure", "applying", Wait(), wait_s, (f"{name}_down",)),
             robot_step(f"{name}_up", "applying", low, start, "fast", local, after=(f"{name}_remeasure",)),
             robot_step(f"{name}_rise", "applying", start, top, "slow", local, after=(f"{name}_up",),
                        speed_mm_s=float(rise.action.speed_mm_s))]  # type: ignore[union-attr]
    inserted = []
    for step in chain:
        inserted.append(Step(step.name, step.phase, step.action, step.duration_s, step.after, 0.0, t))
        t += step.duration_s
    shift = t - last.end_s
    cut = last.end_s - 1e-9
    before = [s for s in plan.steps if s.start_s < cut]
    after = []
    for s in plan.steps:
        if s.start_s < cut:
            continue
        deps = tuple(f"{name}_rise" if a == last.name else a for a in s.after)
        after.append(Step(s.name, s.phase, s.action, s.duration_s, deps, s.delay_s, s.start_s + shift))
    info = dict(plan.info, reattach_shift_s=shift)
    return Plan(plan.name, tuple(before + inserted + after), plan.initial, plan.t0_s, (), plan.envelope,
                plan.ceiling_flange_z_mm, info)


def _last_robot_step_before_release(plan: Plan, rise: Step) -> Step:
    """The rise, or the last retry inserted after it (a plan made by `conveyor_reattach_plan` before)."""
    latest = rise
    for s in plan.steps:
        if s.name.startswith(REATTACH_STEP_PREFIX) and s.name.endswith("_rise") and s.end_s > latest.end_s:
            latest = s
    return latest


def conveyor_reattach_reasons(retry_plan: Plan, workspace: Any, constants: Any) -> list[str]:
    """Every reason not to run the retry (empty: it fits): the conveyor plan check on the plan with it."""
    return [f"re-attach {r}" if r.startswith("conveyor") else r
            for r in conveyor_plan_reasons(retry_plan, workspace, constants)]


def rise_start_pose(plan: Plan, rise_step: str = "rise") -> NDArray[np.float64]:
    """(4, 4) where the plan's rise starts: the target of the last robot move that ends before it."""
    rise = plan.step(rise_step)
    T = np.array(plan.initial.T_robot_flange)
    for s in sorted(plan.steps, key=lambda s: s.end_s):
        if s is not rise and hasattr(s.action, "T_robot_flange") and s.end_s <= rise.start_s + 1e-9:
            T = np.array(s.action.T_robot_flange)
    return as_array("rise start", T, (4, 4))
