"""A rotary job whose retrieval ends late: the stall has gone on downstream meanwhile, and the plan made
for the instant the controller actually starts tracking her finds no valid plan — the job aborts with
the planner's reasons (not a fault), the cups stay held, the robot retracts (TRACK OFF) and nothing latches."""

import re
from dataclasses import replace

import pytest

from core.planning.conveyor import plan_conveyor_application
from core.planning.mothership import plan_retrieval
from core.tracking.platform import RotaryPlatform, StallPrediction
from server.executor import JobExecutor
from server.executor.cups import CUP_STATES
from tests.server.executor.conftest import rotary_lab

SPARE_S = 3.0          # how much later than planned the application may start and still be valid
PLANNED_AFTER_S = 2.5  # the executor plans its application for about this long after the retrieval's end


def _cups_accounted(cups) -> None:
    assert [c["cup"] for c in cups] == [1, 2, 3, 4]
    assert all(c["state"] in CUP_STATES for c in cups), cups


def _lead_s(lab, limits, executor, tips, platform, t0):
    """A lead (s until the stall is where `tips` are) with which the application tracked from t0 is
    valid with SPARE_S to spare before the planner refuses a later start as carrying the arm past the
    downstream workspace limit (its reason says how much earlier it must start)."""
    start = plan_retrieval(lab.effector, limits, start=executor.device_state(), workspace=lab.robot.workspace)
    lead = 0.0
    for _ in range(3):
        predict = StallPrediction(platform, tips, t0 + lead)
        plan = plan_conveyor_application(predict, platform.centre_mm[:2], platform.omega_rad_s, lab.effector, limits,
                                         t_on_s=t0, t0_s=t0 + 0.5, schedule="overlapped",
                                         start=start.final_state(), workspace=lab.robot.workspace)
        earlier = [re.search(r"must start ([0-9.]+) s earlier", r) for r in plan.reasons]
        earlier = [float(m.group(1)) for m in earlier if m]
        if not plan.reasons:
            return lead
        if not earlier:
            pytest.fail(f"the planner refused for another reason: {plan.reasons}")
        lead += earlier[0] + SPARE_S
    pytest.fail("no lead found")


def test_a_late_start_without_a_valid_plan_aborts_with_the_planners_reasons():
    with rotary_lab() as (lab, limits):
        executor = JobExecutor(lab, limits)
        try:
            world, clock = lab.world, lab.clock
            tips = world.true_tips_robot(clock.now_s())
            retrieval_s = plan_retrieval(lab.effector, limits, start=executor.device_state(),
                                         workspace=lab.robot.workspace).duration_s
            platform = RotaryPlatform.from_radius(100.0 / 8000.0, 8000.0, tips.mean(axis=0))
            lead = _lead_s(lab, limits, executor, tips, platform, clock.now_s() + retrieval_s + PLANNED_AFTER_S)
            # the lead counts from now, not from before the search above (its planning took clock time too)
            predict = StallPrediction(platform, tips, clock.now_s() + retrieval_s + PLANNED_AFTER_S + lead)
            # the robot runs slower than planned (its speed override well down): the retrieval ends seconds
            # late, the stall has gone on downstream and the plan for the actual start cannot follow her
            robot = lab.twins["robot"].physics
            robot.params = replace(robot.params, max_speed_mm_s=0.4 * limits.robot_fast_speed_mm_s)
            job_id = executor.start_job(schedule="overlapped", teats_robot_mm=tips, predict_tips_at=predict)
            job = executor.wait(job_id, 60.0)
            assert job["state"] == "aborted", (job["state"], job["reason"])
            assert "found no valid plan" in job["reason"] and "must start" in job["reason"], job["reason"]
            refused = job["planned"]["replan_refused"]
            assert refused and all(r in job["reason"] for r in refused)
            assert job["retracted"], job["reason"]
            assert lab.robot.tracking_state()[0] == "OFF"
            assert executor.state()["latched_by"] is None
            _cups_accounted(job["cups"])
            assert all(c["state"] in ("held", "stand") for c in job["cups"]), job["cups"]
        finally:
            executor.close()
