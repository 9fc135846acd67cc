"""The mothership routine as a plan (thesis §1.5.3, §2.2.1, Fig. 2.10).

Retrieval (`plan_retrieval`) — runs while the teats are still being found (§1.5.3):
  the robot goes below the cup stand (sideways behind the cow first, then forwards beside her,
  so it never sweeps through a hind leg), rises slowly into contact with the four cups (arms folded,
  as the stand holds them), switches the vacuum pads on, lifts the cups out of the stand and
  takes them to the neutral position clear of the cow.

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
the legs again (`_tracking_steps`):

  approach       RobotMove, fast: to the entry pose behind the legs band, where the gap will be
                 when the robot gets there (via a point 200 mm further back on the cow's centreline
                 if the straight line would cut through a cow the platform has turned);
  enter          RobotTrack: forwards between the legs to under the udder, `track_speed_mm_s`
                 relative to the cow (faster for a cow whose own hock width gives a wider band);
  hold_positioning  RobotTrack: stay under the udder while the arms finish (if they are not done);
  rise           RobotTrack: up by the stroke at the slow speed relative to the cow;
  hold_release   RobotTrack: stay while the pads vent and the attachment is checked;
  retract_down   RobotTrack: down by the stroke; hold_fold: stay while the arms fold;
  leave          RobotTrack: back out between the legs to the exit behind the band;
  retract_out    RobotMove, fast: straight back to the neutral distance, then to neutral.

The stall frame is the legs band's motion (`LegsEnvelope.T_robot_stall(t)`: the predicted cow's
centroid and centreline, keyframes every 0.2 s, identity at the predicted arrival). A tracking step
is uniform in the stall frame; it is cut into n equal segments of at most `track_segment_s`, each
ending where the stall will have carried its stall-relative pose at the segment's end, each with
the speed that makes its trapezoid last exactly its share.

How well rest-to-rest segments track (the robot protocol has no conveyor tracking: every MOVEL
starts and ends at rest, one at a time). Around each rest point the robot falls behind the
uniformly moving target by v²/2a and then overtakes it by as much, v the robot's speed: sideways
≈ v_stall·v / 2a, independent of the segment length. At 0.1 m/s, 1000 mm/s² and 80 mm/s relative
(v ≈ 128 mm/s) that is ≈ 6.4 mm sideways (≈ 9–10 mm in total, `tracking_lag_mm`); the folded cups
have ≈ 7.9 mm inside the worst-case ±57.5 mm band, so ≈ 1.5 mm remain — a MOVEL sent δ late
costs v_stall·δ more (1 mm per 10 ms), so the worst-case band tolerates ≈ 5 ms per segment. A
cow's own hock width (Table 2.1 mean 184 mm: ±87 mm) leaves ≈ 37 mm and tolerates > 50 ms; it
also lets the planner track at up to `track_speed_max_mm_s`. The validator proves every plan by
sampling the segments' profiles against the moving band; a rest-to-rest single entry (the old
design) lagged ≈ 12 mm and is refused.

Workspace: the platform carries the robot along y while it tracks (enter + leave ≈ 2 × 525 mm
at the tracking speed: ≈ 2.2 m of y at 0.1 m/s). With a workspace, `plan_application` waits
(a "wait_for_stall" Wait step first) while the stall is still upstream out of reach, and refuses,
saying how many seconds earlier (how far further upstream) it must start, when the platform would
carry the robot past the downstream limit before the routine ends.

EXECUTING A RobotTrack (server/executor): for each `TrackSegment` k in order —
  1. wait until clock time step_start + segment.start_offset_s (step_start: when the step began)
     AND until the previous segment's EVT DONE (one move at a time; never send early: the
     controller answers ERR BUSY);
  2. send `MOVEL id x y z rx ry rz v` to segment.T_robot_flange (drivers.robot `move_linear`)
     with v = segment.speed_mm_s — or, if the send is late by δ > 1 ms, the speed that still
     ends at the planned end: `core.planning.durations.speed_for_duration(length, planned_end − now,
     limits.robot_acceleration_mm_s2, limits.robot_fast_speed_mm_s)` with length
     `robot_segment_length_mm(previous pose, T_robot_flange, limits.robot_rotation_radius_mm)`,
     planned_end = step_start + start_offset_s + the segment's profile duration
     (`core.planning.sampling.track_segment_ends_s`); if that is None (cannot catch up), abort the job
     and retract (lateness must not accumulate: each 10 ms costs 1 mm of a ~1.5 mm margin);
  3. check every segment pose against the guard (workspace, ceiling) before the step starts,
     exactly as a RobotMove's path;
  4. the step ends when the last segment's EVT DONE arrives (planned: step.end_s).
  The "rise" step is a RobotTrack now: apply the last-look shift to every segment of it. A
  segment's `T_stall_flange` at `stall_time_s` is the same target relative to the stall: an
  executor with a live stall pose may send T_robot_stall_live(stall_time_s) @ T_stall_flange
  instead of the prediction. Until the executor does all this it must refuse a plan with a
  RobotTrack (today an unknown action falls through `_step_thread` and silently does nothing).

The arms' start delays are frozen after `_FREEZE_DELAYS_AFTER` rounds of the arrival-time fixed
point in the static/predicted-only case (the envelope search is discontinuous in the targets and
would otherwise oscillate); tracking, the search runs once on the settled times. A prediction
that still does not settle is refused with the reason.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants, cup_positions_robot, flange_pose, folded_joints
from core.motion_profile import TrapezoidalProfile
from core.placement import FRONT_PAIR, REAR_PAIR, Placement, centreline_phi_rad, plan_placement
from core.planning.durations import (
    linear_move_duration_s,
    rotation_angle_rad,
    segment_length_mm,
    servo_move_duration_s,
    speed_for_duration,
)
from core.planning.envelope import (
    LegsEnvelope,
    effector_parts_flange,
    envelope_violations,
    folded_front_extent_mm,
    legs_envelope,
)
from core.planning.limits import MotionLimits
from core.planning.model import (
    CheckAttachment,
    DeviceState,
    LinearMove,
    Plan,
    RobotMove,
    RobotTrack,
    ServoMove,
    SetOutputs,
    Step,
    TrackSegment,
    Wait,
    resolve_start_times,
)
from core.planning.sampling import sample_states, sample_times, track_segment_ends_s
from core.planning.transfer import transfer_violations
from core.planning.validation import envelope_reasons, validate
from core.validation import as_array, as_finite_scalar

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
PAD_OUTPUTS = ("vacuum_pad_1", "vacuum_pad_2", "vacuum_pad_3", "vacuum_pad_4")
TipsPredictor = Callable[[float], ArrayLike]

_SEARCH_RESOLUTION_S = 0.04
# The search keeps the arms this far inside the envelope (and the band longer by the distance a
# part moves between samples), so that the validator, sampling the plan at other instants (a
# cycle starts its grid at retrieval), never finds a sliver outside.
_SEARCH_MARGIN_MM = 1.0
_FIXED_POINT_ITERATIONS = 12
_FREEZE_DELAYS_AFTER = 3
_FIXED_POINT_TOL_S = 1e-3
# On a moving platform the legs band is carried with the predicted cow over this horizon.
_TRACK_HORIZON_S = 40.0
_TRACK_STEP_S = 0.2


# --------------------------------------------------------------------------------------
# Fixed poses
# --------------------------------------------------------------------------------------


def neutral_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange of the neutral position (config [neutral])."""
    return flange_pose(limits.neutral_xyz, limits.neutral_phi_rad)


def stand_contact_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange in contact with the cups on the stand (config [stand])."""
    return flange_pose(limits.stand_contact_xyz, limits.stand_phi_rad)


def park_pose(limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 4) T_robot_flange where the robot waits between jobs with `park_at_stand`: the stand's
    approach pose, `stand_approach_below_mm` below the contact, where every retrieval begins its
    slow rise into contact (config [park])."""
    return _raised(stand_contact_pose(limits), -limits.stand_approach_below_mm)


def park_state(constants: EffectorConstants, limits: MotionLimits) -> DeviceState:
    """The devices parked: at `park_pose`, arms folded (the state a job starts from after the last one parked)."""
    return folded_state(constants, park_pose(limits))


def _at_pose(T: ArrayLike, target: NDArray[np.float64], tol_mm: float = 0.5, tol_rad: float = 1e-3) -> bool:
    A = np.asarray(T, float)
    return (float(np.linalg.norm(A[:3, 3] - target[:3, 3])) <= tol_mm
            and rotation_angle_rad(A, target) <= tol_rad)


def stand_openings_robot(constants: EffectorConstants, limits: MotionLimits) -> NDArray[np.float64]:
    """(4, 3) where the cup openings stand on the stand: the folded cups at the contact pose.

    The simulated world's stand must hold its cups here for the retrieval to pick them up.
    """
    x_L, theta = folded_joints(constants)
    return cup_positions_robot(constants, stand_contact_pose(limits), x_L, theta)


def folded_state(constants: EffectorConstants, T_robot_flange: ArrayLike) -> DeviceState:
    x_L, theta = folded_joints(constants)
    return DeviceState(np.asarray(T_robot_flange, float), x_L, theta)


def _raised(T: NDArray[np.float64], dz_mm: float) -> NDArray[np.float64]:
    out = np.array(T, float)
    out[2, 3] += dz_mm
    return out


# --------------------------------------------------------------------------------------
# Step helpers: durations from the profiles
# --------------------------------------------------------------------------------------


def _robot_duration(T_from: NDArray, path: tuple[NDArray, ...], speed_mm_s: float, limits: MotionLimits) -> float:
    total, current = 0.0, T_from
    for pose in path:
        length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
        total += TrapezoidalProfile(length, speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
        current = pose
    return total


def _robot_step(name: str, phase: str, T_from: NDArray, target: NDArray, speed: str, limits: MotionLimits, *,
                waypoints: tuple[NDArray, ...] = (), after: tuple[str, ...] = (), delay_s: float = 0.0,
                speed_mm_s: float | None = None) -> Step:
    """A straight-line robot move (through `waypoints`) of the class `speed`: "fast", "slow", or
    "transfer" (only wholly outside the cow's zone; the validator checks it, core/planning/transfer.py)."""
    v = speed_mm_s if speed_mm_s is not None else {
        "fast": limits.robot_fast_speed_mm_s, "slow": limits.robot_slow_speed_mm_s,
        "transfer": limits.robot_transfer_speed_mm_s}[speed]
    move = RobotMove(target, speed, v, waypoints)  # type: ignore[arg-type]
    return Step(name, phase, move, _robot_duration(T_from, move.path, v, limits), after, delay_s)  # type: ignore[arg-type]


def _linear_step(name: str, phase: str, x_from: NDArray, x_to: NDArray, limits: MotionLimits, *,
                 after: tuple[str, ...] = (), delay_s: float = 0.0) -> Step:
    duration = linear_move_duration_s(x_from, x_to, limits.linear_speed_mm_s, limits.linear_acceleration_mm_s2)
    return Step(name, phase, LinearMove(x_to), duration, after, delay_s)  # type: ignore[arg-type]


def _servo_step(name: str, phase: str, th_from: NDArray, th_to: NDArray, axes: tuple[int, ...], limits: MotionLimits,
                *, after: tuple[str, ...] = (), delay_s: float = 0.0) -> Step:
    idx = list(axes)
    duration = servo_move_duration_s(th_from[idx], th_to[idx], limits.servo_speed_rad_s, limits.servo_acceleration_rad_s2)
    targets = np.array(th_from, float)
    targets[idx] = th_to[idx]
    return Step(name, phase, ServoMove(targets, axes), duration, after, delay_s)  # type: ignore[arg-type]


def _positioning_steps(schedule: str, x_from: NDArray, x_to: NDArray, th_from: NDArray, th_to: NDArray,
                       limits: MotionLimits, *, after: str, delays: dict[str, float]) -> tuple[list[Step], tuple[str, ...]]:
    """Each arm to its target: the linear axes and the servos (phase "positioning"), and the names
    of the steps the rise must wait for.

    sequential (Fig. 2.10): the linear axes once the robot move `after` ends, then all four servos.
    overlapped: the linear axes, the front servos 2/4 and the rear servos 1/3 each `delays["linear"]`,
    `delays["front"]`, `delays["rear"]` after the plan's start (found by the envelope search).
    """
    if schedule == "sequential":
        steps = [
            _linear_step("position_linear", "positioning", x_from, x_to, limits, after=(after,)),
            _servo_step("position_servos", "positioning", th_from, th_to, (0, 1, 2, 3), limits,
                        after=("position_linear",)),
        ]
        return steps, ("position_servos",)
    steps = [
        _linear_step("position_linear", "positioning", x_from, x_to, limits, delay_s=delays["linear"]),
        _servo_step("position_servos_front", "positioning", th_from, th_to, tuple(FRONT_PAIR), limits,
                    delay_s=delays["front"]),
        _servo_step("position_servos_rear", "positioning", th_from, th_to, tuple(REAR_PAIR), limits,
                    delay_s=delays["rear"]),
    ]
    return steps, ("position_linear", "position_servos_front", "position_servos_rear")


def _folding_steps(schedule: str, x_from: NDArray, th_from: NDArray, constants: EffectorConstants,
                   limits: MotionLimits) -> list[Step]:
    """The arms folded after "retract_down" (phase "retracting"), in the reverse order of positioning:
    servos first, so a rear cup swung out sideways is never pulled back into the legs band by its
    linear axis (the validator refuses that order); the linear axes after the servos (sequential)
    or with them (overlapped)."""
    x_home, th_home = folded_joints(constants)
    return [
        _servo_step("fold_servos", "retracting", th_from, th_home, (0, 1, 2, 3), limits, after=("retract_down",)),
        _linear_step("fold_linear", "retracting", x_from, x_home, limits,
                     after=("fold_servos",) if schedule == "sequential" else ("retract_down",)),
    ]


def _check_inputs(constants: Any, limits: Any) -> None:
    if not isinstance(constants, EffectorConstants):
        raise ValueError(f"constants: expected EffectorConstants, got {type(constants).__name__}")
    if not isinstance(limits, MotionLimits):
        raise ValueError(f"limits: expected MotionLimits, got {type(limits).__name__}")


# --------------------------------------------------------------------------------------
# Retrieval
# --------------------------------------------------------------------------------------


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
    _check_inputs(constants, limits)
    t0 = as_finite_scalar("t0_s", t0_s)
    start = start or folded_state(constants, neutral_pose(limits))
    x_home, th_home = folded_joints(constants)
    contact = stand_contact_pose(limits)
    below = park_pose(limits)
    lifted = _raised(contact, limits.stand_lift_mm)
    out_of_holders = _raised(contact, limits.stand_lift_slow_mm)
    steps: list[Step] = []
    fold_after: tuple[str, ...] = ()
    if np.any(np.abs(start.x_L_mm - x_home) > 1e-9):
        steps.append(_linear_step("fold_linear", "retrieving", np.array(start.x_L_mm), x_home, limits))
        fold_after += ("fold_linear",)
    if np.any(np.abs(start.theta_rad - th_home) > 1e-12):
        steps.append(_servo_step("fold_servos", "retrieving", np.array(start.theta_rad), th_home, (0, 1, 2, 3), limits))
        fold_after += ("fold_servos",)
    # Behind the cow first, then along x beside her: a straight diagonal from neutral to the stand
    # would sweep the effector through her hind leg (the validator refuses it).
    aisle_out = flange_pose([limits.neutral_xyz[0], lifted[1, 3], lifted[2, 3]], limits.stand_phi_rad)
    via_out = (aisle_out,) if contact[0, 3] > limits.neutral_xyz[0] else ()
    contact_after: tuple[str, ...] = fold_after
    if not _at_pose(start.T_robot_flange, below):
        steps.append(_to_stand_step("to_stand", "retrieving", start.T_robot_flange, limits, "transfer"))
        contact_after = ("to_stand",) + fold_after
    steps += [
        _robot_step("stand_contact", "retrieving", below if "to_stand" in contact_after else start.T_robot_flange,
                    contact, "slow", limits, after=contact_after),
        Step("pads_on", "retrieving", SetOutputs({name: True for name in PAD_OUTPUTS}), limits.vacuum_on_s,
             ("stand_contact",)),
        _robot_step("lift_cups", "retrieving", contact, out_of_holders, "slow", limits, after=("pads_on",)),
    ]
    lift_from = out_of_holders
    if limits.stand_lift_mm - limits.stand_lift_slow_mm > 1e-9:
        steps.append(_robot_step("lift_clear", "retrieving", out_of_holders, lifted, "fast", limits,
                                 after=("lift_cups",)))
        lift_from = lifted
    steps.append(_robot_step("to_neutral", "retrieving", lift_from, neutral_pose(limits), "transfer", limits,
                             waypoints=via_out, after=(steps[-1].name,)))
    plan = Plan("retrieval", resolve_start_times(steps, t0), start, t0, info={"schedule": "retrieval"})
    plan = _fast_where_transfer_refused(plan, constants, limits)
    return _refuse_if_invalid(plan, workspace, constants, limits)


def _to_stand_step(name: str, phase: str, T_from: NDArray, limits: MotionLimits, speed: str,
                   after: tuple[str, ...] = ()) -> Step:
    """From behind the cow (neutral) to the stand's approach pose: sideways behind her, then along x
    beside her, so the effector never sweeps through a hind leg."""
    below = park_pose(limits)
    aisle_in = flange_pose([limits.neutral_xyz[0], below[1, 3], below[2, 3]], limits.stand_phi_rad)
    via_in = (aisle_in,) if below[0, 3] > limits.neutral_xyz[0] and np.asarray(T_from)[0, 3] < below[0, 3] else ()
    return _robot_step(name, phase, T_from, below, speed, limits, waypoints=via_in, after=after)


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
            step = _robot_step(step.name, step.phase, T, a.T_robot_flange, "fast", limits, waypoints=a.waypoints,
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
    _check_inputs(constants, limits)
    t0 = as_finite_scalar("t0_s", t0_s)
    start = start or folded_state(constants, neutral_pose(limits))
    x_home, th_home = folded_joints(constants)
    if np.any(np.abs(start.x_L_mm - x_home) > 1e-6) or np.any(np.abs(start.theta_rad - th_home) > 1e-6):
        return Plan("park", (), start, t0, ("park: the arms are not folded; fold them before parking",))
    if _at_pose(start.T_robot_flange, park_pose(limits)):
        return Plan("park", (), start, t0, info={"schedule": "park"})
    steps = [_to_stand_step("to_park", "retracting", start.T_robot_flange, limits, "transfer")]
    plan = Plan("park", resolve_start_times(steps, t0), start, t0, info={"schedule": "park"})
    plan = _fast_where_transfer_refused(plan, constants, limits)
    return _refuse_if_invalid(plan, workspace, constants, limits)


def _refuse_if_invalid(plan: Plan, workspace: Any, constants: EffectorConstants, limits: MotionLimits) -> Plan:
    if workspace is None:
        return plan
    check = validate(plan, workspace, constants=constants, limits=limits)
    if check.ok:
        return plan
    return Plan(plan.name, (), plan.initial, plan.t0_s, check.reasons, plan.envelope, plan.ceiling_flange_z_mm,
                dict(plan.info, refused_steps=plan.steps or plan.info.get("refused_steps", ())))


# --------------------------------------------------------------------------------------
# Application
# --------------------------------------------------------------------------------------


def _entry_pose(placement: Placement, envelope: LegsEnvelope, constants: EffectorConstants,
                limits: MotionLimits) -> NDArray[np.float64]:
    """Behind the legs band on the approach line, at the placement's height and yaw."""
    T = placement.T_robot_flange
    along, lateral = envelope.along_lateral(T[:2, 3])
    entry_along = envelope.s_from_mm - limits.entry_margin_mm - folded_front_extent_mm(constants)
    entry_along = min(float(entry_along), float(along))
    xy = envelope.point_at(entry_along, float(lateral))
    return flange_pose([xy[0], xy[1], T[2, 3]], placement.phi_rad)


class _Targets:
    """Everything that depends on the teats: placements at the key times, envelope, entry."""

    def __init__(self, predict: Callable[[float], NDArray], times: dict[str, float], constants: EffectorConstants,
                 limits: MotionLimits, follow: bool, half_width_mm: float) -> None:
        self.times = dict(times)
        self.tips = {key: predict(t) for key, t in times.items()}
        self.arrive_s = times["arrive"]
        self.placements = {key: plan_placement(tips, constants, clearance_mm=limits.clearance_mm)
                           for key, tips in self.tips.items()}
        self.arrive = self.placements["arrive"]
        # The arms are set for the teats as they are when the cups come up.
        self.arms = self.placements["rise"] if follow else self.arrive
        self.envelope = legs_envelope(
            self.tips["arrive"], self.arrive.phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        # The entry point is where the gap between the legs is when the robot gets there.
        entry_envelope = legs_envelope(
            self.tips["entry"], self.placements["entry"].phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        self.entry = _entry_pose(self.placements["entry"], entry_envelope, constants, limits)
        exit_envelope = legs_envelope(
            self.tips["exit"], self.placements["exit"].phi_rad, half_width_mm=half_width_mm,
            legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
            legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
            outer_half_width_mm=limits.legs_outer_half_width_mm)
        self.exit = _entry_pose(self.placements["exit"], exit_envelope, constants, limits)
        self.follow = follow

    def track_envelope(self, predict: Callable[[float], NDArray], t0: float) -> None:
        """Carry the legs band with the predicted cow (a moving platform), keyframes every 0.2 s."""
        times = t0 + np.arange(0.0, _TRACK_HORIZON_S + 1e-9, _TRACK_STEP_S)
        origins, phis = [], []
        for t in times:
            tips = predict(float(t))
            origins.append(tips[:, :2].mean(axis=0))
            phis.append(centreline_phi_rad(tips))
        self.envelope = self.envelope.with_track(times, origins, phis)


class TrackingError(ValueError):
    """A tracking move that the robot cannot make rest to rest within the limits (the reason)."""


def _pose_between(A: NDArray, B: NDArray, u: float) -> NDArray[np.float64]:
    """Position linear and yaw linear between two yaw-only poses (the planner's poses)."""
    yaw_a = math.atan2(A[1, 0], A[0, 0])
    yaw = yaw_a + u * math.remainder(math.atan2(B[1, 0], B[0, 0]) - yaw_a, 2.0 * math.pi)
    # flange_pose(position, yaw) without its input checks (both poses are the planner's own)
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    T[:3, 3] = A[:3, 3] + u * (B[:3, 3] - A[:3, 3])
    return T


def _track_step(name: str, phase: str, T_from: NDArray, t_start: float, Q_to: NDArray, envelope: LegsEnvelope,
                limits: MotionLimits, *, relative_speed_mm_s: float = 0.0, min_duration_s: float = 0.0,
                after: tuple[str, ...] = ()) -> Step:
    """A `RobotTrack` from the robot pose T_from (at rest at clock time t_start) to the stall-relative
    pose Q_to, moving relative to the stall at `relative_speed_mm_s` (0: hold, for `min_duration_s`).

    The stall-relative path is uniform in time over D = max(min_duration_s, length / speed); it is
    cut into n equal segments of at most `track_segment_s`, each ending where the stall will have
    carried its stall-relative point at the segment's end, with the speed that makes its rest-to-rest
    trapezoid last exactly D / n. A segment too short for a trapezoid at the robot's acceleration
    (D / n < 2·sqrt(length / a)) lengthens the step.
    """
    M = envelope.T_robot_stall
    Q_from = np.linalg.solve(M([t_start])[0], T_from)
    length_rel = segment_length_mm(Q_from, Q_to, limits.robot_rotation_radius_mm)
    D = float(min_duration_s)
    if relative_speed_mm_s > 0:
        D = max(D, length_rel / relative_speed_mm_s)
    a = limits.robot_acceleration_mm_s2

    def chain(n: int, D: float) -> list[TrackSegment] | None:
        tau = D / n
        segments, current = [], np.array(T_from)
        stall = M(t_start + tau * np.arange(1, n + 1))  # (n, 4, 4): one call, not n
        for k in range(1, n + 1):
            t_k = t_start + k * tau
            Q_k = _pose_between(Q_from, Q_to, k / n)
            P_k = stall[k - 1] @ Q_k
            length = segment_length_mm(current, P_k, limits.robot_rotation_radius_mm)
            speed = limits.robot_fast_speed_mm_s
            if length > 1e-9:
                solved = speed_for_duration(length, tau, a, limits.robot_fast_speed_mm_s) if tau > 0 else None
                if solved is None:
                    return None
                speed = solved
            segments.append(TrackSegment(P_k, speed, (k - 1) * tau, Q_k, t_k))
            current = P_k
        return segments

    # Fewer, longer segments before a longer step: a rest-to-rest segment's excursion from the
    # stall-relative path (≈ v²/2a at robot speed v) does not depend on its length, only on v; the
    # length limit keeps the chords close to the platform's arc and the yaw in step.
    segments = None
    for _ in range(40):
        for n in range(max(1, math.ceil(D / limits.track_segment_s - 1e-9)), 0, -1):
            segments = chain(n, D)
            if segments is not None:
                break
        if segments is not None:
            break
        D = max(D * 1.1, D + 0.02)
    if segments is None:
        raise TrackingError(f"rotary: step {name!r} cannot follow the stall rest to rest within the robot's "
                            f"{limits.robot_fast_speed_mm_s:g} mm/s and {a:g} mm/s² (the stall is too fast)")
    move = RobotTrack(tuple(segments), relative_speed_mm_s)
    ends = track_segment_ends_s(np.asarray(T_from, float), move, limits)
    return Step(name, phase, move, ends[-1][1], after)  # type: ignore[arg-type]


def _folded_half_width_mm(constants: EffectorConstants) -> float:
    """How far the folded effector reaches sideways of the flange axis, cup radius included."""
    x_L, theta = folded_joints(constants)
    points, radii = effector_parts_flange(constants, x_L, theta)
    return float(np.max(np.abs(points[0, :, 1]) + radii))


def _track_speed_mm_s(envelope: LegsEnvelope, limits: MotionLimits, t0: float,
                      constants: EffectorConstants | None = None) -> float:
    """Relative speed of the tracked entry, exit and lowering: `track_speed_mm_s` for the worst-case
    band, faster for a cow whose own band is wider. A rest-to-rest segment at robot speed v strays
    ≈ v_stall·v / 2a sideways from the stall-relative path, so each mm of extra half-width buys
    2a / v_stall mm/s, up to `track_speed_max_mm_s` (the validator still proves the plan)."""
    origins, _ = envelope.frame_at([t0, t0 + 1.0])
    v_stall = float(np.linalg.norm(origins[1] - origins[0]))
    extra = envelope.half_width_mm - limits.envelope_half_width_mm
    if v_stall < 1e-6:
        return limits.track_speed_max_mm_s
    if constants is not None:
        # Even holding still under the cow, each rest-to-rest segment strays v_stall² / 2a.
        slack = envelope.half_width_mm - _folded_half_width_mm(constants)
        least = v_stall ** 2 / (2.0 * limits.robot_acceleration_mm_s2)
        if slack < least + 1.0:
            raise TrackingError(
                f"rotary: the band between this cow's legs (±{envelope.half_width_mm:g} mm) leaves {slack:.1f} mm beside "
                f"the folded effector, less than the {least:.1f} mm (+ 1 mm) a rest-to-rest tracking move strays at "
                f"{v_stall:.0f} mm/s; she cannot be tracked at this platform speed")
    u = limits.track_speed_mm_s + 2.0 * limits.robot_acceleration_mm_s2 * extra / v_stall
    return float(np.clip(u, 0.25 * limits.track_speed_mm_s, max(limits.track_speed_max_mm_s, limits.track_speed_mm_s)))


_PRE_ENTRY_BACK_MM = 200.0


def _approach_to_entry(start: DeviceState, entry: NDArray, envelope: LegsEnvelope, constants: EffectorConstants,
                       limits: MotionLimits, t0: float) -> Step:
    """The fast move to the entry behind the legs; if the straight line would cut through the band
    (a platform that has turned the cow coming at her from the side), via a point further back on
    her centreline, so the last leg runs straight in behind her."""
    direct = _robot_step("approach", "approaching", start.T_robot_flange, entry, "fast", limits)
    probe = Plan("probe", resolve_start_times([direct], t0), start, t0, envelope=envelope)
    if not envelope_reasons(probe, constants, limits):
        return direct
    back = np.array(entry)
    back[:2, 3] -= _PRE_ENTRY_BACK_MM * envelope.axis_at(probe.steps[0].end_s)
    return _robot_step("approach", "approaching", start.T_robot_flange, entry, "fast", limits, waypoints=(back,))


def _tracking_steps(targets: _Targets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants,
                    schedule: str, delays: dict[str, float], t0: float) -> tuple[Step, ...]:
    """The application on a moving platform: approach (a fast move to the entry behind the legs, as
    the gap will be when the robot gets there), then tracking moves relative to the stall — enter,
    hold while the arms finish, rise, hold through the release and the check, lower, hold while
    the arms fold, leave to behind the legs — and a fast move back to neutral."""
    env = targets.envelope
    x_target, th_target = targets.arms.x_L_mm, targets.arms.theta_rad
    x_from, th_from = np.array(start.x_L_mm), np.array(start.theta_rad)
    stroke, u = limits.stroke_mm, _track_speed_mm_s(env, limits, t0, constants)

    def stall_pose(T: NDArray, t: float) -> NDArray[np.float64]:
        return np.linalg.solve(env.T_robot_stall([t])[0], T)

    Q_under = stall_pose(targets.placements["rise"].T_robot_flange, targets.times["rise"])
    Q_top = _raised(Q_under, stroke)
    entry = targets.entry
    steps: list[Step] = [_approach_to_entry(start, entry, env, constants, limits, t0)]

    def last(name: str) -> Step:
        return next(s for s in resolve_start_times(steps, t0) if s.name == name)

    def track(name: str, phase: str, after: tuple[str, ...], Q_to: NDArray, **kw: Any) -> Step:
        resolved = resolve_start_times(steps, t0)
        ends = {s.name: s.end_s for s in resolved}
        t_start = max([t0] + [ends[a] for a in after])
        T_from = next(s.action.T_robot_flange for s in reversed(resolved)
                      if isinstance(s.action, (RobotMove, RobotTrack)))
        step = _track_step(name, phase, T_from, t_start, Q_to, env, limits, after=after, **kw)
        steps.append(step)
        return step

    Q_entry = stall_pose(entry, last("approach").end_s)
    track("enter", "approaching", ("approach",), Q_under, relative_speed_mm_s=u)
    positioning, arms_done = _positioning_steps(schedule, x_from, x_target, th_from, th_target, limits,
                                                after="enter", delays=delays)
    steps += positioning
    resolved = resolve_start_times(steps, t0)
    gap = max(s.end_s for s in resolved if s.name in arms_done) - last("enter").end_s
    rise_after = ("enter",) + arms_done
    if gap > 1e-3:
        track("hold_positioning", "positioning", ("enter",), Q_under, min_duration_s=gap)
        rise_after = ("hold_positioning",) + arms_done
    track("rise", "applying", rise_after, Q_top, relative_speed_mm_s=limits.robot_slow_speed_mm_s)
    steps.append(Step("release", "releasing", SetOutputs({name: False for name in PAD_OUTPUTS}),
                      limits.vacuum_release_s, ("rise",)))
    steps.append(Step("check_attachment", "releasing", CheckAttachment(), limits.attachment_check_s, ("release",)))
    track("hold_release", "releasing", ("rise",), Q_top,
          min_duration_s=limits.vacuum_release_s + limits.attachment_check_s)
    track("retract_down", "retracting", ("check_attachment", "hold_release"), Q_under, relative_speed_mm_s=u)
    steps += _folding_steps(schedule, x_target, th_target, constants, limits)
    Q_exit = np.array(Q_entry)
    Q_exit[2, 3] = Q_under[2, 3]
    before_fold = list(steps)

    def hold_then_leave(folded: tuple[str, ...]) -> None:
        """Hold under the udder until the `folded` steps end, then leave through the gap."""
        resolved = resolve_start_times(steps, t0)
        fold_end = max(s.end_s for s in resolved if s.name in folded)
        leave_after: tuple[str, ...] = ("retract_down",) + folded
        if fold_end - last("retract_down").end_s > 1e-3:
            track("hold_fold", "retracting", ("retract_down",), Q_under,
                  min_duration_s=fold_end - last("retract_down").end_s)
            leave_after = ("hold_fold",) + folded
        track("leave", "retracting", leave_after, Q_exit, relative_speed_mm_s=u)

    if schedule == "overlapped":
        # The servos fold the cups in against the chassis first; the linear axes then only slide the
        # folded arms along the centreline, so the robot may start leaving while they finish (every
        # second under the cow is 100 mm of platform travel at 0.1 m/s). Kept only if the sampled
        # plan keeps the legs band (moving with the stall); else the robot waits for the whole fold.
        hold_then_leave(("fold_servos",))
        probe = Plan("probe", resolve_start_times(steps, t0), start, t0, envelope=env)
        if envelope_reasons(probe, constants, limits,
                            window_s=(last("retract_down").start_s, last("leave").end_s)):
            steps[:] = before_fold
            hold_then_leave(("fold_servos", "fold_linear"))
    else:
        hold_then_leave(("fold_servos", "fold_linear"))
    out_from = steps[-1].action.T_robot_flange
    # Straight back to the neutral distance first, then sideways: the platform may have turned the
    # cow by several degrees, and a diagonal home could cut through her band.
    back = np.array(out_from)
    back[0, 3] = min(back[0, 3], limits.neutral_xyz[0])
    steps.append(_robot_step("retract_out", "retracting", out_from, neutral_pose(limits), "fast", limits,
                             waypoints=(back,) if back[0, 3] < out_from[0, 3] - 1e-6 else (),
                             after=("leave", "fold_linear")))
    return resolve_start_times(steps, t0)


def _application_steps(targets: _Targets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants,
                       schedule: str, delays: dict[str, float], t0: float) -> tuple[Step, ...]:
    """The application's steps: tracking the stall (`_tracking_steps`) or, the cow standing still
    (or predicted only), approach through the entry, position the arms, rise slowly by the stroke,
    release and check, down by the stroke, fold, and back out along the line the robot came in on."""
    if targets.follow:
        return _tracking_steps(targets, start, limits, constants, schedule, delays, t0)
    x_target = targets.arms.x_L_mm
    th_target = targets.arms.theta_rad
    arrive = targets.arrive.T_robot_flange
    stroke = limits.stroke_mm
    steps: list[Step] = [
        _robot_step("approach", "approaching", start.T_robot_flange, arrive, "fast", limits, waypoints=(targets.entry,)),
    ]
    positioning, arms_done = _positioning_steps(schedule, np.array(start.x_L_mm), x_target,
                                                np.array(start.theta_rad), th_target, limits,
                                                after="approach", delays=delays)
    steps += positioning
    top = _raised(arrive, stroke)
    steps.append(_robot_step("rise", "applying", arrive, top, "slow", limits, after=("approach",) + arms_done))
    steps.append(Step("release", "releasing", SetOutputs({name: False for name in PAD_OUTPUTS}),
                      limits.vacuum_release_s, ("rise",)))
    steps.append(Step("check_attachment", "releasing", CheckAttachment(), limits.attachment_check_s, ("release",)))
    down = _raised(top, -stroke)
    steps.append(_robot_step("retract_down", "retracting", top, down, "fast", limits, after=("check_attachment",)))
    steps += _folding_steps(schedule, x_target, th_target, constants, limits)
    if schedule == "sequential":
        out_after, out_delay = ("fold_linear",), 0.0
    else:
        out_after, out_delay = ("retract_down",), delays["out"]
    entry_out = np.array(targets.entry)
    entry_out[:3, 3] += down[:3, 3] - arrive[:3, 3]  # back out along the line the robot came in on
    steps.append(_robot_step("retract_out", "retracting", down, neutral_pose(limits), "fast", limits,
                             waypoints=(entry_out,), after=out_after, delay_s=out_delay))
    return resolve_start_times(steps, t0)


def _build(targets: _Targets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants, schedule: str,
           t0: float, name: str, info: dict[str, Any], fixed_delays: dict[str, float] | None = None,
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


def _final_envelope_reasons(targets: _Targets, constants: EffectorConstants, limits: MotionLimits) -> list[str]:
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


def _tracked_overlap(targets: _Targets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants,
                     t0: float, name: str, info: dict[str, Any], predict: Callable[[float], NDArray],
                     half_width: float) -> Plan:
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
    _check_inputs(constants, limits)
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
        targets = _Targets(predict, times, constants, limits, follow, half_width)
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
            entry_s = approach.start_s + _robot_duration(start.T_robot_flange, approach.action.waypoints[:1],
                                                         approach.action.speed_mm_s, limits)
            out_from = plan.step("retract_down").action.T_robot_flange
            exit_s = out.start_s + _robot_duration(out_from, out.action.waypoints[:1], out.action.speed_mm_s, limits)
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
    return _refuse_if_invalid(plan, workspace, constants, limits)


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
    _check_inputs(constants, limits)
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
    return _refuse_if_invalid(plan, workspace, constants, limits)


def cups_on_time_s(plan: Plan, teats_known_s: float) -> float:
    """From "teats known" to "cups released" (the end of the release step) — the issue's figure."""
    return plan.step("release").end_s - as_finite_scalar("teats_known_s", teats_known_s)
