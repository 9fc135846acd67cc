"""Tracking a stall that comes in from upstream, inside the workspace: the cow's own band, the refusal
with its reason when the routine does not fit, and the early leave while the linear axes fold."""

import dataclasses

import numpy as np
import pytest

from core.planning.mothership import _robot_y_extent_mm, plan_application
from core.planning.plan import RobotTrack, validate
from core.tracking.platform import RotaryPlatform, StallPrediction
from tests.core.planning.conftest import STALL, cow_tips

R_MM = 8000.0
VIEW_UPSTREAM_MM = 85.0   # where the floor cameras first see a stall (server/bench/bench_rotary.py)


def _clicked(speed_mm_s, hock_width_mm=None, upstream_mm=VIEW_UPSTREAM_MM):
    """Tips clicked at t = 0 with the stall `upstream_mm` upstream (+y) of its origin, and their prediction."""
    tips = cow_tips(centre=STALL[:2] + np.array([0.0, upstream_mm]))
    platform = RotaryPlatform(speed_mm_s / R_MM, np.array([STALL[0] + R_MM, STALL[1], 0.0]),
                              reference_time_s=upstream_mm / speed_mm_s)
    return tips, StallPrediction(platform, tips, 0.0, hock_width_mm)


@pytest.fixture
def follow(limits):
    return dataclasses.replace(limits, rotary_follow_stall=True)


def test_stall_prediction_carries_the_clicked_tips_with_the_platform():
    tips, predict = _clicked(100.0)
    np.testing.assert_allclose(predict(0.0), tips, atol=1e-9)
    moved = predict(2.0) - tips
    assert np.all(moved[:, 1] == pytest.approx(-200.0, abs=2.0))   # 0.1 m/s downstream (−y)
    platform = predict.platform
    np.testing.assert_allclose(platform.carry(tips, 0.0, 2.0), predict(2.0), atol=1e-9)


def test_the_worst_case_band_at_0_1_m_s_is_refused_with_how_far_it_goes(follow, constants, workspace):
    tips, predict = _clicked(100.0)
    plan = plan_application(tips, constants, follow, predict_tips_at=predict, workspace=workspace, t0_s=0.3)
    assert not plan.ok
    reason = plan.reasons[0]
    assert "rotary workspace" in reason and "y_min_mm = -1200 mm" in reason and "earlier" in reason, reason
    steps = plan.info["refused_steps"]
    lo, _ = _robot_y_extent_mm(dataclasses.replace(plan, steps=steps))
    assert lo < workspace.y_min_mm  # the refused plan really goes past the limit


def test_the_cows_own_hock_width_fits_the_same_stall_and_says_which_band(follow, constants, workspace):
    tips, predict = _clicked(100.0, hock_width_mm=184.0)
    plan = plan_application(tips, constants, follow, predict_tips_at=predict, workspace=workspace, t0_s=0.3)
    assert plan.ok, plan.reasons
    assert plan.info["band"].startswith("own hock width 184 mm")
    assert plan.info["half_width_mm"] == pytest.approx(87.0)
    lo, hi = _robot_y_extent_mm(plan)
    assert workspace.y_min_mm <= lo and hi <= workspace.y_max_mm
    assert validate(plan, workspace, constants=constants, limits=follow).ok
    tracked = [s for s in plan.steps if isinstance(s.action, RobotTrack)]
    assert {s.name for s in tracked} >= {"enter", "rise", "hold_release", "retract_down", "leave"}
    # the robot starts leaving once the servos have folded, while the linear axes finish
    assert plan.step("leave").start_s < plan.step("fold_linear").end_s
    assert plan.step("retract_out").start_s >= plan.step("fold_linear").end_s - 1e-9
    # the worst case is named when the record has no width
    slow_tips, slow = _clicked(50.0)
    worst = plan_application(slow_tips, constants, follow, predict_tips_at=slow, workspace=workspace, t0_s=0.3)
    assert worst.ok, worst.reasons
    assert worst.info["band"].startswith("worst case")


def test_a_later_start_with_the_stall_further_downstream_is_refused_not_clipped(follow, constants, workspace):
    tips, predict = _clicked(100.0, hock_width_mm=184.0)
    late = plan_application(tips, constants, follow, predict_tips_at=predict, workspace=workspace, t0_s=6.0)
    assert not late.ok and "rotary workspace" in late.reasons[0]
