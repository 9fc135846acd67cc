"""The application on a rotary platform with the robot controller tracking the platform (TRACK ON).

Why: a chain of rest-to-rest MOVELs in the fixed robot frame (the `RobotTrack` design in
core/planning/stall_tracking.py) strays from the stall-relative path by v_stall·v/2a around every rest
point — ≈ 5–6 mm at 0.1 m/s, the whole capture radius of a cup — so it attached no cups at the
issue's typical speed. Industrial controllers solve this with circular (conveyor) tracking from the
platform's encoder: docs/protocols/robot.md `TRACK ON cx cy`. From the TRACK ON instant t_on the
controller composes every MOVEL, given in the tracking frame C, with the platform's turn since
then: T_robot_flange(t) = T_robot_C(t) · P_C(t), T_robot_C(t) = Trans(c)·Rz(θ(t) − θ(t_on))·Trans(−c).

So in frame C the cow stands still (up to her own sway), and the application is exactly the
static rig's plan (`plan_application` without a predictor) for the tips carried to t_on:
tips_C = prediction(t_on). Everything the static planner proves (the legs band, the ceiling, the
arms unfolding only where the band allows, the transfer speed only outside the cow's zone — the
zone's centre moved to this cow's centreline in C, as the stall is not at its origin) holds
relative to the cow. What does not carry over is the robot frame's WORKSPACE: the platform carries
the arm ω·R·t along its arc while the routine runs (≈ 0.9 m in 9 s at 0.1 m/s). So
`plan_conveyor_application` also samples the plan's flange path, maps it to the robot frame with
the predicted platform turn, and
- waits (starts tracking later, `t_on_s` later) while the stall is still upstream of reach,
- refuses, saying how much earlier it must start, when the platform would carry the arm past the
  downstream limit before the routine ends.
The controller checks the robot-frame workspace continuously too and faults if it is ever left
(the last line, drivers/sim/robot_twin.py).

The plan's steps are ordinary RobotMove / arm / I/O steps (poses in C); `plan.info["conveyor"]`
is the `ConveyorFrame` the executor must start tracking with before it runs them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants
from core.planning.limits import MotionLimits
from core.planning.model import DeviceState, Plan
from core.planning.mothership import Schedule, plan_application
from core.planning.sampling import sample_states, sample_times
from core.planning.validation import validate
from core.validation import as_array, as_finite_scalar

__all__ = ["ConveyorFrame", "conveyor_plan_reasons", "conveyor_workspace_excess", "is_conveyor_plan",
           "plan_conveyor_application", "workspace_in_C"]

WORKSPACE_SAMPLE_S = 0.05   # the drift is ≤ 5 mm between samples at 0.1 m/s; the check pads by that
_MAX_WAIT_ROUNDS = 6
# An abort's retract in C (server/executor/recovery.py `Recovery.retract` while tracking): down by the
# stroke at the fast speed (≈ 0.5 s), servos home with the linear axes folding meanwhile (≈ 1.3 s),
# out to the entry behind the legs (≈ 2 s for ~400 mm at 250 mm/s), plus the stop and recovery.
ABORT_RETRACT_RESERVE_S = 4.5
_UNBOUNDED_MM = 1.0e6
_FAR_UPSTREAM_MM = 200.0  # a refused plan for a stall further upstream than this waits for her


@dataclass(frozen=True)
class ConveyorFrame:
    """The tracking frame C: the robot frame at clock time `t_on_s`, turning with the platform about
    the vertical axis through `centre_xy_mm` at `omega_rad_s` (the prediction's; the controller uses
    its encoder, so only the workspace check depends on this ω)."""

    centre_xy_mm: tuple[float, float]
    omega_rad_s: float
    t_on_s: float

    def __post_init__(self) -> None:
        centre = as_array("centre_xy_mm", self.centre_xy_mm, (2,))
        object.__setattr__(self, "centre_xy_mm", (float(centre[0]), float(centre[1])))
        object.__setattr__(self, "omega_rad_s", as_finite_scalar("omega_rad_s", self.omega_rad_s))
        object.__setattr__(self, "t_on_s", as_finite_scalar("t_on_s", self.t_on_s))

    def angle_rad(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return self.omega_rad_s * (np.asarray(t_s, float) - self.t_on_s)

    def T_robot_C(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) pose of frame C in the robot frame at clock time t_s."""
        a = float(self.angle_rad(t_s))
        c, s = math.cos(a), math.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        centre = np.array([*self.centre_xy_mm, 0.0])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ centre
        return T

    def robot_points(self, points_C_mm: ArrayLike, times_s: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) robot-frame positions of points (N, 3) given in C, each at its own clock time (N,)."""
        p = np.atleast_2d(np.asarray(points_C_mm, float))
        a = np.broadcast_to(self.angle_rad(times_s), (p.shape[0],))
        cx, cy = self.centre_xy_mm
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        c, s = np.cos(a), np.sin(a)
        return np.column_stack([cx + c * dx - s * dy, cy + s * dx + c * dy, p[:, 2]])

    def to_C(self, points_robot_mm: ArrayLike, t_s: float) -> NDArray[np.float64]:
        """(N, 3) robot-frame points seen at clock time t_s, in C (the inverse turn)."""
        p = np.atleast_2d(np.asarray(points_robot_mm, float))
        a = -float(self.angle_rad(t_s))
        cx, cy = self.centre_xy_mm
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        c, s = math.cos(a), math.sin(a)
        return np.column_stack([cx + c * dx - s * dy, cy + s * dx + c * dy, p[:, 2]])


def workspace_in_C(workspace: Any) -> Any:
    """The box that poses in frame C are checked against: the robot-frame box with its y limits
    lifted (the platform carries the arm along y; `conveyor_workspace_excess` checks y on the
    carried path, and the controller on the arm itself)."""
    return replace(workspace, y_min_mm=-_UNBOUNDED_MM, y_max_mm=_UNBOUNDED_MM)


def conveyor_workspace_excess(plan: Plan, frame: ConveyorFrame, workspace: Any, limits: MotionLimits,
                              *, dt_s: float = WORKSPACE_SAMPLE_S,
                              abort_reserve_s: float = ABORT_RETRACT_RESERVE_S) -> dict[str, Any]:
    """How far the tracked flange path leaves the workspace box in the robot frame.

    The plan's flange path (frame C) is sampled every dt_s and at every step boundary and carried
    by the predicted turn. Returns {"upstream_mm", "downstream_mm", "other": [reasons],
    "y_range_mm": (lo, hi)}: the excess beyond the y limit the stall comes from (wait) and the one
    it goes to (start earlier) — the platform moves the arm mostly along y here — and any x / z
    excess (the placement itself is out of reach: refuse). `abort_reserve_s`: an abort as late as
    the plan is under the cow must still reach the entry behind her legs inside the box.
    """
    if not plan.steps:
        return {"upstream_mm": 0.0, "downstream_mm": 0.0, "other": [], "y_range_mm": (math.nan, math.nan),
                "abort_y_mm": None}
    times = sample_times(plan, dt_s)
    T, _, _ = sample_states(plan, times, limits)
    robot = frame.robot_points(T[:, :3, 3], times)
    pad = abs(frame.omega_rad_s) * math.hypot(*(robot[0, :2] - np.array(frame.centre_xy_mm))) * dt_s / 2.0
    y = robot[:, 1]
    # The stall's own direction of travel along y at the start (ω ẑ × (p − c)).
    vy = frame.omega_rad_s * (robot[0, 0] - frame.centre_xy_mm[0])
    # An abort while under the cow retracts in C to the entry behind her legs (server/executor: down,
    # fold, out) before tracking can end; that pose, as late as the plan is under her, carried by
    # the retract's time, must be inside the box too.
    path_range = (float(np.min(y)), float(np.max(y)))
    abort_y = None
    entry = plan.info.get("entry_pose")
    names = {s.name: s for s in plan.steps}
    if entry is not None and "retract_out" in names and abort_reserve_s > 0:
        t_abort = names["retract_out"].start_s + abort_reserve_s
        p_abort = frame.robot_points(np.asarray(entry, float)[:3, 3], np.array([t_abort]))[0]
        abort_y = float(p_abort[1])
        y = np.append(y, abort_y)
    over_hi = float(np.max(y) + pad - workspace.y_max_mm)
    over_lo = float(workspace.y_min_mm - (np.min(y) - pad))
    if vy <= 0:   # moving towards −y: upstream is +y
        upstream, downstream = max(0.0, over_hi), max(0.0, over_lo)
    else:
        upstream, downstream = max(0.0, over_lo), max(0.0, over_hi)
    other = []
    for k, axis in ((0, "x"), (2, "z")):
        low, high = getattr(workspace, f"{axis}_min_mm"), getattr(workspace, f"{axis}_max_mm")
        worst_low, worst_high = int(np.argmin(robot[:, k])), int(np.argmax(robot[:, k]))
        if robot[worst_low, k] < low - 1e-6:
            other.append(f"conveyor: the tracked flange reaches {axis} = {robot[worst_low, k]:.1f} mm at "
                         f"{times[worst_low] - plan.t0_s:.2f} s, below the workspace limit {axis}_min_mm = {low:.1f} mm")
        if robot[worst_high, k] > high + 1e-6:
            other.append(f"conveyor: the tracked flange reaches {axis} = {robot[worst_high, k]:.1f} mm at "
                         f"{times[worst_high] - plan.t0_s:.2f} s, above the workspace limit {axis}_max_mm = {high:.1f} mm")
    return {"upstream_mm": upstream, "downstream_mm": downstream, "other": other,
            "y_range_mm": path_range, "abort_y_mm": abort_y, "stall_speed_y_mm_s": float(vy)}


def plan_conveyor_application(predict_tips_at: Callable[[float], ArrayLike], centre_xy_mm: ArrayLike,
                              omega_rad_s: float, constants: EffectorConstants, limits: MotionLimits, *,
                              t_on_s: float, t0_s: float | None = None, schedule: Schedule = "overlapped",
                              start: DeviceState | None = None, workspace: Any = None,
                              hock_width_mm: float | None = None, allow_wait: bool = True) -> Plan:
    """The application in the tracking frame C that starts at `t_on_s` (see the module docstring).

    predict_tips_at(t) -> (4, 3): the stall's tips in the robot frame at clock time t (carried by the
    platform; core.tracking.platform.StallPrediction). start: the devices at rest at t_on_s, robot
    frame (= frame C at that instant). t0_s: when the plan's first step may start (default t_on_s;
    later when tracking starts first and planning takes time — the arm waits in C meanwhile).
    allow_wait: if the stall is still upstream of reach, plan for a later t_on_s (the plan's
    `info["conveyor"].t_on_s` says when); else refuse. The plan is validated in C with `workspace`
    and its robot-frame path checked against it (`conveyor_workspace_excess`).
    """
    t_on = as_finite_scalar("t_on_s", t_on_s)
    t0 = t_on if t0_s is None else as_finite_scalar("t0_s", t0_s)
    if t0 < t_on - 1e-9:
        raise ValueError(f"t0_s: {t0:.3f} s is before the tracking starts (t_on_s {t_on:.3f} s); start it no earlier")
    centre = as_array("centre_xy_mm", centre_xy_mm, (2,))
    omega = as_finite_scalar("omega_rad_s", omega_rad_s)
    if hock_width_mm is None:
        hock_width_mm = getattr(predict_tips_at, "hock_width_mm", None)
    name = f"application ({schedule}, conveyor tracking)"
    # In C the y limits of the robot-frame workspace do not apply (the platform moves the arm along
    # y); they are checked on the carried path below. x and z are checked both in C and carried.
    in_C = None if workspace is None else workspace_in_C(workspace)
    waited = 0.0
    plan: Plan | None = None
    for _ in range(_MAX_WAIT_ROUNDS):
        tips_C = as_array(f"predict_tips_at({t_on:.3f})", predict_tips_at(t_on), (4, 3))
        cow_y = float(np.mean(tips_C[:, 1]))
        # Relative to this cow, not to the stall's origin: the no-transfer-speed zone is centred on her,
        # and the routine ends at the neutral distance behind HER (in C), not back at the robot's
        # neutral: the arm goes sideways once, on the way in, instead of twice.
        neutral = limits.neutral_flange_xyz_mm
        local = replace(limits, cow_zone_centre_y_mm=cow_y, neutral_flange_xyz_mm=(neutral[0], cow_y, neutral[2]))
        plan = plan_application(tips_C, constants, local, schedule=schedule, start=start, t0_s=t0,
                                workspace=in_C, hock_width_mm=hock_width_mm)
        frame = ConveyorFrame((float(centre[0]), float(centre[1])), omega, t_on)
        info = dict(plan.info, conveyor=frame, conveyor_limits=local, tips_C_mm=tips_C, conveyor_wait_s=waited)
        if not plan.ok:
            # A stall far upstream may be out of reach only for now (the arc brings her nearer): wait
            # for half the way and plan again; anything else is refused as the static planner says.
            vy = omega * (float(np.mean(tips_C[:, 0])) - float(centre[0]))
            upstream_mm = (cow_y - neutral[1]) * (-1.0 if vy > 0 else 1.0)
            if (allow_wait and abs(vy) > 0 and upstream_mm > _FAR_UPSTREAM_MM
                    and any("workspace limit" in r for r in plan.reasons)):
                wait = upstream_mm / 2.0 / abs(vy)
                waited, t_on, t0 = waited + wait, t_on + wait, t0 + wait
                continue
            return Plan(name, (), plan.initial, t0, plan.reasons, plan.envelope, info=info)
        if workspace is None:
            return _named(plan, name, info)
        excess = conveyor_workspace_excess(plan, frame, workspace, limits)
        info["conveyor_y_range_mm"] = tuple(round(v, 1) for v in excess["y_range_mm"])
        info["conveyor_abort_y_mm"] = excess["abort_y_mm"]
        speed = abs(excess["stall_speed_y_mm_s"])
        if excess["other"]:
            return Plan(name, (), plan.initial, t0, tuple(excess["other"]), plan.envelope,
                        info=dict(info, refused_steps=plan.steps))
        if excess["downstream_mm"] > 0.0:
            earlier = excess["downstream_mm"] / speed if speed > 0 else math.inf
            reasons = [f"conveyor: the platform carries the arm {excess['downstream_mm']:.0f} mm past the workspace's "
                       f"downstream y limit before the routine ends; it must start {earlier + waited:.1f} s earlier "
                       f"(the stall {excess['downstream_mm'] + waited * speed:.0f} mm further upstream)"]
            if excess["upstream_mm"] > 0.0:
                reasons.append(f"conveyor: the routine spans more of y than the workspace has "
                               f"({excess['y_range_mm'][1] - excess['y_range_mm'][0]:.0f} mm)")
            return Plan(name, (), plan.initial, t0, tuple(reasons), plan.envelope,
                        info=dict(info, refused_steps=plan.steps))
        if excess["upstream_mm"] <= 0.0:
            return _named(plan, name, info)
        if not allow_wait or speed <= 0:
            return Plan(name, (), plan.initial, t0, (
                f"conveyor: the stall is {excess['upstream_mm']:.0f} mm upstream of reach; start tracking "
                f"{excess['upstream_mm'] / speed if speed > 0 else math.inf:.1f} s later",), plan.envelope, info=info)
        wait = excess["upstream_mm"] / speed + 0.05
        waited += wait
        t_on += wait
        t0 += wait
    assert plan is not None
    return Plan(name, (), plan.initial, t0, (f"conveyor: the stall did not come into reach within {waited:.1f} s "
                                             "of waiting",), plan.envelope, info=dict(plan.info))


def is_conveyor_plan(plan: Plan) -> bool:
    """True if the plan's poses are in a tracking frame C (run it with the controller tracking)."""
    return isinstance(plan.info.get("conveyor"), ConveyorFrame)


def conveyor_plan_reasons(plan: Plan, workspace: Any, constants: EffectorConstants) -> list[str]:
    """Every reason not to run a conveyor plan: `validate` in C (with the limits it was made with:
    the cow's zone and neutral relative to her; the y limits lifted) and its carried robot-frame
    path against the whole workspace box (no waiting any more: the plan is what would run)."""
    if not is_conveyor_plan(plan):
        raise ValueError("plan: not a conveyor plan (no info['conveyor']); validate it with core.planning.plan.validate")
    frame: ConveyorFrame = plan.info["conveyor"]
    local: MotionLimits = plan.info["conveyor_limits"]
    in_C = workspace_in_C(workspace)
    reasons = list(validate(plan, in_C, constants=constants, limits=local).reasons)
    if plan.steps:
        excess = conveyor_workspace_excess(plan, frame, workspace, local)
        reasons += excess["other"]
        lo, hi = excess["y_range_mm"]
        for key, text in (("upstream_mm", "upstream"), ("downstream_mm", "downstream")):
            if excess[key] > 1e-6:
                reasons.append(f"conveyor: the tracked flange leaves the workspace {excess[key]:.0f} mm {text} "
                               f"(y {lo:.0f}..{hi:.0f} mm for {workspace.y_min_mm:g}..{workspace.y_max_mm:g} mm)")
    return reasons


def _named(plan: Plan, name: str, info: dict[str, Any]) -> Plan:
    return Plan(name, plan.steps, plan.initial, plan.t0_s, plan.reasons, plan.envelope, plan.ceiling_flange_z_mm, info)
