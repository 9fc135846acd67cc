"""The mothership routine as plans: reachable and unreachable cows, the envelope, schedules, rotary."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.effector import folded_joints
from core.motion_profile import TrapezoidalProfile
from core.placement import plan_placement
from core.planning.envelope import envelope_violations
from core.planning.mothership import (
    PAD_OUTPUTS,
    cups_on_time_s,
    folded_state,
    neutral_pose,
    plan_application,
    plan_cycle,
    plan_retrieval,
    stand_contact_pose,
)
from core.planning.plan import (
    PHASES,
    Plan,
    RobotTrack,
    SetOutputs,
    resolve_start_times,
    sample_states,
    tracking_lag_mm,
    validate,
)
from core.tracking.platform import RotaryPlatform
from core.workspace import Workspace
from tests.core.planning.conftest import STALL, cow_tips


@pytest.mark.parametrize("schedule", ["sequential", "overlapped"])
def test_a_reachable_cow_gives_a_valid_plan_in_phase_order(limits, constants, workspace, schedule):
    plan = plan_cycle(cow_tips(), constants, limits, schedule=schedule, teats_known_s=3.0)
    check = validate(plan, workspace, constants=constants, limits=limits)
    assert check.ok, check.reasons
    # every step's phase is no earlier than the phases of the steps that ended before it started
    for step in plan.steps:
        for other in plan.steps:
            if other.end_s <= step.start_s - 1e-9 and other.phase != "waiting_for_teats":
                assert PHASES.index(other.phase) <= PHASES.index(step.phase) or other.phase == "retrieving"
    final = plan.final_state()
    np.testing.assert_allclose(final.T_robot_flange, neutral_pose(limits), atol=1e-9)
    x_home, th_home = folded_joints(constants)
    np.testing.assert_allclose(final.x_L_mm, x_home)
    np.testing.assert_allclose(final.theta_rad, th_home)
    pads = [s for s in plan.steps if isinstance(s.action, SetOutputs)]
    assert [set(s.action.outputs.values()) for s in pads] == [{True}, {False}]
    assert set(pads[0].action.outputs) == set(PAD_OUTPUTS)
    assert plan.step("pads_on").end_s <= plan.step("lift_cups").start_s + 1e-9


def test_the_cups_end_under_each_teat_at_the_top_of_the_stroke(limits, constants):
    tips = cow_tips(rear_gap=70.0, front_gap=150.0, yaw_deg=8.0)
    plan = plan_application(tips, constants, limits, schedule="overlapped")
    from core.effector import cup_positions_robot
    rise = plan.step("rise")
    T, x_L, theta = sample_states(plan, [rise.end_s], limits)
    cups = cup_positions_robot(constants, T[0], x_L[0], theta[0])
    np.testing.assert_allclose(cups[:, :2], tips[:, :2], atol=1e-6)
    np.testing.assert_allclose(cups[:, 2], tips[:, 2].min() - limits.clearance_mm + limits.stroke_mm, atol=1e-9)


@pytest.mark.parametrize(("tips", "reason"), [
    (cow_tips(front_gap=420.0), "arm 2"),
    (cow_tips(front_rear=0.0), "degenerate"),
])
def test_an_unreachable_placement_is_a_plan_with_reasons(limits, constants, tips, reason):
    for schedule in ("sequential", "overlapped"):
        plan = plan_application(tips, constants, limits, schedule=schedule)
        assert not plan.ok and plan.steps == ()
        assert any(r.startswith("placement:") and reason in r for r in plan.reasons), plan.reasons
        cycle = plan_cycle(tips, constants, limits, schedule=schedule)
        assert not cycle.ok and cycle.steps == ()


def test_teats_too_close_to_the_legs_for_the_unfolded_arms_are_unreachable(limits, constants):
    # the legs reach up to the rear teats and the rear cups must swing out past ±57.5 mm
    tight = dataclasses.replace(limits, legs_to_behind_rear_teats_mm=0.0)
    plan = plan_application(cow_tips(rear_gap=115.0), constants, tight)
    assert not plan.ok
    assert any("envelope: with the arms at their targets" in r for r in plan.reasons)


def test_workspace_refusal_gives_a_plan_with_the_reason(limits, constants):
    small = Workspace(200.0, 1500.0, -1200.0, 1200.0, 100.0, 1500.0)
    plan = plan_application(cow_tips(), constants, limits, workspace=small)
    assert not plan.ok and plan.steps == ()
    assert any("x_max_mm = 1500.0" in r and "approach" in r for r in plan.reasons)
    assert plan.info["refused_steps"]


def _naive(plan: Plan) -> Plan:
    """The overlapped plan with every arm move started with the approach (no envelope wait)."""
    steps = [dataclasses.replace(s, delay_s=0.0) if s.name.startswith("position_") else s for s in plan.steps]
    return dataclasses.replace(plan, steps=resolve_start_times(steps, plan.t0_s))


def test_naive_overlap_would_unfold_between_the_legs_and_the_builder_avoids_it(limits, constants, workspace):
    tips = cow_tips(rear_gap=110.0, front_gap=200.0)  # rear cups must swing out beyond ±57.5 mm
    plan = plan_application(tips, constants, limits, schedule="overlapped")
    assert validate(plan, workspace, constants=constants, limits=limits).ok
    naive = _naive(plan)
    check = validate(naive, workspace, constants=constants, limits=limits)
    assert not check.ok
    assert any(r.startswith("envelope:") and "during approach" in r for r in check.reasons), check.reasons
    # the builder still overlaps: the servos start before the approach ends, the linear axes with it
    approach = plan.step("approach")
    assert plan.step("position_linear").start_s == pytest.approx(approach.start_s)
    for name in ("position_servos_front", "position_servos_rear"):
        assert approach.start_s < plan.step(name).start_s < approach.end_s


def test_the_builder_plan_keeps_the_envelope_at_fine_sampling(limits, constants):
    plan = plan_application(cow_tips(rear_gap=110.0, front_gap=210.0, yaw_deg=-12.0), constants, limits)
    times = np.arange(plan.t0_s, plan.end_s, 0.002)
    T, x_L, theta = sample_states(plan, times, limits)
    bad, worst = envelope_violations(plan.envelope, constants, T, x_L, theta)
    assert not bad.any(), float(worst.max())
    assert worst.max() > -40.0  # the check is not vacuous: parts come close to the legs


def test_narrow_teats_may_unfold_from_the_start(limits, constants):
    plan = plan_application(cow_tips(rear_gap=60.0, front_gap=120.0, front_rear=100.0), constants, limits)
    # rear cups stay within ±(30 + 22) mm: no reason to wait for them
    assert plan.step("position_servos_rear").delay_s < plan.step("approach").duration_s


def _cow(rng):
    return cow_tips(rear_gap=rng.uniform(60, 120), front_gap=rng.uniform(120, 220), front_rear=rng.uniform(100, 160),
                    height=rng.uniform(291, 552), yaw_deg=rng.uniform(-15, 15),
                    centre=STALL[:2] + rng.normal(0, 20, size=2))


@settings(max_examples=6)
@given(seed=st.integers(0, 10_000))
def test_both_schedules_valid_and_overlapped_never_slower(limits, constants, workspace, seed):
    tips = _cow(np.random.default_rng(seed))
    plans = {s: plan_cycle(tips, constants, limits, schedule=s, teats_known_s=2.0) for s in ("sequential", "overlapped")}
    for plan in plans.values():
        assert validate(plan, workspace, constants=constants, limits=limits).ok
    assert cups_on_time_s(plans["overlapped"], 2.0) <= cups_on_time_s(plans["sequential"], 2.0) + 1e-9
    apps = {s: plan_application(tips, constants, limits, schedule=s) for s in plans}
    assert apps["overlapped"].step("release").end_s <= apps["sequential"].step("release").end_s + 1e-9


def test_durations_are_the_trapezoid_formula(limits, constants):
    plan = plan_application(cow_tips(), constants, limits, schedule="sequential")
    a_r = limits.robot_acceleration_mm_s2
    assert plan.step("rise").duration_s == pytest.approx(
        TrapezoidalProfile(limits.stroke_mm, limits.robot_slow_speed_mm_s, a_r).duration_s)
    approach = plan.step("approach")
    entry = approach.action.waypoints[0]
    start = neutral_pose(limits)
    legs = [np.linalg.norm(entry[:3, 3] - start[:3, 3]),
            np.linalg.norm(approach.action.T_robot_flange[:3, 3] - entry[:3, 3])]
    rotation = abs(plan.info["placement"].phi_rad) * limits.robot_rotation_radius_mm
    expected = (TrapezoidalProfile(max(legs[0], rotation), limits.robot_fast_speed_mm_s, a_r).duration_s
                + TrapezoidalProfile(legs[1], limits.robot_fast_speed_mm_s, a_r).duration_s)
    assert approach.duration_s == pytest.approx(expected)
    placement = plan.info["placement"]
    x = placement.x_L_mm
    length = float(np.linalg.norm(x))
    path_accel = limits.linear_acceleration_mm_s2 * length / float(np.max(np.abs(x)))
    assert plan.step("position_linear").duration_s == pytest.approx(
        TrapezoidalProfile(length, limits.linear_speed_mm_s, path_accel).duration_s)
    _, th_home = folded_joints(constants)
    assert plan.step("position_servos").duration_s == pytest.approx(max(
        TrapezoidalProfile(abs(d), limits.servo_speed_rad_s, limits.servo_acceleration_rad_s2).duration_s
        for d in placement.theta_rad - th_home))
    assert plan.step("release").duration_s == limits.vacuum_release_s
    # sequential: each step after the last
    steps = plan.steps
    for before, after in zip(steps, steps[1:]):
        assert after.start_s == pytest.approx(before.end_s)


def test_retrieval_picks_the_cups_at_the_stand_and_folds_first(limits, constants, workspace):
    x_home, th_home = folded_joints(constants)
    start = folded_state(constants, neutral_pose(limits))
    unfolded = dataclasses.replace(start, x_L_mm=x_home + 40.0, theta_rad=th_home + 0.2)
    plan = plan_retrieval(constants, limits, start=unfolded, t0_s=1.0)
    assert validate(plan, workspace, constants=constants, limits=limits).ok
    assert {"fold_linear", "fold_servos"} <= {s.name for s in plan.steps}
    contact = plan.step("stand_contact")
    assert set(contact.after) >= {"fold_linear", "fold_servos", "to_stand"}
    np.testing.assert_allclose(contact.action.T_robot_flange, stand_contact_pose(limits))
    assert contact.action.speed == "slow"
    assert plan.t0_s == 1.0 and plan.steps[0].start_s == 1.0
    assert all(s.phase == "retrieving" for s in plan.steps)


def test_overlapped_cycle_hides_retrieval_behind_the_wait_for_teats(limits, constants):
    retrieval_s = plan_retrieval(constants, limits).duration_s
    late = plan_cycle(cow_tips(), constants, limits, schedule="overlapped", teats_known_s=retrieval_s + 2.0)
    assert late.step("wait_for_teats").duration_s == pytest.approx(2.0)
    early = plan_cycle(cow_tips(), constants, limits, schedule="overlapped", teats_known_s=retrieval_s)
    seq = plan_cycle(cow_tips(), constants, limits, schedule="sequential", teats_known_s=retrieval_s)
    assert cups_on_time_s(early, retrieval_s) == pytest.approx(cups_on_time_s(late, retrieval_s + 2.0))
    assert cups_on_time_s(seq, retrieval_s) > cups_on_time_s(early, retrieval_s) + retrieval_s - 1e-6
    assert seq.step("to_stand").start_s == pytest.approx(retrieval_s)


def _rotary_predictor(tips0, omega_rad_s, radius_mm, reference_time_s=0.0):
    """Tips carried by a platform turning at ω (ω > 0 carries the cow towards −y), tips0 at reference_time_s."""
    platform = RotaryPlatform.from_radius(omega_rad_s, radius_mm, tips0.mean(axis=0), reference_time_s=reference_time_s)
    calls = []

    def predict(t_s):
        calls.append(t_s)
        T = platform.T_robot_stall(t_s)
        return tips0 @ T[:3, :3].T + T[:3, 3]
    return predict, calls


@pytest.mark.parametrize(("schedule", "stall_mm_s"), [("sequential", 50.0), ("overlapped", 100.0)])
def test_rotary_targets_are_predicted_at_arrival_and_the_robot_follows(limits, constants, schedule, stall_mm_s):
    tips0 = cow_tips()
    predict, calls = _rotary_predictor(tips0, stall_mm_s / 6000.0, 6000.0)  # a 6 m platform
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule=schedule, predict_tips_at=predict)
    assert plan.ok, plan.reasons
    assert calls, "the predictor was never asked"
    assert {"approach", "enter", "rise", "hold_release", "retract_down", "leave", "retract_out"} <= {
        s.name for s in plan.steps}
    # the tracked entry ends under the teats as they are when it ends
    enter = plan.step("enter")
    assert isinstance(enter.action, RobotTrack) and len(enter.action.segments) > 1
    arrive = plan_placement(predict(enter.end_s), constants, clearance_mm=limits.clearance_mm)
    np.testing.assert_allclose(enter.action.T_robot_flange, arrive.T_robot_flange, atol=0.5)
    # not where the teats were when they were measured: the stall moved meanwhile
    static = plan_placement(tips0, constants, clearance_mm=limits.clearance_mm)
    moved = np.linalg.norm(enter.action.T_robot_flange[:2, 3] - static.T_robot_flange[:2, 3])
    assert moved == pytest.approx(stall_mm_s * (enter.end_s - plan.t0_s), rel=0.05)
    # the rise ends under the teats as they are at the end of the rise
    rise = plan.step("rise")
    top = plan_placement(predict(rise.end_s), constants, clearance_mm=limits.clearance_mm)
    np.testing.assert_allclose(rise.action.T_robot_flange[:2, 3], top.T_robot_flange[:2, 3], atol=0.5)
    # each segment's stall-relative pose, carried by the stall to its time, is its robot pose
    for step in plan.steps:
        if isinstance(step.action, RobotTrack):
            for seg in step.action.segments:
                M = plan.envelope.T_robot_stall([seg.stall_time_s])[0]
                np.testing.assert_allclose(M @ seg.T_stall_flange, seg.T_robot_flange, atol=1e-9)
                assert seg.stall_time_s == pytest.approx(step.start_s + seg.start_offset_s
                                                         + (step.end_s - step.start_s) / len(step.action.segments))
    # during the rise the cups stray from the teats by at most the rest-to-rest excursion v²/2a
    from core.effector import cup_positions_robot
    times = np.linspace(rise.start_s, rise.end_s, 25)
    T, x_L, theta = sample_states(plan, times, follow)
    errors = [np.linalg.norm(cup_positions_robot(constants, T[i], x_L[i], theta[i])[:, :2] - predict(t)[:, :2],
                             axis=1).max() for i, t in enumerate(times)]
    bound = (stall_mm_s ** 2 + follow.robot_slow_speed_mm_s ** 2) / (2 * follow.robot_acceleration_mm_s2)
    assert 0.3 * bound < max(errors) < bound + 0.5


@pytest.mark.parametrize("schedule", ["sequential", "overlapped"])
def test_a_slow_platform_gives_a_valid_following_plan(limits, constants, workspace, schedule):
    tips0 = cow_tips(centre=(1660.0, 400.0))
    predict, _ = _rotary_predictor(tips0, 50.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule=schedule, predict_tips_at=predict)
    check = validate(plan, workspace, constants=constants, limits=follow)
    assert check.ok, check.reasons
    # the legs band moves with the cow: the same plan against a cow standing still is refused
    assert plan.envelope.moving
    frozen = dataclasses.replace(plan.envelope, track_t_s=None, track_origin_xy_mm=None, track_phi_rad=None)
    reasons = validate(dataclasses.replace(plan, envelope=frozen), workspace, constants=constants,
                       limits=follow).reasons
    assert any("tracking move needs the stall's motion" in r for r in reasons)
    assert any(r.startswith("envelope:") for r in reasons)


UPSTREAM = (1660.0, 1500.0)  # the platform carries the cow towards −y: +y is upstream (y_max = 1200)


@pytest.mark.parametrize("schedule", ["sequential", "overlapped"])
def test_a_typical_rotary_speed_gives_valid_plans_for_both_schedules(limits, constants, workspace, schedule):
    # 0.1 m/s at the stall, teats known with the cow upstream: tracked the whole way under her
    tips0 = cow_tips(centre=UPSTREAM)
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule=schedule, predict_tips_at=predict, workspace=workspace)
    assert plan.ok, plan.reasons
    assert validate(plan, workspace, constants=constants, limits=follow).ok
    lags = tracking_lag_mm(plan, follow)
    assert set(lags) >= {"enter", "rise", "hold_release", "retract_down", "leave"}
    # the excursion of rest-to-rest segments: about v_stall·v_robot / 2a, well under the 12 mm of
    # a single rest-to-rest entry, and no more than the tracking speed allows
    v = math.hypot(100.0, follow.track_speed_mm_s)
    # (+1.5 mm: the platform's arc and yaw between segment ends)
    assert max(lags.values()) < v * v / (2 * follow.robot_acceleration_mm_s2) + 1.5
    t = np.arange(plan.t0_s, plan.end_s, 0.005)  # finer than the validator samples
    T, x_L, theta = sample_states(plan, t, follow)
    bad, worst = envelope_violations(plan.envelope, constants, T, x_L, theta, times_s=t)
    assert not bad.any(), float(worst.max())
    assert worst.max() > -3.0  # the tracking uses most of the slack: the check is not vacuous


def test_overlapped_tracking_is_faster_at_a_typical_rotary_speed(limits, constants, workspace):
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    tips0 = cow_tips(centre=UPSTREAM)
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    apps = {s: plan_application(tips0, constants, follow, schedule=s, predict_tips_at=predict)
            for s in ("sequential", "overlapped")}
    assert apps["overlapped"].step("release").end_s < apps["sequential"].step("release").end_s - 1.0
    # the whole cycle, teats known with the cow upstream as the overlapped retrieval ends: the
    # overlapped cycle fits the workspace; the sequential one fetches the cups only then (Fig. 2.10)
    # and the platform carries the cow out of reach meanwhile — refused with how much earlier
    known = plan_retrieval(constants, follow).duration_s
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0, reference_time_s=known)
    overlapped = plan_cycle(tips0, constants, follow, schedule="overlapped", predict_tips_at=predict,
                            workspace=workspace, teats_known_s=known)
    assert overlapped.ok, overlapped.reasons
    assert validate(overlapped, workspace, constants=constants, limits=follow).ok
    sequential = plan_cycle(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                            workspace=workspace, teats_known_s=known)
    assert not sequential.ok
    assert any(r.startswith("rotary workspace:") and "s earlier" in r for r in sequential.reasons)


def _late_segments(plan: Plan, name: str, dwell_s: float, limits) -> Plan:
    """The plan with every segment of one tracking step sent `dwell_s` late (a slow executor)."""
    steps = []
    for s in plan.steps:
        if s.name == name:
            a = s.action
            segments = tuple(dataclasses.replace(seg, start_offset_s=seg.start_offset_s + (k + 1) * dwell_s)
                             for k, seg in enumerate(a.segments))
            a = RobotTrack(segments, a.relative_speed_mm_s)
            s = dataclasses.replace(s, action=a, duration_s=s.duration_s + len(segments) * dwell_s)
        steps.append(s)
    return dataclasses.replace(plan, steps=resolve_start_times(steps, plan.t0_s))


def test_the_validator_refuses_tracking_that_lags_out_of_the_envelope(limits, constants, workspace):
    tips0 = cow_tips(centre=UPSTREAM)
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict)
    assert validate(plan, workspace, constants=constants, limits=follow).ok
    # an executor that dwells 40 ms before each MOVEL falls 4 mm further behind the stall per segment
    late = _late_segments(plan, "enter", 0.04, follow)
    reasons = validate(late, workspace, constants=constants, limits=follow).reasons
    assert any(r.startswith("envelope:") and "during enter" in r and "tracking move" in r for r in reasons), reasons
    assert tracking_lag_mm(late, follow)["enter"] > tracking_lag_mm(plan, follow)["enter"] + 3.0
    # entering at 200 mm/s relative to the cow: each segment strays ≈ 100·224/2000 ≈ 11 mm sideways
    fast = dataclasses.replace(follow, track_speed_mm_s=200.0)
    refused = plan_application(tips0, constants, fast, schedule="sequential", predict_tips_at=predict,
                               workspace=workspace)
    assert not refused.ok and refused.steps == ()
    assert any(r.startswith("envelope:") and "tracking move" in r for r in refused.reasons), refused.reasons


def test_tracking_segments_overlapping_in_time_are_refused(limits, constants, workspace):
    tips0 = cow_tips(centre=UPSTREAM)
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict)
    steps = []
    for s in plan.steps:  # every segment of the exit sent 50 ms before the previous one has ended
        if s.name == "leave":
            segments = tuple(dataclasses.replace(seg, start_offset_s=max(0.0, seg.start_offset_s - 0.05))
                             for seg in s.action.segments)
            s = dataclasses.replace(s, action=RobotTrack(segments, s.action.relative_speed_mm_s))
        steps.append(s)
    late = dataclasses.replace(plan, steps=tuple(steps))
    reasons = validate(late, workspace, constants=constants, limits=follow).reasons
    assert any("one move at a time" in r for r in reasons), reasons


def test_rotary_workspace_downstream_is_refused_with_how_much_earlier(limits, constants, workspace):
    # the cow known at the stall origin (y = 57 mm): by the time the robot has left her, the
    # platform has carried it past y_min
    tips0 = cow_tips()
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                            workspace=workspace)
    assert not plan.ok and plan.steps == ()
    reason = next(r for r in plan.reasons if r.startswith("rotary workspace:"))
    assert "y_min_mm = -1200" in reason and "s earlier" in reason and "further upstream" in reason
    lo = min(p[1, 3] for s in plan.info["refused_steps"] if hasattr(s.action, "path") for p in s.action.path)
    assert lo < workspace.y_min_mm
    # a wider workspace takes the same cow
    wide = Workspace(200.0, 1900.0, -2500.0, 1200.0, 100.0, 1500.0)
    assert plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                            workspace=wide).ok


def test_rotary_workspace_upstream_waits_for_the_stall(limits, constants, workspace):
    # known while the cow is still beyond y_max: the application waits until the entry is in reach
    tips0 = cow_tips(centre=(1660.0, 1900.0))
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    plan = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                            workspace=workspace)
    assert plan.ok, plan.reasons
    wait = plan.steps[0]
    assert wait.name == "wait_for_stall" and wait.duration_s > 0.5
    assert plan.step("approach").start_s == pytest.approx(wait.end_s)
    ys = [p[1, 3] for s in plan.steps if hasattr(s.action, "path") for p in s.action.path]
    assert workspace.y_min_mm <= min(ys) and max(ys) <= workspace.y_max_mm
    assert max(ys) > workspace.y_max_mm - 150.0  # it waited about as little as it could
    assert validate(plan, workspace, constants=constants, limits=follow).ok


def test_a_cows_own_hock_width_buys_a_faster_tracked_entry(limits, constants, workspace):
    tips0 = cow_tips(centre=UPSTREAM)
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    follow = dataclasses.replace(limits, rotary_follow_stall=True)
    worst = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                             workspace=workspace)
    own = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                           workspace=workspace, hock_width_mm=184.0)
    assert worst.ok and own.ok, (worst.reasons, own.reasons)
    assert worst.info["half_width_mm"] == limits.envelope_half_width_mm
    assert own.info["half_width_mm"] == pytest.approx(184.0 / 2 - limits.hock_margin_mm)
    assert own.envelope.half_width_mm == pytest.approx(87.0)
    assert own.step("enter").action.relative_speed_mm_s == pytest.approx(limits.track_speed_max_mm_s)
    assert own.step("release").end_s < worst.step("release").end_s - 2.0
    # switched off, the record is ignored
    off = dataclasses.replace(follow, per_cow_hock_width=False)
    ignored = plan_application(tips0, constants, off, schedule="sequential", predict_tips_at=predict,
                               hock_width_mm=184.0)
    assert ignored.envelope.half_width_mm == limits.envelope_half_width_mm
    with pytest.raises(ValueError, match="hock_width_mm"):
        plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict, hock_width_mm=8.0)
    # a cow narrower than the worst case (after the margin) cannot be tracked at 0.1 m/s at all
    narrow = plan_application(tips0, constants, follow, schedule="sequential", predict_tips_at=predict,
                              hock_width_mm=116.0)
    assert not narrow.ok and any("cannot be tracked" in r for r in narrow.reasons), narrow.reasons


def test_a_narrow_cows_own_hock_width_narrows_the_band_for_the_static_rig(limits, constants, workspace):
    tips = cow_tips(rear_gap=110.0, front_gap=200.0)
    wide = plan_application(tips, constants, limits, hock_width_mm=250.0)
    narrow = plan_application(tips, constants, limits, hock_width_mm=116.0)
    assert narrow.envelope.half_width_mm == pytest.approx(53.0)
    for plan in (wide, narrow):
        assert validate(plan, workspace, constants=constants, limits=limits).ok
    # a wider cow lets the rear servos start earlier
    assert wide.step("position_servos_rear").start_s <= narrow.step("position_servos_rear").start_s


def test_without_follow_the_static_plan_ignores_the_stall(limits, constants):
    tips0 = cow_tips()
    static = plan_application(tips0, constants, limits)
    assert "follow_release" not in {s.name for s in static.steps}
    predict, _ = _rotary_predictor(tips0, 100.0 / 6000.0, 6000.0)
    predicted = plan_application(tips0, constants, limits, predict_tips_at=predict)
    assert "follow_release" not in {s.name for s in predicted.steps}
    d = np.linalg.norm(predicted.step("approach").action.T_robot_flange[:2, 3]
                       - static.step("approach").action.T_robot_flange[:2, 3])
    assert d > 100.0  # predicted at arrival even without following


def test_bad_inputs_are_value_errors(limits, constants):
    with pytest.raises(ValueError, match="teats_robot_mm"):
        plan_application(np.zeros((3, 3)), constants, limits)
    with pytest.raises(ValueError, match="schedule"):
        plan_application(cow_tips(), constants, limits, schedule="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="limits"):
        plan_application(cow_tips(), constants, {"robot": {}})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"predict_tips_at"):
        plan_application(cow_tips(), constants, limits, predict_tips_at=lambda t: [[math.nan] * 3] * 4)
