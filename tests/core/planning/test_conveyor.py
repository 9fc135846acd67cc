"""The application planned in the controller's tracking frame (core/planning/conveyor.py): the frame's
round trips, the static plan relative to the cow, and the robot-frame workspace along the carried path."""

import dataclasses
import math

import numpy as np
import pytest

from core.planning.conveyor import (ConveyorFrame, conveyor_plan_reasons, conveyor_workspace_excess, is_conveyor_plan,
                                    plan_conveyor_application)
from core.planning.mothership import folded_state, neutral_pose, plan_application
from core.planning.plan import RobotMove, RobotTrack
from core.tracking.platform import RotaryPlatform, StallPrediction
from tests.core.planning.conftest import STALL, cow_tips

R_MM = 8000.0
SPEED_MM_S = 100.0
CENTRE = np.array([STALL[0] + R_MM, STALL[1], 0.0])


def _prediction(upstream_mm: float, *, speed_mm_s: float = SPEED_MM_S, hock_width_mm: float | None = 184.0):
    """Tips seen at t = 0 with the stall upstream_mm upstream (+y for this platform) of its origin."""
    platform = RotaryPlatform(speed_mm_s / R_MM, CENTRE)
    at_origin = cow_tips()
    seen = platform.carry(at_origin, 0.0, -upstream_mm / speed_mm_s)
    return StallPrediction(platform, seen, 0.0, hock_width_mm)


@pytest.mark.parametrize("omega", [0.0125, -0.02, 0.3])
def test_frame_round_trips_and_keeps_the_distance_to_the_axis(omega):
    frame = ConveyorFrame((CENTRE[0], CENTRE[1]), omega, 3.0)
    rng = np.random.default_rng(1)
    points = rng.uniform(-2000.0, 2000.0, (20, 3))
    for t in (3.0, 4.5, 10.0):
        robot = frame.robot_points(points, np.full(20, t))
        np.testing.assert_allclose(frame.to_C(robot, t), points, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(robot[:, :2] - CENTRE[:2], axis=1),
                                   np.linalg.norm(points[:, :2] - CENTRE[:2], axis=1), atol=1e-9)
        T = frame.T_robot_C(t)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        homogeneous = np.column_stack([points, np.ones(20)]) @ T.T
        np.testing.assert_allclose(homogeneous[:, :3], robot, atol=1e-9)
    np.testing.assert_allclose(frame.T_robot_C(3.0), np.eye(4), atol=1e-12)


def test_a_point_fixed_on_the_platform_is_fixed_in_C():
    predict = _prediction(85.0)
    frame = ConveyorFrame((CENTRE[0], CENTRE[1]), predict.platform.omega_rad_s, 2.0)
    for t in (2.0, 3.0, 9.0):
        np.testing.assert_allclose(frame.to_C(predict(t), t), predict(2.0), atol=1e-9)


def test_the_plan_is_the_static_plan_for_the_tips_carried_to_t_on(constants, limits, workspace):
    predict = _prediction(85.0)
    plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                     t_on_s=1.5, workspace=workspace)
    assert plan.ok, plan.reasons
    assert is_conveyor_plan(plan) and plan.info["conveyor"].t_on_s == pytest.approx(1.5)
    np.testing.assert_allclose(plan.info["tips_C_mm"], predict(1.5), atol=1e-9)
    assert not any(isinstance(s.action, RobotTrack) for s in plan.steps)   # no segment chains: the controller tracks
    local = plan.info["conveyor_limits"]
    static = plan_application(predict(1.5), constants, local, t0_s=1.5, hock_width_mm=184.0)
    assert [s.name for s in plan.steps] == [s.name for s in static.steps]
    for a, b in zip(plan.steps, static.steps):
        assert a.start_s == pytest.approx(b.start_s) and a.duration_s == pytest.approx(b.duration_s)
    # it ends behind THIS cow (her centreline in C), not at the robot's neutral y
    last = plan.step("retract_out").action
    assert isinstance(last, RobotMove)
    assert last.T_robot_flange[1, 3] == pytest.approx(float(np.mean(predict(1.5)[:, 1])))
    assert conveyor_plan_reasons(plan, workspace, constants) == []


def test_the_carried_path_drifts_downstream_by_the_stall_speed(constants, limits, workspace):
    predict = _prediction(85.0)
    frame_plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                           t_on_s=0.0, workspace=workspace)
    lo, hi = frame_plan.info["conveyor_y_range_mm"]
    end = frame_plan.step("retract_out").action.T_robot_flange[:3, 3]
    end_C = end[1]
    # the routine's last pose, carried by ω·duration along its arc (radius: its own distance from the
    # axis, the robot being outside the platform): that far downstream (−y)
    drift = predict.platform.omega_rad_s * np.linalg.norm(end[:2] - CENTRE[:2]) * frame_plan.duration_s
    assert lo == pytest.approx(end_C - drift, abs=0.03 * drift)
    assert hi >= end_C


def test_downstream_overflow_is_refused_with_how_much_earlier(constants, limits, workspace):
    narrow = dataclasses.replace(workspace, y_min_mm=-500.0)
    predict = _prediction(85.0)
    plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                     t_on_s=0.0, workspace=narrow)
    assert not plan.ok
    assert "downstream" in plan.reasons[0] and "earlier" in plan.reasons[0]
    ok = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                   t_on_s=0.0, workspace=workspace)
    assert ok.ok
    assert conveyor_plan_reasons(ok, narrow, constants)   # the same plan, checked on the smaller box


def test_a_stall_upstream_of_reach_waits_for_her(constants, limits, workspace):
    narrow = dataclasses.replace(workspace, y_max_mm=300.0)
    predict = _prediction(600.0)
    plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                     t_on_s=0.0, workspace=narrow)
    assert plan.ok, plan.reasons
    waited = plan.info["conveyor_wait_s"]
    assert waited > 0
    assert plan.info["conveyor"].t_on_s == pytest.approx(waited) and plan.t0_s == pytest.approx(waited)
    assert plan.info["conveyor_y_range_mm"][1] <= 300.0 + 1e-6
    refused = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                        t_on_s=0.0, workspace=narrow, allow_wait=False)
    assert not refused.ok and "later" in refused.reasons[0]


def test_a_standing_platform_gives_the_static_plan(constants, limits, workspace):
    tips = cow_tips()
    start = folded_state(constants, neutral_pose(limits))
    plan = plan_conveyor_application(lambda t: tips, CENTRE[:2], 0.0, constants, limits, t_on_s=0.0,
                                     start=start, workspace=workspace)
    assert plan.ok, plan.reasons
    assert plan.info["conveyor_wait_s"] == 0.0
    assert plan.info["conveyor_y_range_mm"][0] == pytest.approx(min(
        float(p[1, 3]) for s in plan.steps if isinstance(s.action, RobotMove) for p in s.action.path), abs=1.0)


def test_bad_inputs_name_the_field(constants, limits):
    predict = _prediction(85.0)
    with pytest.raises(ValueError, match="t0_s"):
        plan_conveyor_application(predict, CENTRE[:2], 0.01, constants, limits, t_on_s=2.0, t0_s=1.0)
    with pytest.raises(ValueError, match="omega_rad_s"):
        plan_conveyor_application(predict, CENTRE[:2], math.nan, constants, limits, t_on_s=0.0)
    with pytest.raises(ValueError, match="centre_xy_mm"):
        plan_conveyor_application(predict, [1.0, 2.0, 3.0], 0.01, constants, limits, t_on_s=0.0)
    with pytest.raises(ValueError, match="conveyor"):
        conveyor_plan_reasons(plan_application(cow_tips(), constants, limits), None, constants)


def test_an_abort_as_late_as_the_cow_is_under_must_still_retract_inside_the_box(constants, limits, workspace):
    predict = _prediction(85.0)
    plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                     t_on_s=0.0, workspace=workspace)
    lo, _ = plan.info["conveyor_y_range_mm"]
    abort_y = plan.info["conveyor_abort_y_mm"]
    assert abort_y < lo            # the reserve reaches further downstream than the routine itself
    between = dataclasses.replace(workspace, y_min_mm=0.5 * (lo + abort_y))
    refused = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                        t_on_s=0.0, workspace=between)
    assert not refused.ok and "downstream" in refused.reasons[0]
    excess = conveyor_workspace_excess(plan, plan.info["conveyor"], between, limits, abort_reserve_s=0.0)
    assert excess["downstream_mm"] == 0.0   # without the reserve the path alone fits
