"""A second rise on a rotary platform, planned like the first (core/planning/conveyor_reattach.py): the
drop that uncovers the tips for the cameras, and the plan with the retry inserted, checked as the plan."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.planning.conveyor import plan_conveyor_application
from core.planning.conveyor_reattach import (conveyor_reattach_plan, conveyor_reattach_reasons, rise_start_pose,
                                             sight_clear_drop_mm)
from core.planning.validation import validate
from core.planning.conveyor import workspace_in_C
from tests.core.planning.test_conveyor import CENTRE, _prediction

CAMERAS = np.array([[1168.5, 60.0, 115.3], [1168.5, 126.0, 115.3]])   # the lab's floor pair, about
RADIUS_MM = 20.0


def _crossings(tips, cameras, cups_xy, top_z, radius, samples=4000):
    """How far below `top_z` (the cups' openings) a camera → tip segment reaches inside a cup's disc: > 0
    means it passes through a cup (−inf: no segment crosses a disc)."""
    worst = -np.inf
    s = np.linspace(0.0, 1.0, samples)[:, None]
    for c in cameras:
        for p in tips:
            points = p + s * (c - p)
            for q in cups_xy:
                inside = np.hypot(*(points[:, :2] - q).T) <= radius
                if np.any(inside):
                    worst = max(worst, float(top_z - np.min(points[inside, 2])))
    return worst


tip_sets = st.lists(st.tuples(st.floats(1500.0, 1800.0), st.floats(-120.0, 180.0), st.floats(600.0, 700.0)),
                    min_size=1, max_size=4)


@settings(max_examples=60, deadline=None)
@given(tips=tip_sets, below=st.floats(5.0, 200.0))
def test_lowered_by_the_drop_no_line_of_sight_crosses_a_cup_and_a_mm_less_one_does(tips, below):
    tips = np.array(tips)
    cups = tips[:, :2]
    top = float(tips[:, 2].min()) - below   # cup openings `below` under the lowest tip
    drop = sight_clear_drop_mm(tips, CAMERAS, cups, top, RADIUS_MM, margin_mm=0.0)
    assert drop >= 0.0
    assert _crossings(tips, CAMERAS, cups, top - drop, RADIUS_MM) <= 0.05   # every line passes above every cup
    if drop > 1.0:   # and the drop is no more than needed
        assert _crossings(tips, CAMERAS, cups, top - drop + 1.0, RADIUS_MM) > 0.0


def test_the_front_tips_lines_pass_through_the_rear_cups_at_the_rise_start():
    """At the rise's start (openings 30 mm under the lowest tip) the stroke alone is not enough."""
    tips = np.array([[1595.0, 102.0, 676.0], [1725.0, 142.0, 680.0], [1595.0, 12.0, 676.0], [1725.0, -28.0, 680.0]])
    drop = sight_clear_drop_mm(tips, CAMERAS, tips[:, :2], 676.0 - 30.0, RADIUS_MM)
    assert drop > 65.0


def test_a_camera_above_a_tip_is_refused():
    with pytest.raises(ValueError, match="cameras_mm"):
        sight_clear_drop_mm([[1600.0, 0.0, 600.0]], [[1200.0, 0.0, 700.0]], [[1600.0, 0.0]], 570.0, 20.0)


def _plan(constants, limits, workspace):
    predict = _prediction(85.0)
    plan = plan_conveyor_application(predict, CENTRE[:2], predict.platform.omega_rad_s, constants, limits,
                                     t_on_s=1.5, workspace=workspace)
    assert plan.ok, plan.reasons
    return plan


def _retry(plan, limits, *, late_s=0.0, drop_mm=120.0, measure_s=1.2, attempt=1):
    top = np.array(plan.step("rise").action.T_robot_flange)
    start = rise_start_pose(plan)
    low = start.copy()
    low[2, 3] -= drop_mm
    return conveyor_reattach_plan(plan, start_s=plan.step("rise").end_s + late_s, T_top=top, T_rise_start=start,
                                  T_remeasure=low, measure_s=measure_s, limits=limits, attempt=attempt)


def test_the_retry_sits_between_the_rise_and_the_release_and_the_rest_slides_by_its_cost(constants, limits, workspace):
    plan = _plan(constants, limits, workspace)
    rise = plan.step("rise")
    start = rise_start_pose(plan)
    np.testing.assert_allclose(start[2, 3], np.array(rise.action.T_robot_flange)[2, 3] - limits.stroke_mm, atol=1e-6)
    retry = _retry(plan, limits, late_s=0.4)
    names = [s.name for s in retry.steps]
    chain = ["reattach1_down", "reattach1_remeasure", "reattach1_up", "reattach1_rise"]
    assert [n for n in names if n.startswith("reattach")] == chain
    steps = {s.name: s for s in retry.steps}
    assert steps["reattach1_down"].start_s == pytest.approx(rise.end_s + 0.4)
    for a, b in zip(chain, chain[1:]):
        assert steps[b].start_s == pytest.approx(steps[a].end_s)
    shift = retry.info["reattach_shift_s"]
    assert shift == pytest.approx(steps["reattach1_rise"].end_s - rise.end_s)
    for s in plan.steps:   # before the rise's end: as planned; after it: slid by the retry's cost, in order
        moved = retry.step(s.name)
        expected = s.start_s + (shift if s.start_s >= rise.end_s - 1e-9 else 0.0)
        assert moved.start_s == pytest.approx(expected) and moved.duration_s == s.duration_s
    assert steps["release"].after == ("reattach1_rise",)
    # the same checks as any plan in C (durations from the profiles, devices, the legs band, the ceiling)
    local = plan.info["conveyor_limits"]
    assert validate(retry, workspace_in_C(workspace), constants=constants, limits=local).ok


def test_a_roomy_workspace_holds_the_retry_and_a_tight_one_says_how_far_it_leaves(constants, limits, workspace):
    plan = _plan(constants, limits, workspace)
    roomy = dataclasses.replace(workspace, y_min_mm=-5000.0)
    assert conveyor_reattach_reasons(_retry(plan, limits), roomy, constants) == []
    long_wait = _retry(plan, limits, measure_s=30.0)   # 3 m of platform travel: past the downstream limit
    reasons = conveyor_reattach_reasons(long_wait, workspace, constants)
    assert reasons and all(r.startswith("re-attach conveyor") for r in reasons), reasons
    assert any("downstream" in r for r in reasons)


def test_a_second_retry_follows_the_first(constants, limits, workspace):
    plan = _plan(constants, limits, workspace)
    first = _retry(plan, limits)
    second = _retry(first, limits, attempt=2)
    steps = {s.name: s for s in second.steps}
    assert steps["reattach2_down"].start_s >= steps["reattach1_rise"].end_s - 1e-9
    assert steps["release"].after == ("reattach2_rise",)
    assert steps["release"].start_s == pytest.approx(steps["reattach2_rise"].end_s)
