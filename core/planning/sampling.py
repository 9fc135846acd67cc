"""Where the devices are over time along a plan, by the same motion laws as the twins.

`sample_states(plan, times_s, limits)` gives the robot pose, linear travel and servo angles at clock
times: every straight-line robot segment and arm move follows its rest-to-rest trapezoidal profile
(`core.planning.durations`), orientations along the shortest rotation (as the twin's Slerp).
`sample_times` is the grid the checks sample on; `track_segment_ends_s` when each MOVEL of a
tracking move starts and ends; `tracking_lag_mm` how far a tracking move strays from its
stall-relative path (a report: core/planning/validation.py is what refuses a plan).

Pure (core/): no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from core.motion_profile import TrapezoidalProfile
from core.planning.durations import (
    linear_move_duration_s,
    linear_path_limits,
    profile_fraction,
    segment_length_mm,
    servo_move_duration_s,
)
from core.planning.limits import MotionLimits
from core.planning.model import LinearMove, Plan, RobotMove, RobotTrack, ServoMove, Step

__all__ = ["sample_states", "sample_times", "track_segment_ends_s", "motion_duration_s", "tracking_lag_mm"]


def track_segment_ends_s(start: NDArray, track: RobotTrack, limits: MotionLimits) -> list[tuple[float, float]]:
    """(start offset, end offset) of each segment of a tracking move from `start` (its profile)."""
    out, current = [], start
    for seg in track.segments:
        length = segment_length_mm(current, seg.T_robot_flange, limits.robot_rotation_radius_mm)
        duration = TrapezoidalProfile(length, seg.speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
        out.append((seg.start_offset_s, seg.start_offset_s + duration))
        current = seg.T_robot_flange
    return out


def motion_duration_s(step: Step, before: tuple[NDArray, NDArray, NDArray], limits: MotionLimits) -> float | None:
    """Duration the devices take for the step's motion from `before`; None for non-motions."""
    T, x_L, theta = before
    a = step.action
    if isinstance(a, RobotMove):
        total, current = 0.0, T
        for pose in a.path:
            length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
            total += TrapezoidalProfile(length, a.speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
            current = pose
        return total
    if isinstance(a, RobotTrack):
        return track_segment_ends_s(T, a, limits)[-1][1]
    if isinstance(a, LinearMove):
        return linear_move_duration_s(x_L, a.targets_mm, limits.linear_speed_mm_s, limits.linear_acceleration_mm_s2)
    if isinstance(a, ServoMove):
        idx = list(a.axes)
        return servo_move_duration_s(theta[idx], a.targets_rad[idx], limits.servo_speed_rad_s,
                                     limits.servo_acceleration_rad_s2)
    return None


def _slerp(R_a: NDArray, R_b: NDArray, u: NDArray) -> NDArray:
    """(N, 3, 3) orientations along the shortest rotation from R_a to R_b (as the twin's Slerp).

    Two yaw-only orientations (the planner's poses) are interpolated in yaw directly, which is
    the same curve as the slerp; anything else goes through scipy.
    """
    if abs(R_a[2, 2] - 1.0) < 1e-12 and abs(R_b[2, 2] - 1.0) < 1e-12:
        yaw_a = math.atan2(R_a[1, 0], R_a[0, 0])
        delta = math.remainder(math.atan2(R_b[1, 0], R_b[0, 0]) - yaw_a, 2.0 * math.pi)
        yaw = yaw_a + u * delta
        out = np.zeros((u.shape[0], 3, 3))
        out[:, 0, 0] = out[:, 1, 1] = np.cos(yaw)
        out[:, 1, 0] = np.sin(yaw)
        out[:, 0, 1] = -out[:, 1, 0]
        out[:, 2, 2] = 1.0
        return out
    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R_a, R_b])))(u).as_matrix()


def sample_states(plan: Plan, times_s: ArrayLike, limits: MotionLimits) -> tuple[NDArray, NDArray, NDArray]:
    """(T_robot_flange (N, 4, 4), x_L_mm (N, 4), theta_rad (N, 4)) at clock times (N,)."""
    t = np.atleast_1d(np.asarray(times_s, float))
    n = t.shape[0]
    T_out = np.broadcast_to(plan.initial.T_robot_flange, (n, 4, 4)).copy()
    x_out = np.broadcast_to(plan.initial.x_L_mm, (n, 4)).copy()
    th_out = np.broadcast_to(plan.initial.theta_rad, (n, 4)).copy()
    T_now = np.array(plan.initial.T_robot_flange)
    x_now = np.array(plan.initial.x_L_mm)
    th_now = np.array(plan.initial.theta_rad)
    for step in sorted(plan.steps, key=lambda s: s.start_s):
        a = step.action
        if isinstance(a, RobotMove):
            t_seg, current = step.start_s, T_now
            for pose in a.path:
                length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
                profile = TrapezoidalProfile(length, a.speed_mm_s, limits.robot_acceleration_mm_s2)
                mask = t >= t_seg
                if mask.any():
                    u = profile_fraction(profile, t[mask] - t_seg)
                    T_m = np.broadcast_to(np.eye(4), (u.shape[0], 4, 4)).copy()
                    T_m[:, :3, :3] = _slerp(current[:3, :3], pose[:3, :3], u)
                    T_m[:, :3, 3] = current[:3, 3] + u[:, None] * (pose[:3, 3] - current[:3, 3])
                    T_out[mask] = T_m
                t_seg += profile.duration_s
                current = np.array(pose)
            T_now = current
        elif isinstance(a, RobotTrack):
            current = T_now
            for seg in a.segments:
                t_seg = step.start_s + seg.start_offset_s
                pose = seg.T_robot_flange
                length = segment_length_mm(current, pose, limits.robot_rotation_radius_mm)
                profile = TrapezoidalProfile(length, seg.speed_mm_s, limits.robot_acceleration_mm_s2)
                mask = t >= t_seg
                if mask.any():
                    u = profile_fraction(profile, t[mask] - t_seg)
                    T_m = np.broadcast_to(np.eye(4), (u.shape[0], 4, 4)).copy()
                    T_m[:, :3, :3] = _slerp(current[:3, :3], pose[:3, :3], u)
                    T_m[:, :3, 3] = current[:3, 3] + u[:, None] * (pose[:3, 3] - current[:3, 3])
                    T_out[mask] = T_m
                current = np.array(pose)
            T_now = current
        elif isinstance(a, LinearMove):
            length, speed, accel = linear_path_limits(x_now, a.targets_mm, limits.linear_speed_mm_s,
                                                      limits.linear_acceleration_mm_s2)
            mask = t >= step.start_s
            if mask.any():
                u = (profile_fraction(TrapezoidalProfile(length, speed, accel), t[mask] - step.start_s)
                     if length > 0 else np.ones(int(mask.sum())))
                x_out[mask] = x_now + u[:, None] * (a.targets_mm - x_now)
            x_now = np.array(a.targets_mm)
        elif isinstance(a, ServoMove):
            mask = t >= step.start_s
            for i in a.axes:
                d = float(a.targets_rad[i] - th_now[i])
                if mask.any():
                    u = profile_fraction(TrapezoidalProfile(abs(d), limits.servo_speed_rad_s,
                                                            limits.servo_acceleration_rad_s2), t[mask] - step.start_s)
                    th_out[mask, i] = th_now[i] + u * d
                th_now[i] = a.targets_rad[i]
    return T_out, x_out, th_out


def sample_times(plan: Plan, dt_s: float) -> NDArray[np.float64]:
    """Regular samples every dt_s over the plan plus every step's start and end."""
    if not plan.steps:
        return np.array([plan.t0_s])
    grid = np.arange(plan.t0_s, plan.end_s + dt_s, dt_s)
    marks = [s.start_s for s in plan.steps] + [s.end_s for s in plan.steps]
    return np.unique(np.concatenate([grid, marks]))


def tracking_lag_mm(plan: Plan, limits: MotionLimits, dt_s: float = 0.01) -> dict[str, float]:
    """Per tracking step: the largest horizontal distance (mm) between where the robot is (the
    segments' rest-to-rest profiles) and where the stall-relative path wants it (the segments'
    `T_stall_flange` interpolated in time, carried by the band's motion). The envelope check
    in `validate` is what refuses a plan; this says how much of the slack the tracking uses."""
    if plan.envelope is None:
        return {}
    out: dict[str, float] = {}
    T_prev = {}
    for step in sorted(plan.steps, key=lambda s: s.start_s):
        if not isinstance(step.action, RobotTrack):
            continue
        T_prev[step.name] = step
    for name, step in T_prev.items():
        a = step.action
        assert isinstance(a, RobotTrack)
        t = np.arange(step.start_s, step.end_s + 1e-9, dt_s)
        T, _, _ = sample_states(plan, t, limits)
        knots_t = np.array([step.start_s] + [seg.stall_time_s for seg in a.segments])
        first = np.linalg.solve(plan.envelope.T_robot_stall([step.start_s])[0], T[0])
        knots_q = np.array([first[:3, 3]] + [seg.T_stall_flange[:3, 3] for seg in a.segments])
        ideal_stall = np.column_stack([np.interp(t, knots_t, knots_q[:, k]) for k in range(3)])
        M = plan.envelope.T_robot_stall(t)
        ideal = np.einsum("nij,nj->ni", M[:, :3, :3], ideal_stall) + M[:, :3, 3]
        out[name] = float(np.max(np.linalg.norm(T[:, :2, 3] - ideal[:, :2], axis=1)))
    return out
