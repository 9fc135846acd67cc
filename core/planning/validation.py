"""Whether a plan may run: `validate` and its checks.

`validate(plan, workspace, constants=..., limits=...)` refuses a plan, with the reasons, that
would command the robot outside its workspace box (every waypoint and tracking segment), send a
tracking segment before the previous one ends or faster than the fast limit, track a stall the
plan's legs band does not follow, let a tracking move stray out of the moving legs band (the band
moves with the predicted cow; the segments' rest-to-rest profiles are sampled against it),
raise the cups above the lowest tip + insertion (stroke − clearance) while under the cow, unfold the arms inside the legs band,
drive a joint outside its limits, run two steps on one device at once, or whose durations
are not those of the profiles.

`envelope_reasons` is the legs-band and ceiling part alone (the planner's search uses it on a window
of a candidate plan); the transfer-speed rule is core/planning/transfer.py.

Pure (core/): no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import EffectorConstants
from core.planning.envelope import envelope_violations, folded_front_extent_mm
from core.planning.limits import MotionLimits
from core.planning.model import LinearMove, Plan, RobotMove, RobotTrack, ServoMove, Step
from core.planning.sampling import motion_duration_s, sample_states, sample_times, track_segment_ends_s
from core.planning.transfer import transfer_reasons

__all__ = ["PlanCheck", "validate", "envelope_reasons", "refused_if_invalid"]

_TOL_S = 1e-6
_TOL_MM = 1e-6
_TOL_RAD = 1e-9


@dataclass(frozen=True)
class PlanCheck:
    ok: bool
    reasons: tuple[str, ...]

    def __bool__(self) -> bool:
        return self.ok


def _workspace_reason(workspace: Any, xyz: NDArray, where: str) -> str | None:
    for axis, value in zip("xyz", xyz):
        low, high = getattr(workspace, f"{axis}_min_mm"), getattr(workspace, f"{axis}_max_mm")
        if not value >= low - _TOL_MM:
            return f"{where}: robot target {axis} = {value:.1f} mm is below the workspace limit {axis}_min_mm = {low:.1f} mm"
        if not value <= high + _TOL_MM:
            return f"{where}: robot target {axis} = {value:.1f} mm is above the workspace limit {axis}_max_mm = {high:.1f} mm"
    return None


def envelope_reasons(plan: Plan, constants: EffectorConstants, limits: MotionLimits,
                     window_s: tuple[float, float] | None = None, margin_mm: float = 0.0,
                     along_margin_mm: float = 0.0) -> list[str]:
    """The legs-band and ceiling rules checked on the sampled robot and arm state along the plan.

    window_s: only sample clock times in [start, end] (the planner's search looks at the part it
    moves); margin_mm / along_margin_mm: narrow the envelope / lengthen the band by this much (the
    planner keeps margins so that the validator, sampling at other instants, still passes).
    """
    if plan.envelope is None and plan.ceiling_flange_z_mm is None:
        return []
    t = sample_times(plan, limits.envelope_sample_dt_s)
    if window_s is not None:
        t = t[(t >= window_s[0] - _TOL_S) & (t <= window_s[1] + _TOL_S)]
        if t.size == 0:
            return []
    T, x_L, theta = sample_states(plan, t, limits)
    reasons = []
    if plan.envelope is not None:
        bad, worst = envelope_violations(plan.envelope, constants, T, x_L, theta, margin_mm=margin_mm,
                                         along_margin_mm=along_margin_mm, times_s=t)
        if bad.any():
            i = int(np.argmax(bad))
            step = _step_at(plan, float(t[i]))
            tracking = any(isinstance(s.action, RobotTrack) and s.start_s - _TOL_S <= t[i] <= s.end_s + _TOL_S
                           for s in plan.steps)
            why = ("a tracking move lags or leads the moving legs by more than the slack" if tracking
                   else "the arms unfold too early, or the robot does not keep up with the moving legs"
                   if plan.envelope.moving else "the arms unfold too early")
            reasons.append(
                f"envelope: at t = {t[i]:.2f} s ({step}) a part of the effector is {worst[i]:.1f} mm outside "
                f"±{plan.envelope.half_width_mm:g} mm between the hind legs ({why}); "
                f"{int(bad.sum())} of {len(t)} samples violate it"
            )
    if plan.ceiling_flange_z_mm is not None and plan.envelope is not None:
        front = folded_front_extent_mm(constants)
        tips_x = np.einsum("nij,j->ni", T[:, :2, :3], [front, 0.0, 0.0]) + T[:, :2, 3]
        along, lateral = plan.envelope.along_lateral_at(tips_x[:, None, :], t)
        along = along[:, 0]
        # under her: in front of the legs band's rear edge and not wholly beside her (a platform that
        # has turned the cow can put the robot's side of the aisle "in front" of that edge)
        under = (along >= plan.envelope.s_from_mm) & (np.abs(lateral[:, 0]) < plan.envelope.outer_half_width_mm)
        high = under & (T[:, 2, 3] > plan.ceiling_flange_z_mm + _TOL_MM)
        if high.any():
            i = int(np.argmax(high))
            reasons.append(
                f"ceiling: at t = {t[i]:.2f} s ({_step_at(plan, float(t[i]))}) the flange is at z = {T[i, 2, 3]:.1f} mm "
                f"under the cow, above the {plan.ceiling_flange_z_mm:.1f} mm allowed (lowest tip + stroke − clearance)"
            )
    return reasons


def _step_at(plan: Plan, t: float) -> str:
    names = [s.name for s in plan.steps if s.start_s - _TOL_S <= t <= s.end_s + _TOL_S]
    return "during " + ", ".join(names) if names else "between steps"


def _track_reasons(plan: Plan, step: Step, a: RobotTrack, T_from: NDArray, workspace: Any,
                   limits: MotionLimits) -> list[str]:
    """A tracking move's own rules: one MOVEL at a time, in the box, no faster than the fast limit,
    and a stall whose motion the plan knows (its legs band moves)."""
    reasons = []
    if plan.envelope is None or not plan.envelope.moving:
        reasons.append(f"step {step.name!r}: a tracking move needs the stall's motion, but the plan's legs band "
                       "does not move (no rotary prediction)")
    previous_end = 0.0
    for k, ((start, end), seg) in enumerate(zip(track_segment_ends_s(T_from, a, limits), a.segments)):
        where = f"step {step.name!r} segment {k + 1}"
        if start < previous_end - _TOL_S:
            reasons.append(f"{where}: starts at +{start:.3f} s before segment {k} ends at +{previous_end:.3f} s "
                           "(the controller runs one move at a time)")
        previous_end = end
        reason = _workspace_reason(workspace, seg.T_robot_flange[:3, 3], where)
        if reason:
            reasons.append(reason)
        if seg.speed_mm_s > limits.robot_fast_speed_mm_s + _TOL_MM:
            reasons.append(f"{where}: speed {seg.speed_mm_s:.1f} mm/s exceeds the fast limit "
                           f"{limits.robot_fast_speed_mm_s:g} mm/s")
    return reasons


def validate(plan: Plan, workspace: Any, *, constants: EffectorConstants, limits: MotionLimits) -> PlanCheck:
    """Every reason the plan must not be run (empty when it may); see the module docstring."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")
    for attr in ("x_min_mm", "x_max_mm", "y_min_mm", "y_max_mm", "z_min_mm", "z_max_mm"):
        if not hasattr(workspace, attr):
            raise ValueError(f"workspace: expected a box with {attr} (core.workspace.Workspace)")
    reasons: list[str] = list(plan.reasons)
    names: dict[str, Step] = {}
    for step in plan.steps:
        if step.name in names:
            reasons.append(f"step {step.name!r}: the name is used twice")
        for pred in step.after:
            if pred not in names:
                reasons.append(f"step {step.name!r}: predecessor {pred!r} is not an earlier step")
            elif step.start_s < names[pred].end_s + step.delay_s - _TOL_S:
                reasons.append(f"step {step.name!r}: starts at {step.start_s:.3f} s before its predecessor "
                               f"{pred!r} ends at {names[pred].end_s:.3f} s (+ delay {step.delay_s:.3f} s)")
        if step.start_s < plan.t0_s - _TOL_S:
            reasons.append(f"step {step.name!r}: starts at {step.start_s:.3f} s, before the plan ({plan.t0_s:.3f} s)")
        names[step.name] = step

    ordered = sorted(plan.steps, key=lambda s: (s.start_s, s.end_s))
    busy: dict[str, Step] = {}
    for step in ordered:
        for device in step.devices:
            other = busy.get(device)
            if other is not None and step.start_s < other.end_s - _TOL_S:
                reasons.append(f"steps {other.name!r} and {step.name!r}: both use {device} at once "
                               f"({step.start_s:.3f} s < {other.end_s:.3f} s)")
            busy[device] = step

    T = np.array(plan.initial.T_robot_flange)
    x_L = np.array(plan.initial.x_L_mm)
    theta = np.array(plan.initial.theta_rad)
    for step in ordered:
        expected = motion_duration_s(step, (T, x_L, theta), limits)
        if expected is not None and abs(expected - step.duration_s) > 1e-6:
            reasons.append(f"step {step.name!r}: duration {step.duration_s:.4f} s is not the profile's {expected:.4f} s")
        a = step.action
        if isinstance(a, RobotMove):
            for k, pose in enumerate(a.path):
                where = f"step {step.name!r}" + (f" waypoint {k + 1}" if k < len(a.waypoints) else "")
                reason = _workspace_reason(workspace, pose[:3, 3], where)
                if reason:
                    reasons.append(reason)
            limit = {"fast": limits.robot_fast_speed_mm_s, "slow": limits.robot_slow_speed_mm_s,
                     "transfer": limits.robot_transfer_speed_mm_s}[a.speed]
            if a.speed_mm_s > limit + _TOL_MM:
                reasons.append(f"step {step.name!r}: speed {a.speed_mm_s:.1f} mm/s exceeds the {a.speed} limit {limit:g} mm/s")
            T = np.array(a.T_robot_flange)
        elif isinstance(a, RobotTrack):
            reasons += _track_reasons(plan, step, a, T, workspace, limits)
            T = np.array(a.T_robot_flange)
        elif isinstance(a, LinearMove):
            for n, arm in enumerate(constants.arms):
                value = float(a.targets_mm[n])
                if not arm.linear_min_mm - _TOL_MM <= value <= arm.linear_max_mm + _TOL_MM:
                    reasons.append(f"step {step.name!r}: arm {n + 1} linear target {value:.2f} mm is outside "
                                   f"[{arm.linear_min_mm:g}, {arm.linear_max_mm:g}] mm")
            x_L = np.array(a.targets_mm)
        elif isinstance(a, ServoMove):
            for n in a.axes:
                arm, value = constants.arms[n], float(a.targets_rad[n])
                if not arm.theta_min_rad - _TOL_RAD <= value <= arm.theta_max_rad + _TOL_RAD:
                    reasons.append(f"step {step.name!r}: arm {n + 1} angle {math.degrees(value):.2f}° is outside "
                                   f"[{math.degrees(arm.theta_min_rad):.1f}, {math.degrees(arm.theta_max_rad):.1f}]°")
                theta[n] = value
    if plan.steps:
        reasons += envelope_reasons(plan, constants, limits)
        reasons += transfer_reasons(plan, constants, limits)
    return PlanCheck(not reasons, tuple(reasons))


def refused_if_invalid(plan: Plan, workspace: Any, constants: EffectorConstants, limits: MotionLimits) -> Plan:
    """The plan if it may run (or no workspace is given); else the same plan with no steps and
    `validate`'s reasons (its steps kept in `info["refused_steps"]`)."""
    if workspace is None:
        return plan
    check = validate(plan, workspace, constants=constants, limits=limits)
    if check.ok:
        return plan
    return Plan(plan.name, (), plan.initial, plan.t0_s, check.reasons, plan.envelope, plan.ceiling_flange_z_mm,
                dict(plan.info, refused_steps=plan.steps or plan.info.get("refused_steps", ())))
