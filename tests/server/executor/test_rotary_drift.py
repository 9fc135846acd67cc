"""Rotary safety on the twins: the robot standing still between the hind legs while the stall carries the
cow sideways aborts on the predicted drift before the band's slack is used up, and retracts following the
stall; a late re-plan that finds no valid plan aborts the job with the planner's reasons (not a fault)."""

import re
from dataclasses import replace

import numpy as np
import pytest

from core.planning.limits import MotionLimits
from core.planning.mothership import plan_application, plan_retrieval
from core.tracking.platform import RotaryPlatform, StallPrediction
from drivers.epos import objects as od
from drivers.lab import build_lab
from drivers.sim.clock import RealTimeClock
from server.bench.bench_rotary import run_rotary_cow
from server.executor import JobExecutor, prepare_lab
from server.executor.cups import CUP_STATES

STALL_MM_S = 30.0


def _lab(speed: float):
    lab = build_lab(clock=RealTimeClock(speed), seed=0)
    lab.connect()
    limits = replace(MotionLimits.from_mapping(lab.motion_table), rotary_follow_stall=True)
    prepare_lab(lab, limits)
    return lab, limits


def _slow_servo(lab, name: str, factor: float) -> None:
    """The drive runs its profile at `factor` of the velocity the driver configured (a drive whose
    parameters differ from what the executor planned with): its moves overrun their planned time."""
    twin = lab.twins[name]
    with twin._lock:  # noqa: SLF001 - the twin's own object dictionary
        twin._values[od.PROFILE_VELOCITY] = max(1, round(twin._values[od.PROFILE_VELOCITY] * factor))  # noqa: SLF001


def _cups_accounted(cups) -> None:
    assert [c["cup"] for c in cups] == [1, 2, 3, 4]
    assert all(c["state"] in CUP_STATES for c in cups), cups


def test_a_slow_servo_while_the_robot_waits_between_the_legs_aborts_on_the_stall_drift():
    lab, limits = _lab(4.0)
    executor = JobExecutor(lab, limits)
    try:
        for name in ("servo_1", "servo_3"):  # the rear arms: the rise waits for them under the cow
            _slow_servo(lab, name, 0.1)
        record = run_rotary_cow(lab, executor, limits, 50003, np.random.default_rng(1), speed_mm_s=STALL_MM_S,
                                timeout_s=120.0)
        job = executor._jobs[executor._order[-1]]  # noqa: SLF001
        assert job.state == "aborted", (job.state, job.reason)
        assert job.reason.startswith("stall drift"), job.reason
        assert "mm sideways" in job.reason and "mm slack" in job.reason, job.reason
        info = job.planned["stall_drift_abort"]
        # aborted before the drift used up the slack (the band less the plan's excursions and the margin)
        assert 0.0 < info["drift_now_mm"] <= info["slack_mm"], info
        assert info["drift_at_next_move_mm"] > info["slack_mm"], info
        # the allowed lateness came from the slack and the stall speed, far below a fixed 2 s
        assert info["stood_s"] < 2.0 * info["slack_mm"] / STALL_MM_S, info
        assert job.retracted, job.reason
        assert job.planned.get("retract") == "followed the stall"
        assert executor.state()["latched_by"] is None, executor.state()
        _cups_accounted(record["cups"])
        _cups_accounted(job.cups)
        pose = lab.robot.pose()
        np.testing.assert_allclose(pose[:3, 3], limits.neutral_xyz, atol=1.0)  # out to neutral
    finally:
        executor.close()
        lab.close()


def _lead_s(lab, limits, executor, tips, platform, t0, spare_s):
    """A lead (s until the stall passes where `tips` were seen) with which the application planned for
    t0 is valid with `spare_s` to spare before the planner refuses a later start as beyond the
    downstream workspace limit (its reason says how much earlier it must start)."""
    start = plan_retrieval(lab.effector, limits, start=executor.device_state(), workspace=lab.robot.workspace)
    lead = 0.0
    for _ in range(3):
        predict = StallPrediction(platform, tips, t0 + lead)
        plan = plan_application(tips, lab.effector, limits, schedule="overlapped", start=start.final_state(),
                                t0_s=t0, predict_tips_at=predict, workspace=lab.robot.workspace)
        earlier = [re.search(r"must start ([0-9.]+) s earlier", r) for r in plan.reasons]
        earlier = [float(m.group(1)) for m in earlier if m]
        if not plan.reasons:
            return lead
        if not earlier:
            pytest.fail(f"the planner refused for another reason: {plan.reasons}")
        lead += earlier[0] + spare_s
    pytest.fail("no lead found")


def test_a_late_replan_without_a_valid_plan_aborts_with_the_planners_reasons():
    lab, limits = _lab(4.0)
    executor = JobExecutor(lab, limits)
    try:
        world, clock = lab.world, lab.clock
        tips = world.true_tips_robot(clock.now_s())
        retrieval_s = plan_retrieval(lab.effector, limits, start=executor.device_state(),
                                     workspace=lab.robot.workspace).duration_s
        platform = RotaryPlatform.from_radius(100.0 / 8000.0, 8000.0, tips.mean(axis=0))
        t0 = clock.now_s() + retrieval_s + 2.5  # the executor plans for about then (after its own planning)
        predict = StallPrediction(platform, tips, t0 + _lead_s(lab, limits, executor, tips, platform, t0, 3.0))
        # the robot runs slower than planned (its speed override at half): the retrieval ends seconds
        # late, the stall has gone on downstream and the re-plan cannot follow her any more
        robot = lab.twins["robot"].physics
        robot.params = replace(robot.params, max_speed_mm_s=0.4 * limits.robot_fast_speed_mm_s)
        job_id = executor.start_job(schedule="overlapped", teats_robot_mm=tips, predict_tips_at=predict)
        job = executor.wait(job_id, 60.0)
        assert job["state"] == "aborted", (job["state"], job["reason"])
        assert "re-plan found no valid plan" in job["reason"], job["reason"]
        refused = job["planned"]["replan_refused"]
        assert refused and all(r in job["reason"] for r in refused)
        assert executor.state()["latched_by"] is None
        _cups_accounted(job["cups"])
        assert all(c["state"] in ("held", "stand") for c in job["cups"]), job["cups"]
    finally:
        executor.close()
        lab.close()
