"""The application on a rotary platform, the robot tracking the stall with rest-to-rest moves
(thesis §1.1, §4.2.1; beyond the thesis).

`plan_application` (core/planning/mothership.py) with a tips predictor and `limits.rotary_follow_stall`:
the robot TRACKS the stall from behind the legs to behind the legs again (`tracking_steps`):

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

Pure (core/): no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import EffectorConstants, folded_joints
from core.planning.application_targets import ApplicationTargets
from core.planning.durations import segment_length_mm, speed_for_duration
from core.planning.envelope import LegsEnvelope, effector_parts_flange
from core.planning.limits import MotionLimits
from core.planning.model import (CheckAttachment, DeviceState, Plan, RobotMove, RobotTrack, SetOutputs, Step,
                                 TrackSegment, resolve_start_times)
from core.planning.poses import neutral_pose, raised_pose
from core.planning.sampling import track_segment_ends_s
from core.planning.step_builders import PAD_OUTPUTS, folding_steps, positioning_steps, robot_step
from core.planning.validation import envelope_reasons

__all__ = ["TrackingError", "track_step", "tracking_steps"]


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


def track_step(name: str, phase: str, T_from: NDArray, t_start: float, Q_to: NDArray, envelope: LegsEnvelope,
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
    direct = robot_step("approach", "approaching", start.T_robot_flange, entry, "fast", limits)
    probe = Plan("probe", resolve_start_times([direct], t0), start, t0, envelope=envelope)
    if not envelope_reasons(probe, constants, limits):
        return direct
    back = np.array(entry)
    back[:2, 3] -= _PRE_ENTRY_BACK_MM * envelope.axis_at(probe.steps[0].end_s)
    return robot_step("approach", "approaching", start.T_robot_flange, entry, "fast", limits, waypoints=(back,))


def tracking_steps(targets: ApplicationTargets, start: DeviceState, limits: MotionLimits, constants: EffectorConstants,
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
    Q_top = raised_pose(Q_under, stroke)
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
        step = track_step(name, phase, T_from, t_start, Q_to, env, limits, after=after, **kw)
        steps.append(step)
        return step

    Q_entry = stall_pose(entry, last("approach").end_s)
    track("enter", "approaching", ("approach",), Q_under, relative_speed_mm_s=u)
    positioning, arms_done = positioning_steps(schedule, x_from, x_target, th_from, th_target, limits,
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
    steps += folding_steps(schedule, x_target, th_target, constants, limits)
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
    steps.append(robot_step("retract_out", "retracting", out_from, neutral_pose(limits), "fast", limits,
                            waypoints=(back,) if back[0, 3] < out_from[0, 3] - 1e-6 else (),
                            after=("leave", "fold_linear")))
    return resolve_start_times(steps, t0)
