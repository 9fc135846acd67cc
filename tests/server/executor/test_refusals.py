"""Plans and targets the executor refuses, with the reason, before a single byte goes to a device."""

import dataclasses
import math

import numpy as np
import pytest

from core.effector import EffectorConstants, flange_pose
from core.planning.envelope import LegsEnvelope
from core.planning.mothership import plan_retrieval
from core.planning.plan import Plan, RobotMove, RobotTrack, Step, TrackSegment, Wait
from drivers.config_files import load_toml
from core.workspace import Workspace
from server.executor import NoValidPlanError, TargetGuard, TargetRefusedError
from tests.server.executor.conftest import movel_count

WORKSPACE = Workspace(200.0, 1900.0, -1200.0, 1200.0, 100.0, 1500.0)


@pytest.fixture(scope="module")
def constants():
    return EffectorConstants.from_mapping(load_toml("effector.toml"))


def test_unreachable_teats_are_refused_with_the_placement_reasons(rig):
    lab, executor, _ = rig
    sent = len(lab.twins["robot"].received)
    tips = lab.world.true_tips_robot()
    wide = tips.copy()
    wide[[0, 1], 1] += 200.0  # the left teats 200 mm further left: no arm reaches them
    with pytest.raises(NoValidPlanError) as refused:
        executor.start_job(teats_robot_mm=wide)
    assert refused.value.reasons and any("placement" in r for r in refused.value.reasons), refused.value.reasons
    assert executor.jobs() == [] and executor.state()["state"] == "idle"
    assert [line for _, line in lab.twins["robot"].received[sent:] if not line.startswith((b"GET", b"STATUS"))] == []


def test_teats_beyond_the_workspace_are_refused_before_any_move_is_sent(rig):
    lab, executor, _ = rig
    before = movel_count(lab)
    far = lab.world.true_tips_robot() + np.array([500.0, 0.0, 0.0])  # flange would go past x_max = 1900 mm
    with pytest.raises(NoValidPlanError) as refused:
        executor.start_job(teats_robot_mm=far)
    assert any("workspace" in r and "x_max_mm" in r for r in refused.value.reasons), refused.value.reasons
    assert movel_count(lab) == before


def test_bad_teats_from_the_operator_leave_the_job_waiting(rig):
    lab, executor, _ = rig
    job_id = executor.start_job()
    far = lab.world.true_tips_robot() + np.array([500.0, 0.0, 0.0])
    with pytest.raises(NoValidPlanError):
        executor.provide_teats(job_id, far)
    assert executor.wait_for_state(job_id, "waiting_for_teats", 10.0) == "waiting_for_teats"
    executor.abort(job_id)
    assert executor.wait(job_id, 20.0)["state"] == "aborted"


def test_a_target_outside_the_workspace_is_refused_at_the_send_and_nothing_is_written(rig):
    lab, executor, _ = rig
    before = len(lab.twins["robot"].received)
    guard = TargetGuard(lab.robot.workspace, lab.effector)
    import threading
    with pytest.raises(TargetRefusedError, match="x_max_mm"):
        executor.actions.robot_move(flange_pose([2100.0, 0.0, 500.0], 0.0), 100.0, guard, threading.Event(), 1e12)
    assert len(lab.twins["robot"].received) == before


def test_check_plan_refuses_a_hand_made_plan_out_of_the_box(rig):
    lab, executor, _ = rig
    start = executor.device_state()
    move = RobotMove(flange_pose([2500.0, 0.0, 500.0], 0.0), "fast", 250.0)
    plan = Plan("hand-made", (Step("away", "approaching", move, 1.0),), start)
    reasons = executor.check_plan(plan)
    assert any("x_max_mm" in r for r in reasons)


def test_guard_refuses_outside_the_box_and_above_the_ceiling_only_under_the_cow(constants):
    envelope = LegsEnvelope(np.array([1600.0, 0.0]), 0.0, 1300.0 - 1600.0, 1540.0 - 1600.0, 57.5)
    guard = TargetGuard(WORKSPACE, constants, ceiling_flange_z_mm=500.0, envelope=envelope)
    assert guard.robot_reason(flange_pose([1500.0, 0.0, 480.0], 0.0)) is None
    assert "ceiling" in guard.robot_reason(flange_pose([1500.0, 0.0, 520.0], 0.0))
    # far behind the cow (the folded front short of the legs band) the ceiling does not apply
    assert guard.robot_reason(flange_pose([900.0, 0.0, 520.0], 0.0)) is None
    assert "z_min_mm" in guard.robot_reason(flange_pose([900.0, 0.0, 50.0], 0.0))
    assert "y_max_mm" in guard.robot_reason(flange_pose([900.0, 1300.0, 400.0], 0.0))
    bad = flange_pose([900.0, 0.0, 400.0], 0.0)
    bad[0, 3] = math.nan
    assert "finite" in guard.robot_reason(bad)


def test_guard_refuses_joint_targets_outside_their_limits(constants):
    guard = TargetGuard(WORKSPACE, constants)

    class Linear:
        travel_min_mm, travel_max_mm = 0.0, 160.0

    class Servo:
        min_angle_rad, max_angle_rad = math.radians(-30.0), math.radians(120.0)

    guard.check_linear([0.0, 10.0, 150.0, 160.0], Linear())
    with pytest.raises(TargetRefusedError, match="arm 3"):
        guard.check_linear([0.0, 10.0, 170.0, 0.0], Linear())
    with pytest.raises(TargetRefusedError, match="finite"):
        guard.check_linear([0.0, math.nan, 0.0, 0.0], Linear())
    guard.check_servo(0, math.radians(90.0), Servo())
    with pytest.raises(TargetRefusedError, match="arm 1"):
        guard.check_servo(0, math.radians(125.0), Servo())


def test_a_plan_with_an_unknown_action_is_refused(rig):
    lab, executor, _ = rig
    plan = plan_retrieval(lab.effector, executor.limits, start=executor.device_state(), workspace=lab.robot.workspace)
    step = dataclasses.replace(plan.steps[-1], action=Wait())
    object.__setattr__(step, "action", object())  # an action type newer than this executor
    bad = dataclasses.replace(plan, steps=plan.steps[:-1] + (step,))
    reasons = executor.check_plan(bad)
    assert any("does not know the action" in r for r in reasons), reasons


def test_a_robot_track_segment_chain_is_refused_it_is_retired(rig):
    """Rotary plans run with the controller tracking the platform; a RobotTrack chain is not run any more."""
    lab, executor, _ = rig
    plan = plan_retrieval(lab.effector, executor.limits, start=executor.device_state(), workspace=lab.robot.workspace)
    T = np.asarray(lab.robot.pose(), float)
    track = RobotTrack((TrackSegment(T, 50.0, 0.0, T, 0.0),))
    robot_step = next(s for s in plan.steps if s.devices == ("robot",))
    step = dataclasses.replace(robot_step)
    object.__setattr__(step, "action", track)
    bad = dataclasses.replace(plan, steps=tuple(step if s is robot_step else s for s in plan.steps))
    reasons = executor.check_plan(bad)
    assert any("no longer runs RobotTrack" in r and "conveyor_tracking" in r for r in reasons), reasons


def test_a_rotary_job_without_conveyor_tracking_is_refused_before_anything_moves(rig):
    lab, executor, _ = rig
    before = movel_count(lab)
    tips = lab.world.true_tips_robot()
    with pytest.raises(NoValidPlanError, match="controller tracking the platform"):
        executor.start_job(teats_robot_mm=tips, predict_tips_at=lambda t: tips)
    assert executor.jobs() == [] and movel_count(lab) == before
