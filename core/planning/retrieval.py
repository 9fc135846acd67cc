"""Retrieval and park: the cups from the stand to neutral, and the robot from neutral to the park pose.

Retrieval (`plan_retrieval`) — runs while the teats are still being found (§1.5.3):
  the robot goes below the cup stand (sideways behind the cow first, then forwards beside her,
  so it never sweeps through a hind leg), rises slowly into contact with the four cups (arms folded,
  as the stand holds them), switches the vacuum pads on, lifts the cups out of the stand and
  takes them to the neutral position clear of the cow.

Park (`plan_park`) — after a job whose cups have all left the pads: to the stand's approach pose,
where the next retrieval starts with its slow rise into contact.

Moves away from the cow are of the "transfer" speed class where the zone rule allows it
(core/planning/transfer.py), else "fast".

Pure (core/): no I/O.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import EffectorConstants, flange_pose, folded_joints
from core.planning.limits import MotionLimits
from core.planning.model import DeviceState, Plan, RobotMove, SetOutputs, Step, resolve_start_times
from core.planning.poses import at_pose, folded_state, neutral_pose, park_pose, raised_pose, stand_contact_pose
from core.planning.step_builders import PAD_OUTPUTS, check_planner_inputs, linear_step, robot_step, servo_step
from core.planning.transfer import transfer_violations
from core.planning.validation import refused_if_invalid
from core.validation import as_finite_scalar

__all__ = ["plan_retrieval", "plan_park"]


def plan_retrieval(constants: EffectorConstants, limits: MotionLimits, *, start: DeviceState | None = None,
                   t0_s: float = 0.0, workspace: Any = None) -> Plan:
    """Pick the four cups from the stand and bring them to neutral (phase "retrieving").

    start: where the devices are (default: at neutral, arms folded). If the arms are not folded
    they fold first, together with the move to the stand. From the park pose (the stand's
    approach pose, `park_pose`) there is no move to the stand: the slow rise into contact is first.
    Moves away from the cow (to the stand and back, in the aisle beside her and behind her rear
    rail) are of the "transfer" class where the validator's zone rule allows it, else "fast"; the
    lift is slow for its first `stand_lift_slow_mm` (the cups sliding out of their holders), then fast.
    """
    check_planner_inputs(constants, limits)
    t0 = as_finite_scalar("t0_s", t0_s)
    start = start or folded_state(constants, neutral_pose(limits))
    x_home, th_home = folded_joints(constants)
    contact = stand_contact_pose(limits)
    below = park_pose(limits)
    lifted = raised_pose(contact, limits.stand_lift_mm)
    out_of_holders = raised_pose(contact, limits.stand_lift_slow_mm)
    steps: list[Step] = []
    fold_after: tuple[str, ...] = ()
    if np.any(np.abs(start.x_L_mm - x_home) > 1e-9):
        steps.append(linear_step("fold_linear", "retrieving", np.array(start.x_L_mm), x_home, limits))
        fold_after += ("fold_linear",)
    if np.any(np.abs(start.theta_rad - th_home) > 1e-12):
        steps.append(servo_step("fold_servos", "retrieving", np.array(start.theta_rad), th_home, (0, 1, 2, 3), limits))
        fold_after += ("fold_servos",)
    # Behind the cow first, then along x beside her: a straight diagonal from neutral to the stand
    # would sweep the effector through her hind leg (the validator refuses it).
    aisle_out = flange_pose([limits.neutral_xyz[0], lifted[1, 3], lifted[2, 3]], limits.stand_phi_rad)
    via_out = (aisle_out,) if contact[0, 3] > limits.neutral_xyz[0] else ()
    contact_after: tuple[str, ...] = fold_after
    if not at_pose(start.T_robot_flange, below):
        steps.append(_to_stand_step("to_stand", "retrieving", start.T_robot_flange, limits, "transfer"))
        contact_after = ("to_stand",) + fold_after
    steps += [
        robot_step("stand_contact", "retrieving", below if "to_stand" in contact_after else start.T_robot_flange,
                   contact, "slow", limits, after=contact_after),
        Step("pads_on", "retrieving", SetOutputs({name: True for name in PAD_OUTPUTS}), limits.vacuum_on_s,
             ("stand_contact",)),
        robot_step("lift_cups", "retrieving", contact, out_of_holders, "slow", limits, after=("pads_on",)),
    ]
    lift_from = out_of_holders
    if limits.stand_lift_mm - limits.stand_lift_slow_mm > 1e-9:
        steps.append(robot_step("lift_clear", "retrieving", out_of_holders, lifted, "fast", limits,
                                after=("lift_cups",)))
        lift_from = lifted
    steps.append(robot_step("to_neutral", "retrieving", lift_from, neutral_pose(limits), "transfer", limits,
                            waypoints=via_out, after=(steps[-1].name,)))
    plan = Plan("retrieval", resolve_start_times(steps, t0), start, t0, info={"schedule": "retrieval"})
    plan = _fast_where_transfer_refused(plan, constants, limits)
    return refused_if_invalid(plan, workspace, constants, limits)


def _to_stand_step(name: str, phase: str, T_from: NDArray, limits: MotionLimits, speed: str,
                   after: tuple[str, ...] = ()) -> Step:
    """From behind the cow (neutral) to the stand's approach pose: sideways behind her, then along x
    beside her, so the effector never sweeps through a hind leg."""
    below = park_pose(limits)
    aisle_in = flange_pose([limits.neutral_xyz[0], below[1, 3], below[2, 3]], limits.stand_phi_rad)
    via_in = (aisle_in,) if below[0, 3] > limits.neutral_xyz[0] and np.asarray(T_from)[0, 3] < below[0, 3] else ()
    return robot_step(name, phase, T_from, below, speed, limits, waypoints=via_in, after=after)


def _fast_where_transfer_refused(plan: Plan, constants: EffectorConstants, limits: MotionLimits) -> Plan:
    """Every transfer-class move the zone rule refuses becomes a fast one (same path, re-timed)."""
    refused = transfer_violations(plan, constants, limits)
    if not refused:
        return plan
    steps = []
    T = np.array(plan.initial.T_robot_flange)
    for step in plan.steps:  # in plan order: each robot move's duration from the previous robot target
        a = step.action
        if isinstance(a, RobotMove) and step.name in refused:
            step = robot_step(step.name, step.phase, T, a.T_robot_flange, "fast", limits, waypoints=a.waypoints,
                              after=step.after, delay_s=step.delay_s)
        if isinstance(a, RobotMove):
            T = np.array(a.T_robot_flange)
        steps.append(step)
    return Plan(plan.name, resolve_start_times(steps, plan.t0_s), plan.initial, plan.t0_s, plan.reasons, plan.envelope,
                plan.ceiling_flange_z_mm, plan.info)


def plan_park(constants: EffectorConstants, limits: MotionLimits, *, start: DeviceState | None = None,
              t0_s: float = 0.0, workspace: Any = None) -> Plan:
    """After a job whose cups have all left the pads: from where the devices are (neutral, arms
    folded) to the park pose below the stand (phase "retracting"), at the transfer speed where the
    zone rule allows. Off the cups-on path: the robot is idle while the platform brings the next cow,
    and the next retrieval then starts with the rise into contact instead of the 4 s move to the stand.
    Already parked: a plan with no steps and no reasons.
    """
    check_planner_inputs(constants, limits)
    t0 = as_finite_scalar("t0_s", t0_s)
    start = start or folded_state(constants, neutral_pose(limits))
    x_home, th_home = folded_joints(constants)
    if np.any(np.abs(start.x_L_mm - x_home) > 1e-6) or np.any(np.abs(start.theta_rad - th_home) > 1e-6):
        return Plan("park", (), start, t0, ("park: the arms are not folded; fold them before parking",))
    if at_pose(start.T_robot_flange, park_pose(limits)):
        return Plan("park", (), start, t0, info={"schedule": "park"})
    steps = [_to_stand_step("to_park", "retracting", start.T_robot_flange, limits, "transfer")]
    plan = Plan("park", resolve_start_times(steps, t0), start, t0, info={"schedule": "park"})
    plan = _fast_where_transfer_refused(plan, constants, limits)
    return refused_if_invalid(plan, workspace, constants, limits)
