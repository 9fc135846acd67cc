"""The mothership routine as a plan (thesis §1.5.3, §2.2.1, Fig. 2.10).

Retrieval (`plan_retrieval`, core/planning/retrieval.py) — runs while the teats are still being
found (§1.5.3): the cups from the stand to the neutral position clear of the cow; `plan_park`
takes the robot to the stand's approach pose between jobs.

Application (`plan_application`) — once the teats are known and the placement reachable:
  approach: from neutral to an entry point behind the hind legs (on the cow's centreline, at the
  placement's height and yaw φ, the folded effector `entry_margin_mm` behind the legs band), then
  straight forwards between the legs to the placement pose (cup openings `clearance_mm` below the
  lowest tip, cluster origin under the centroid, §2.2.1); positioning: each arm to its IK target;
  applying: rise `stroke_mm` vertically at the slow speed; releasing: pads off, vent, check which
  cups attached; retracting: down by the stroke, fold the arms, back out through the entry point
  to neutral.

Schedules:
- "sequential" — the thesis's flow chart (Fig. 2.10): every step after the last, retrieval only
  after the teats are known, linear axes then servos.
- "overlapped" — retrieval before the teats are known (`plan_cycle`), and the arms move while
  the robot travels: each group (the linear axes, the front servos 2/4, the rear servos 1/3)
  starts at the earliest time at which the sampled arm state along the robot path keeps every
  part inside the legs envelope (found by search and proved by `validate`); the arms fold on the
  way out no later than the envelope allows.

Rotary platform: with `predict_tips_at(t_s) -> (4, 3)` the targets are the teats predicted at
the time the cups get there (a fixed point over the entry and rise times, with a secant step).
With `limits.rotary_follow_stall` too, the robot TRACKS the stall from behind the legs to behind
the legs again: `RobotTrack` moves relative to the stall (core/planning/stall_tracking.py, which
also says how well rest-to-rest segments track and how an executor runs a `RobotTrack`).

Workspace: the platform carries the robot along y while it tracks (enter + leave ≈ 2 × 525 mm
at the tracking speed: ≈ 2.2 m of y at 0.1 m/s). With a workspace, `plan_application` waits
(a "wait_for_stall" Wait step first) while the stall is still upstream out of reach, and refuses,
saying how many seconds earlier (how far further upstream) it must start, when the platform would
carry the robot past the downstream limit before the routine ends.

The arms' start delays are frozen after `_FREEZE_DELAYS_AFTER` rounds of the arrival-time fixed
point in the static/predicted-only case (the envelope search is discontinuous in the targets and
would otherwise oscillate); tracking, the search runs once on the settled times. A prediction
that still does not settle is refused with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants
from core.planning.application_targets import ApplicationTargets
from core.planning.envelope import envelope_violations
from core.planning.limits import MotionLimits
from core.planning.model import (CheckAttachment, DeviceState, Plan, RobotMove, RobotTrack, SetOutputs, Step, Wait,
                                 resolve_start_times)
from core.planning.poses import (folded_state, neutral_pose, park_pose, park_state, raised_pose, stand_contact_pose,
                                 stand_openings_robot)
from core.planning.retrieval import plan_park, plan_retrieval
from core.planning.sampling import sample_states, sample_times
from core.planning.stall_tracking import TrackingError, tracking_steps
from core.planning.step_builders import (PAD_OUTPUTS, check_planner_inputs, folding_steps, positioning_steps,
                                         robot_duration_s, robot_step)
from core.planning.validation import envelope_reasons, refused_if_invalid
from core.validation import as_array, as_finite_scalar

# Private names imported from here elsewhere (the executor's tracked retract, the transfer tests).
from core.planning.stall_tracking import track_step as _track_step  # noqa: E402,F401
from core.planning.step_builders import robot_step as _robot_step  # noqa: E402,F401

__all__ = [
    "SCHEDULES",
    "PAD_OUTPUTS",
    "neutral_pose",
    "park_pose",
    "park_state",
    "plan_park",
    "stand_contact_pose",
    "stand_openings_robot",
    "folded_state",
    "plan_retrieval",
    "plan_application",
    "plan_cycle",
    "cups_on_time_s",
    "TrackingError",
]

Schedule = Literal["sequential", "overlapped"]
SCHEDULES = ("sequential", "overlapped")
TipsPredictor = Callable[[float], ArrayLike]

_SEARCH_RESOLUTION_S = 0.04
# The search keeps the arms this far inside the envelope (and the band longer by the distance a
# part moves between samples), so that the validator, sampling the plan at other instants (a
# cycle starts its grid at retrieval), never finds a sliver outside.
_SEARCH_MARGIN_MM = 1.0
_FIXED_POINT_ITERATIONS = 12
_FREEZE_DELAYS_AFTER = 3
_FIXED_POINT_TOL_S = 1e-3


# --------------------------------------------------------------------------------------
# Application
# --------------------------------------------------------------------------------------


def _application_steps(targets: ApplicationTargets, start: DeviceState, limits: MotionLimits,
                       constants: EffectorConstants, schedule: str, delays: dict[str, float],
                       t0: float) -> tuple[Step, ...]:
    """The application's steps: tracking the stall (`tracking_steps`) or, the cow standing still
    (or predicted only), approach through the entry, position the arms, rise slowly by the stroke,
    release and check, down by the stroke, fold, and back out along the line the robot came in on."""
    if targets.follow:
        return tracking_steps(targets, start, limits, constants, schedule, delays, t0)
    x_target = targets.arms.x_L_mm
    th_target = targets.arms.theta_rad
    arrive = targets.arrive.T_robot_flange
    stroke = limits.stroke_mm
    steps: list[Step] = [
        robot_step("approach", "approaching", start.T_robot_flange, arrive, "fast", limits, waypoints=(targets.entry,)),
    ]
    positioning, arms_done = positioning_steps(schedule, np.array(start.x_L_mm), x_target,
                                               np.array(start.theta_rad), th_target, limits,
                                               after="approach", delays=delays)
    steps += positioning
    top = raised_pose(arrive, stroke)
    steps.append(robot_step("rise", "applying", arrive, top, "slow", limits, after=("approach",) + arms_done))
    steps.append(Step("release", "releasing", SetOutputs({name: False for name in PAD_OUTPUTS}),
                      limits.vacuum_release_s, ("rise",)))
    steps.append(Step("check_attachment", "releasing", CheckAttachment(), limits.attachment_check_s, ("release",)))
    down = raised_pose(top, -stroke)
    steps.append(robot_step("retract_down", "retracting", top, down, "fast", limits, after=("check_attachment",)))
    steps += folding_steps(schedule, x_target, th_target, constants, limits)
    if schedule == "sequential":
        out_after, out_delay = ("fold_linear",), 0.0
    else:
        out_after, out_delay = ("retract_down",), delays["out"]
    entry_out = np.array(targets.entry)
    entry_out[:3, 3] += down[:3, 3] - arrive[:3, 3]  # back out along the line the robot came in on
    steps.append(robot_step("retract_out", "retracting", down, neutral_pose(limits), "fast", limits,
                            waypoints=(entry_out,), after=out_after, delay_s=out_delay))
    return resolve_start_times(steps, t0)


def _build(targets: ApplicationTargets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants,
           schedule: str, t0: float, name: str, info: dict[str, Any], fixed_delays: dict[str, float] | None = None,
           search: bool = True) -> Plan:
    ceiling = float(targets.arrive.T_robot_flange[2, 3] + limits.stroke_mm)
    base = dict(name=name, initial=start, t0_s=t0, envelope=targets.envelope, ceiling_flange_z_mm=ceiling)

    def make(delays: dict[str, float]) -> Plan:
        steps = _application_steps(targets, start, limits, constants, schedule, delays, t0)
        return Plan(steps=steps, info=dict(info, delays=dict(delays)), **base)

    if schedule == "sequential":
        return make({})
    if fixed_delays is not None:
        return make(fixed_delays)
    # Latest sensible starts, as in the sequential schedule (safe whenever the final placement is):
    # the linear axes after the approach, the servos after the linear axes, out after the fold.
    probe = make({"linear": 0.0, "front": 0.0, "rear": 0.0, "out": 0.0})
    # Following the stall, the robot is between the legs until the tracked entry ends.
    approach_s = (probe.step("enter").end_s - t0) if targets.follow else probe.step("approach").duration_s
    linear_s = probe.step("position_linear").duration_s
    fold_s = max(probe.step("fold_linear").duration_s, probe.step("fold_servos").duration_s)
    delays = {"linear": approach_s, "front": approach_s + linear_s, "rear": approach_s + linear_s, "out": fold_s}
    # A part can move this far between two samples: the band is lengthened by it while searching.
    along_margin = limits.robot_fast_speed_mm_s * limits.envelope_sample_dt_s + _SEARCH_MARGIN_MM
    latest = make(dict(delays))
    if not search:
        return latest
    threshold = -_SEARCH_MARGIN_MM
    if targets.follow:
        # Tracking the stall already uses most of the slack (the rest-to-rest lag), and the parts move
        # only at the tracking speed relative to the cow: the arms may start wherever they make the
        # effector no wider than the folded effector already is on the latest plan.
        along_margin = max(limits.track_speed_mm_s, limits.robot_slow_speed_mm_s) * limits.envelope_sample_dt_s + 0.5
        window = (latest.step("approach").start_s, latest.step("rise").start_s)
        threshold = max(threshold, _worst_excess_mm(latest, constants, limits, window, along_margin))
    for key in ("linear", "front", "rear") if targets.follow else ("linear", "front", "rear", "out"):
        if key in ("front", "rear"):  # never later than the sequential order needs
            delays[key] = max(approach_s, delays["linear"] + linear_s)
        first, last = ("approach", "rise") if key != "out" else ("retract_down", "retract_out")

        def safe(d: float, k: str = key, first: str = first, last: str = last) -> bool:
            plan = make(dict(delays, **{k: d}))
            window = (plan.step(first).start_s, plan.step(last).end_s if k == "out" else plan.step(last).start_s)
            return _worst_excess_mm(plan, constants, limits, window, along_margin) <= threshold + 1e-9

        delays[key] = _earliest_safe(safe, delays[key])
    plan = make(delays)
    if targets.follow and envelope_reasons(plan, constants, limits) and not envelope_reasons(latest, constants, limits):
        return latest  # the overlap found a sliver the validator's sampling does not accept: keep the safe order
    return plan


def _worst_excess_mm(plan: Plan, constants: EffectorConstants, limits: MotionLimits, window_s: tuple[float, float],
                     along_margin_mm: float) -> float:
    """The largest excess over the legs band (mm, < 0 inside) sampled in a window of the plan."""
    t = sample_times(plan, limits.envelope_sample_dt_s)
    t = t[(t >= window_s[0]) & (t <= window_s[1])]
    if t.size == 0 or plan.envelope is None:
        return -math.inf
    T, x_L, theta = sample_states(plan, t, limits)
    _, worst = envelope_violations(plan.envelope, constants, T, x_L, theta, along_margin_mm=along_margin_mm, times_s=t)
    return float(worst.max())


def _earliest_safe(safe: Callable[[float], bool], latest: float) -> float:
    """Smallest delay in [0, latest] (to the search resolution) at which the plan keeps the envelope.

    Bisection assumes that starting later is never less safe; the answer is re-checked and,
    if the assumption failed, walked forward until safe (`latest` is safe by construction when
    the final placement is: the arms then move only in front of the legs band).
    """
    if safe(0.0):
        return 0.0
    if not safe(latest):
        return latest  # the final state itself is unsafe: validate() will say so
    low, high = 0.0, latest
    while high - low > _SEARCH_RESOLUTION_S:
        mid = 0.5 * (low + high)
        if safe(mid):
            high = mid
        else:
            low = mid
    while high < latest and not safe(high):
        high = min(latest, high + _SEARCH_RESOLUTION_S)
    return high


def _final_envelope_reasons(targets: ApplicationTargets, constants: EffectorConstants,
                            limits: MotionLimits) -> list[str]:
    placement = targets.arms
    T = targets.arrive.T_robot_flange[None]
    bad, worst = envelope_violations(targets.envelope, constants, T, placement.x_L_mm[None], placement.theta_rad[None],
                                     times_s=[targets.arrive_s])
    if bad[0]:
        return [f"envelope: with the arms at their targets the effector pokes {worst[0]:.1f} mm outside "
                f"±{targets.envelope.half_width_mm:g} mm between the hind legs (teats too far back or too wide "
                "for this cow's legs)"]
    return []


def _half_width_mm(limits: MotionLimits, hock_width_mm: float | None) -> float:
    """The half-width allowed between the hind legs: the cow's own (hock width / 2 − margin) when her
    record has it and `per_cow_hock_width` is on, else the worst case of Table 2.1."""
    if hock_width_mm is None or not limits.per_cow_hock_width:
        return limits.envelope_half_width_mm
    hock = as_finite_scalar("hock_width_mm", hock_width_mm, positive=True)
    half = hock / 2.0 - limits.hock_margin_mm
    if half <= 0:
        raise ValueError(f"hock_width_mm: {hock:g} mm leaves no room between the legs after the "
                         f"{limits.hock_margin_mm:g} mm margin")
    return min(half, limits.legs_outer_half_width_mm - 1.0)


# The arms' start delays found for a cow tracked on the platform, by (cow, start, band): the
# executor plans the same cow several times within a second or two (a probe, the plan, a re-plan
# when late), and the stall-relative geometry — hence the safe delays relative to t0 — hardly
# changes. A remembered answer is used only if the sampled plan keeps the legs band (the
# validator still proves it); else the search runs. Bounded; no I/O.
_DELAY_HINTS: dict[tuple[Any, ...], dict[str, float]] = {}
_DELAY_HINTS_MAX = 32


def _tracked_overlap(targets: ApplicationTargets, start: DeviceState, limits: MotionLimits,
                     constants: EffectorConstants, t0: float, name: str, info: dict[str, Any],
                     predict: Callable[[float], NDArray], half_width: float) -> Plan:
    """The overlapped tracking plan: the arms' delays from the hint for this cow if it still keeps
    the band, else from the search (`_build`)."""
    key = (np.round(predict(0.0), 3).tobytes(), np.round(start.T_robot_flange, 3).tobytes(),
           tuple(np.round(start.x_L_mm, 3)), tuple(np.round(start.theta_rad, 4)), round(half_width, 3), id(limits))
    hint = _DELAY_HINTS.get(key)
    # The hint is kept relative to the start of the tracked entry (the arms move relative to the
    # robot's path under the cow; the fast approach before it varies with t0).
    latest = _build(targets, start, limits, constants, "overlapped", t0, name, info, search=False)
    enter_s = latest.step("enter").start_s - t0
    if hint is not None:
        delays = {k: (max(0.0, d + enter_s) if k != "out" else d) for k, d in hint.items()}
        hinted = _build(targets, start, limits, constants, "overlapped", t0, name, info, fixed_delays=delays)
        if not envelope_reasons(hinted, constants, limits):
            return hinted
    # Just in time: every arm group ends as the tracked entry ends (the linear axes before the
    # servos), so the rise starts at once. Later than the earliest safe start is no less safe (the
    # arms unfold nearer the udder, past the legs band), and the sampled plan must keep the band;
    # it costs two plans where the search costs about twenty (the stall moves on while we plan).
    enter_end = latest.step("enter").end_s - t0
    linear_s = latest.step("position_linear").duration_s
    servo_s = {key: latest.step(f"position_servos_{key}").duration_s for key in ("front", "rear")}
    jit = dict(latest.info.get("delays", {}))
    jit.update(front=max(0.0, enter_end - servo_s["front"]), rear=max(0.0, enter_end - servo_s["rear"]),
               linear=max(0.0, enter_end - max(servo_s.values()) - linear_s))
    timed = _build(targets, start, limits, constants, "overlapped", t0, name, info, fixed_delays=jit)
    if not envelope_reasons(timed, constants, limits) and \
            timed.step("rise").start_s <= latest.step("enter").end_s + 1e-6:
        plan = timed
    else:
        plan = _build(targets, start, limits, constants, "overlapped", t0, name, info)
    if len(_DELAY_HINTS) >= _DELAY_HINTS_MAX:
        _DELAY_HINTS.pop(next(iter(_DELAY_HINTS)))
    _DELAY_HINTS[key] = {k: (d - enter_s if k != "out" else d) for k, d in plan.info.get("delays", {}).items()}
    return plan


def _band_text(limits: MotionLimits, hock_width_mm: float | None, half_width_mm: float) -> str:
    """Which band between the hind legs a plan used (the figures state it)."""
    if hock_width_mm is not None and limits.per_cow_hock_width:
        return f"own hock width {float(hock_width_mm):.0f} mm: ±{half_width_mm:.1f} mm"
    return f"worst case (Table 2.1, 115 mm at the hocks): ±{half_width_mm:.1f} mm"


def plan_application(teats_robot_mm: ArrayLike, constants: EffectorConstants, limits: MotionLimits, *,
                     schedule: Schedule = "overlapped", start: DeviceState | None = None, t0_s: float = 0.0,
                     predict_tips_at: TipsPredictor | None = None, workspace: Any = None,
                     hock_width_mm: float | None = None) -> Plan:
    """Plan steps 2–5 of the routine for teats (4, 3) known at t0_s (robot frame, mm).

    start: the devices at t0_s (default: neutral, arms folded, cups held). predict_tips_at: on a
    rotary platform, the tips (4, 3) at a clock time (the tracker's prediction); then
    `teats_robot_mm` are the tips at t0_s and the targets are predicted at arrival. workspace: if
    given, the plan is validated and, if refused, returned with no steps and the reasons.
    An unreachable placement gives a Plan with no steps and the placement's reasons.
    hock_width_mm: this cow's hock width from her record (used if `limits.per_cow_hock_width`); if not
    given, the predictor's `hock_width_mm` attribute when it has one (a StallPrediction with her record).
    The plan's info says which band it used (`band`, `half_width_mm`).
    """
    check_planner_inputs(constants, limits)
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {', '.join(SCHEDULES)}, got {schedule!r}")
    teats = as_array("teats_robot_mm", teats_robot_mm, (4, 3))
    t0 = as_finite_scalar("t0_s", t0_s)
    start = start or folded_state(constants, neutral_pose(limits))
    if not isinstance(start, DeviceState):
        raise ValueError(f"start: expected DeviceState, got {type(start).__name__}")
    name = f"application ({schedule})"

    if predict_tips_at is None:
        def predict(_: float) -> NDArray[np.float64]:
            return teats
    else:
        def predict(t: float) -> NDArray[np.float64]:
            return as_array(f"predict_tips_at({t:.3f})", predict_tips_at(t), (4, 3))
    follow = predict_tips_at is not None and limits.rotary_follow_stall
    if hock_width_mm is None and predict_tips_at is not None:
        # The prediction of the cow in the stall may carry her record (core.tracking.platform.StallPrediction).
        hock_width_mm = getattr(predict_tips_at, "hock_width_mm", None)
    half_width = _half_width_mm(limits, hock_width_mm)

    times = {key: t0 for key in ("entry", "arrive", "rise", "top", "released", "check", "down", "folded", "exit")}
    plan: Plan | None = None
    converged, change_s = predict_tips_at is None, 0.0
    previous: tuple[dict[str, float], dict[str, float]] | None = None
    for round_index in range(_FIXED_POINT_ITERATIONS if predict_tips_at is not None else 1):
        targets = ApplicationTargets(predict, times, constants, limits, follow, half_width)
        if predict_tips_at is not None:
            targets.track_envelope(predict, t0)
        reasons = [f"placement: {r}" for p in {id(p): p for p in targets.placements.values()}.values()
                   for r in p.reasons]
        if reasons:
            return Plan(name, (), start, t0, tuple(dict.fromkeys(reasons)), targets.envelope,
                        info={"schedule": schedule, "placement": targets.arrive, "teats_mm": teats})
        reasons = _final_envelope_reasons(targets, constants, limits)
        if reasons:
            return Plan(name, (), start, t0, tuple(reasons), targets.envelope,
                        info={"schedule": schedule, "placement": targets.arrive, "teats_mm": teats})
        info = {"schedule": schedule, "placement": targets.arrive, "arm_placement": targets.arms, "teats_mm": teats,
                "predicted_tips_mm": targets.tips, "entry_pose": targets.entry}
        # After a few rounds keep the arms' start delays: the search is discontinuous in the targets
        # and would make the arrival-time prediction oscillate instead of settle.
        # (Tracking the stall, the predicted times do not depend on the arms' delays — the stall-relative
        # placement is the same at any time — so the search runs every round on the current times.)
        # the latest (sequential-order) delays stand in for the search until the times settle.
        frozen = (plan.info.get("delays") if plan is not None and round_index >= _FREEZE_DELAYS_AFTER
                  and not follow else None)
        try:
            plan = _build(targets, start, limits, constants, schedule, t0, name, info, fixed_delays=frozen,
                          search=not follow)
        except TrackingError as error:
            return Plan(name, (), start, t0, (str(error),), targets.envelope, info=info)
        rise = plan.step("rise")
        approach = plan.step("approach")
        out = plan.step("retract_out")
        if follow:
            # Tracking: only the entry (where the gap is when the fast approach ends) and the
            # stall-relative placement (predicted for the rise) are predicted ahead; the tracking
            # moves carry them with the stall at whatever time each segment runs.
            enter = plan.step("enter")
            entry_s, arrive_s, exit_s = approach.end_s, enter.end_s, plan.step("leave").end_s
        else:
            entry_s = approach.start_s + robot_duration_s(start.T_robot_flange, approach.action.waypoints[:1],
                                                          approach.action.speed_mm_s, limits)
            out_from = plan.step("retract_down").action.T_robot_flange
            exit_s = out.start_s + robot_duration_s(out_from, out.action.waypoints[:1], out.action.speed_mm_s, limits)
            arrive_s = approach.end_s
        new_times = {"entry": entry_s, "arrive": arrive_s, "rise": rise.start_s, "top": rise.end_s,
                     "down": plan.step("retract_down").end_s, "folded": out.start_s, "exit": exit_s,
                     "released": plan.step("release").end_s, "check": plan.step("check_attachment").end_s}
        # Tracking, only the entry and the rise are predicted ahead (the tracking moves carry the
        # stall-relative targets to whatever time each segment runs); the later times move in small
        # steps with the segment counts and do not change a target.
        keys = ("entry", "rise") if follow else tuple(times)
        change_s = max(abs(new_times[k] - times[k]) for k in keys)
        converged = predict_tips_at is None or change_s < _FIXED_POINT_TOL_S
        if converged:
            if follow and schedule == "overlapped":
                try:
                    plan = _tracked_overlap(targets, start, limits, constants, t0, name, info, predict, half_width)
                except TrackingError as error:
                    return Plan(name, (), start, t0, (str(error),), targets.envelope, info=info)
            break
        if follow:
            # The entry time maps onto itself with a slope of about −v_stall / v_robot (a later entry
            # is nearer for a cow coming towards the robot): a secant step settles it in a few rounds
            # where plain iteration oscillates.
            guess = dict(new_times)
            for key in keys:
                if previous is not None and abs(times[key] - previous[0][key]) > 1e-9:
                    slope = (new_times[key] - previous[1][key]) / (times[key] - previous[0][key])
                    slope = min(max(slope, -0.9), 0.5)  # at most a doubled step: never extrapolate far
                    guess[key] = times[key] + (new_times[key] - times[key]) / (1.0 - slope)
            previous = (times, new_times)
            new_times = guess
        times = new_times
    assert plan is not None
    if not converged:
        # The targets were predicted for times the plan no longer keeps: refuse rather than miss.
        return Plan(plan.name, (), start, t0, (
            f"rotary: predicting the targets at arrival did not settle in {_FIXED_POINT_ITERATIONS} rounds (the step "
            f"times still move by {change_s:.3f} s); the platform is too fast for this plan",), plan.envelope,
            info=dict(plan.info, refused_steps=plan.steps))
    plan = Plan(plan.name, plan.steps, plan.initial, plan.t0_s, plan.reasons, plan.envelope,
                plan.ceiling_flange_z_mm, dict(plan.info, key_times_s=times, half_width_mm=half_width,
                                               band=_band_text(limits, hock_width_mm, half_width)))
    if follow and workspace is not None and plan.steps:
        plan = _fit_stall_in_workspace(plan, workspace, teats, constants, limits, schedule=schedule, start=start,
                                       predict=predict, hock_width_mm=hock_width_mm)
    return refused_if_invalid(plan, workspace, constants, limits)


def _robot_y_extent_mm(plan: Plan) -> tuple[float, float]:
    ys = [float(pose[1, 3]) for s in plan.steps if isinstance(s.action, (RobotMove, RobotTrack))
          for pose in s.action.path]
    return min(ys), max(ys)


def _fit_stall_in_workspace(plan: Plan, workspace: Any, teats: NDArray, constants: EffectorConstants,
                            limits: MotionLimits, *, schedule: Schedule, start: DeviceState,
                            predict: Callable[[float], NDArray], hock_width_mm: float | None) -> Plan:
    """Keep a tracking plan inside the workspace's y limits (the platform carries the cow along y).

    Upstream (the side the stall comes from) beyond the limit: the stall is not yet in reach, so the
    application waits for it (a "wait_for_stall" step first, then the plan as made for the later
    start). Downstream beyond the limit: the stall would carry the robot out before the routine
    ends; the plan is refused with how much earlier (and how far upstream) it must start.
    """
    assert plan.envelope is not None
    t0 = plan.t0_s
    origins, _ = plan.envelope.frame_at([t0, t0 + 1.0])
    vy = float(origins[1, 1] - origins[0, 1])
    if abs(vy) < 1e-6:
        return plan
    y_min, y_max = float(workspace.y_min_mm), float(workspace.y_max_mm)
    wait_s, fitted = 0.0, plan
    for _ in range(4):
        lo, hi = _robot_y_extent_mm(fitted)
        upstream_over = hi - y_max if vy < 0 else y_min - lo
        downstream_over = y_min - lo if vy < 0 else hi - y_max
        limit_name = "y_min_mm" if vy < 0 else "y_max_mm"
        if downstream_over > 1e-6:
            reach = lo if vy < 0 else hi
            reasons = (
                f"rotary workspace: following the stall ({abs(vy):.0f} mm/s along y) carries the robot to y = {reach:.0f} mm, "
                f"{downstream_over:.0f} mm past the workspace limit {limit_name} = "
                f"{y_min if vy < 0 else y_max:.0f} mm before the routine ends; the application must start "
                f"{downstream_over / abs(vy) + wait_s:.1f} s earlier, with the stall {downstream_over + wait_s * abs(vy):.0f} mm "
                "further upstream",)
            if upstream_over > 1e-6:
                reasons += (f"rotary workspace: the routine spans more of y than the workspace has "
                            f"({hi - lo:.0f} mm for {y_max - y_min:.0f} mm)",)
            return Plan(plan.name, (), plan.initial, t0, reasons, plan.envelope,
                        info=dict(plan.info, refused_steps=fitted.steps))
        if upstream_over <= 1e-6:
            break
        wait_s += upstream_over / abs(vy) + 0.05
        fitted = plan_application(teats, constants, limits, schedule=schedule, start=start, t0_s=t0 + wait_s,
                                  predict_tips_at=predict, hock_width_mm=hock_width_mm)
        if not fitted.ok:
            return Plan(plan.name, (), plan.initial, t0, fitted.reasons, fitted.envelope, info=fitted.info)
    if wait_s <= 0:
        return plan
    wait = Step("wait_for_stall", "approaching", Wait("the stall is not in reach yet"), wait_s)
    steps = [wait] + [Step(s.name, s.phase, s.action, s.duration_s, s.after or ("wait_for_stall",), s.delay_s)
                      for s in fitted.steps]
    return Plan(fitted.name, resolve_start_times(steps, t0), fitted.initial, t0, (), fitted.envelope,
                fitted.ceiling_flange_z_mm, dict(fitted.info, wait_for_stall_s=wait_s))


# --------------------------------------------------------------------------------------
# The whole cycle and its figure of merit
# --------------------------------------------------------------------------------------


def plan_cycle(teats_robot_mm: ArrayLike, constants: EffectorConstants, limits: MotionLimits, *,
               schedule: Schedule = "overlapped", teats_known_s: float = 0.0, start: DeviceState | None = None,
               predict_tips_at: TipsPredictor | None = None, workspace: Any = None,
               hock_width_mm: float | None = None) -> Plan:
    """Retrieval + (wait for teats) + application, from clock time 0 (the stall arrives).

    overlapped: retrieval starts at 0 and the application at max(teats_known_s, retrieval end),
    with a "waiting_for_teats" step in between if the teats come later. sequential (Fig. 2.10):
    retrieval starts only when the teats are known.
    """
    check_planner_inputs(constants, limits)
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {', '.join(SCHEDULES)}, got {schedule!r}")
    known = as_finite_scalar("teats_known_s", teats_known_s)
    if known < 0:
        raise ValueError(f"teats_known_s: must be >= 0, got {known}")
    retrieval = plan_retrieval(constants, limits, start=start, t0_s=0.0 if schedule == "overlapped" else known)
    steps = list(retrieval.steps)
    app_t0 = retrieval.end_s
    if schedule == "sequential" and known > 0:
        # Fig. 2.10: nothing moves until the teats are known, then the cups are fetched.
        steps = [Step("wait_for_teats", "waiting_for_teats", Wait("teats not known yet"), known)] + [
            Step(s.name, s.phase, s.action, s.duration_s, s.after or ("wait_for_teats",), s.delay_s, s.start_s)
            for s in steps]
    if schedule == "overlapped" and known > retrieval.end_s:
        steps.append(Step("wait_for_teats", "waiting_for_teats", Wait("teats not known yet"), known - retrieval.end_s,
                          ("to_neutral",)))
        app_t0 = known
    application = plan_application(teats_robot_mm, constants, limits, schedule=schedule,
                                   start=retrieval.final_state(), t0_s=app_t0, predict_tips_at=predict_tips_at,
                                   workspace=workspace if predict_tips_at is not None else None,
                                   hock_width_mm=hock_width_mm)
    info = dict(application.info, teats_known_s=known, retrieval_s=retrieval.duration_s)
    name = f"cycle ({schedule})"
    if not application.ok:
        return Plan(name, (), retrieval.initial, 0.0, application.reasons, application.envelope, info=info)
    last = steps[-1].name
    app_steps = [Step(s.name, s.phase, s.action, s.duration_s, s.after or (last,), s.delay_s, s.start_s)
                 for s in application.steps]
    plan = Plan(name, resolve_start_times(steps + app_steps, 0.0), retrieval.initial, 0.0, (),
                application.envelope, application.ceiling_flange_z_mm, info)
    return refused_if_invalid(plan, workspace, constants, limits)


def cups_on_time_s(plan: Plan, teats_known_s: float) -> float:
    """From "teats known" to "cups released" (the end of the release step) — the issue's figure."""
    return plan.step("release").end_s - as_finite_scalar("teats_known_s", teats_known_s)
