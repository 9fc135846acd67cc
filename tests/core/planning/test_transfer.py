"""The transfer speed class (only wholly outside the cow's zone), the park pose, the split lift."""

from dataclasses import replace

import numpy as np
import pytest

from core.effector import flange_pose
from core.planning.mothership import (
    folded_state,
    neutral_pose,
    park_pose,
    park_state,
    plan_application,
    plan_park,
    plan_retrieval,
    stand_contact_pose,
)
from core.planning.plan import Plan, RobotMove, Step, resolve_start_times, validate
from core.planning.transfer import transfer_margin_mm, transfer_reasons
from tests.core.planning.conftest import cow_tips


def _one_move(constants, limits, start_T, target, speed, waypoints=()):
    from core.planning.mothership import _robot_step  # noqa: PLC0415 - the planner's own step builder

    step = _robot_step("move", "retrieving", start_T, target, speed, limits, waypoints=waypoints)
    return Plan("probe", resolve_start_times([step], 0.0), folded_state(constants, start_T), 0.0)


def test_a_transfer_move_into_the_cows_zone_is_refused(constants, limits, workspace):
    # from neutral straight forwards under where the cow stands: inside the zone
    under = flange_pose([1500.0, 57.0, 420.0], 0.0)
    plan = _one_move(constants, limits, neutral_pose(limits), under, "transfer")
    reasons = validate(plan, workspace, constants=constants, limits=limits).reasons
    assert any("transfer-speed move" in r and "cow's zone" in r for r in reasons), reasons
    # the same move at the fast speed is not refused for its speed class
    fast = _one_move(constants, limits, neutral_pose(limits), under, "fast")
    assert not transfer_reasons(fast, constants, limits)


def test_a_transfer_move_too_near_the_zone_is_refused_by_its_stopping_distance(constants, limits, workspace):
    margin = transfer_margin_mm(limits)
    assert margin == pytest.approx(limits.robot_transfer_speed_mm_s ** 2 / (2 * limits.robot_acceleration_mm_s2))
    # beside the cow in the aisle, sideways towards her until the folded effector is 40 mm from her
    # legs' outer band: outside the zone, but inside the stopping distance
    y_near = limits.cow_zone_centre_y_mm + limits.cow_zone_half_width_mm + 54.0 + 40.0
    start = flange_pose([1250.0, 650.0, 300.0], 0.0)
    plan = _one_move(constants, limits, start, flange_pose([1250.0, y_near, 300.0], 0.0), "transfer")
    assert transfer_reasons(plan, constants, limits)
    far = _one_move(constants, limits, start, flange_pose([1250.0, y_near + margin + 10.0, 300.0], 0.0), "transfer")
    assert not transfer_reasons(far, constants, limits)
    assert validate(far, workspace, constants=constants, limits=limits).ok


def test_a_transfer_move_faster_than_its_limit_is_refused(constants, limits, workspace):
    from core.planning.mothership import _robot_step  # noqa: PLC0415

    start = flange_pose([1250.0, 650.0, 300.0], 0.0)
    step = _robot_step("move", "retrieving", start, flange_pose([1000.0, 650.0, 300.0], 0.0), "transfer", limits,
                       speed_mm_s=limits.robot_transfer_speed_mm_s + 50.0)
    plan = Plan("probe", resolve_start_times([step], 0.0), folded_state(constants, start), 0.0)
    reasons = validate(plan, workspace, constants=constants, limits=limits).reasons
    assert any("exceeds the transfer limit" in r for r in reasons), reasons


def test_the_retrieval_transfers_only_outside_the_zone_and_falls_back_to_fast(constants, limits, workspace):
    plan = plan_retrieval(constants, limits, workspace=workspace)
    assert plan.ok, plan.reasons
    speeds = {s.name: s.action.speed for s in plan.steps if isinstance(s.action, RobotMove)}
    assert speeds == {"to_stand": "transfer", "stand_contact": "slow", "lift_cups": "slow", "lift_clear": "fast",
                      "to_neutral": "transfer"}, speeds
    # with the zone's rear edge 50 mm nearer the robot, neutral's folded front is inside the stopping
    # distance: the planner falls back to the fast speed there and the plan stays valid
    near = replace(limits, cow_zone_rear_x_mm=limits.cow_zone_rear_x_mm - 50.0)
    fallback = plan_retrieval(constants, near, workspace=workspace)
    assert fallback.ok, fallback.reasons
    speeds = {s.name: s.action.speed for s in fallback.steps if isinstance(s.action, RobotMove)}
    assert speeds["to_stand"] == "fast" and speeds["to_neutral"] == "fast", speeds
    assert fallback.duration_s > plan.duration_s + 1.5


def test_no_application_move_uses_the_transfer_class(constants, limits, workspace):
    plan = plan_application(cow_tips(), constants, limits, workspace=workspace)
    assert plan.ok, plan.reasons
    assert all(s.action.speed != "transfer" for s in plan.steps if isinstance(s.action, RobotMove))


def test_the_lift_is_slow_only_out_of_the_holders(constants, limits):
    plan = plan_retrieval(constants, limits)
    slow, rest = plan.step("lift_cups"), plan.step("lift_clear")
    contact = stand_contact_pose(limits)
    assert slow.action.T_robot_flange[2, 3] == pytest.approx(contact[2, 3] + limits.stand_lift_slow_mm)
    assert rest.action.T_robot_flange[2, 3] == pytest.approx(contact[2, 3] + limits.stand_lift_mm)
    assert rest.action.speed == "fast" and rest.start_s == pytest.approx(slow.end_s)
    whole_slow = replace(limits, stand_lift_slow_mm=limits.stand_lift_mm)
    only = plan_retrieval(constants, whole_slow)
    assert "lift_clear" not in {s.name for s in only.steps}
    assert only.step("lift_cups").duration_s > slow.duration_s + rest.duration_s


def test_a_retrieval_from_the_park_pose_starts_with_the_rise_into_contact(constants, limits, workspace):
    parked = plan_retrieval(constants, limits, start=park_state(constants, limits), workspace=workspace)
    assert parked.ok, parked.reasons
    assert [s.name for s in parked.steps][:2] == ["stand_contact", "pads_on"]
    assert parked.steps[0].start_s == pytest.approx(0.0)
    from_neutral = plan_retrieval(constants, limits, workspace=workspace)
    assert from_neutral.step("to_stand").duration_s > 2.0
    assert parked.duration_s == pytest.approx(from_neutral.duration_s - from_neutral.step("to_stand").duration_s)
    np.testing.assert_allclose(parked.final_state().T_robot_flange, neutral_pose(limits), atol=1e-9)


def test_park_goes_from_neutral_to_below_the_stand_and_needs_folded_arms(constants, limits, workspace):
    plan = plan_park(constants, limits, workspace=workspace)
    assert plan.ok and [s.name for s in plan.steps] == ["to_park"], plan.reasons
    assert plan.steps[0].phase == "retracting" and plan.steps[0].action.speed == "transfer"
    np.testing.assert_allclose(plan.final_state().T_robot_flange, park_pose(limits), atol=1e-9)
    np.testing.assert_allclose(park_pose(limits)[2, 3], stand_contact_pose(limits)[2, 3] - limits.stand_approach_below_mm)
    assert not plan_park(constants, limits, start=park_state(constants, limits)).steps  # already parked
    unfolded = folded_state(constants, neutral_pose(limits))
    unfolded = type(unfolded)(unfolded.T_robot_flange, unfolded.x_L_mm + 10.0, unfolded.theta_rad)
    refused = plan_park(constants, limits, start=unfolded)
    assert not refused.ok and "folded" in refused.reasons[0]


def test_an_unknown_speed_class_is_refused():
    with pytest.raises(ValueError, match="speed"):
        RobotMove(np.eye(4), "warp", 100.0)
    Step("s", "retrieving", RobotMove(np.eye(4), "transfer", 100.0), 1.0)  # the third class is known
