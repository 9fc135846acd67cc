"""Rotary safety on the twins: the robot standing still between the hind legs while the stall carries the
cow sideways aborts on the predicted drift before the band's slack is used up, and retracts following the
stall; a late re-plan that finds no valid plan aborts the job with the planner's reasons (not a fault)."""

import re
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from core.effector import joints_from_actuators
from core.planning.envelope import envelope_violations
from core.planning.mothership import plan_application, plan_retrieval
from core.tracking.platform import RotaryPlatform, StallPrediction
from drivers.epos import objects as od
from server.bench.bench_rotary import run_rotary_cow
from server.executor import JobExecutor
from server.executor.cups import CUP_STATES
from tests.server.executor.conftest import rotary_lab

STALL_MM_S = 30.0


def _lab(speed: float):
    # the RobotTrack segment chain (a controller without conveyor tracking)
    return rotary_lab(speed, conveyor=False)


def _slow_servo(lab, name: str, factor: float) -> None:
    """The drive runs its profile at `factor` of the velocity the driver configured (a drive whose
    parameters differ from what the executor planned with): its moves overrun their planned time."""
    twin = lab.twins[name]
    with twin._lock:  # noqa: SLF001 - the twin's own object dictionary
        twin._values[od.PROFILE_VELOCITY] = max(1, round(twin._values[od.PROFILE_VELOCITY] * factor))  # noqa: SLF001


def _cups_accounted(cups) -> None:
    assert [c["cup"] for c in cups] == [1, 2, 3, 4]
    assert all(c["state"] in CUP_STATES for c in cups), cups


class _BandWatch:
    """The true effector (the twins' physics: flange pose, drive positions) against the application
    plan's moving legs band, sampled every few ms of wall time: the worst excess (mm, ≤ 0 inside)."""

    def __init__(self, lab) -> None:
        self.lab, self.plan, self.worst_mm, self.samples, self.worst_at = lab, None, -np.inf, 0, None
        self.phase = lambda: None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def on_plan(self, plan, kind) -> None:
        if kind == "application":
            self.plan = plan

    def _run(self) -> None:
        lab = self.lab
        while not self.stop.is_set():
            plan = self.plan
            t = lab.clock.now_s()
            if plan is not None and plan.envelope is not None and t >= plan.t0_s:
                T = lab.twins["robot"].physics.flange_pose(t)
                linear = lab.twins["linear"].physics.positions_mm(t)
                servo = [lab.twins[f"servo_{i}"].physics.angle_rad(t) for i in range(1, 5)]
                x_L, theta = joints_from_actuators(lab.effector, linear, servo)
                _, worst = envelope_violations(plan.envelope, lab.effector, T[None], x_L[None], theta[None],
                                               times_s=[t])
                if float(worst[0]) > self.worst_mm:
                    self.worst_mm, self.worst_at = float(worst[0]), (round(t - plan.t0_s, 3), self.phase())
                self.samples += 1
            time.sleep(0.003)


def test_a_slow_servo_while_the_robot_waits_between_the_legs_aborts_on_the_stall_drift():
    lab, limits = _lab(4.0)
    executor = JobExecutor(lab, limits)
    watch = _BandWatch(lab)
    watch.phase = lambda: executor._run.phase if executor._run is not None else None  # noqa: SLF001
    executor.on_plan = watch.on_plan
    watch.thread.start()
    try:
        for name in ("servo_1", "servo_3"):  # the rear arms: the rise waits for them under the cow
            _slow_servo(lab, name, 0.1)
        record = run_rotary_cow(lab, executor, limits, 50003, np.random.default_rng(1), speed_mm_s=STALL_MM_S,
                                timeout_s=120.0)
        watch.stop.set()
        watch.thread.join(1.0)
        # the true effector never left the band, through the wait, the abort and the retract
        assert watch.samples > 100 and watch.worst_mm <= 0.0, (watch.worst_mm, watch.worst_at, watch.samples)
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
        watch.stop.set()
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
