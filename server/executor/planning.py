"""The plans for a job, and the checks every plan passes before it may run.

Before a plan runs it passes `core.planning.plan.validate` (in C and on its carried path for a
conveyor plan, core/planning/conveyor.py) and the executor's own `TargetGuard` on every target;
if not, `NoValidPlanError` with the reasons, and nothing is sent. A plan with an action the
executor does not run — a RobotTrack segment chain (retired: a rotary job runs with the controller
tracking the platform), or anything newer than this executor — is refused, never skipped.

A job's plans: the retrieval from where the devices are (at the start); the application when the
teats are known (`accept_teats`): the static routine, or on a rotary platform the routine in the
platform's frame C planned for when the controller will start tracking (conveyor.py makes it again
for the instant it does); the park after an application (lifecycle.py).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.planning.conveyor import conveyor_plan_reasons, is_conveyor_plan, plan_conveyor_application, workspace_in_C
from core.planning.mothership import plan_application, plan_retrieval
from core.planning.plan import (
    CheckAttachment,
    LinearMove,
    Plan,
    RobotMove,
    RobotTrack,
    ServoMove,
    SetOutputs,
    Wait,
    validate,
)
from server.executor.context import ExecutorContext
from server.executor.conveyor import conveyor_platform
from server.executor.errors import NoValidPlanError, TargetRefusedError
from server.executor.guard import TargetGuard
from server.executor.run_state import JobRun, TipsPredictor

__all__ = ["JobPlanning", "KNOWN_ACTIONS", "ROBOT_ACTIONS", "ROTARY_NEEDS_CONVEYOR", "CONVEYOR_SYNC_ALLOWANCE_S"]

KNOWN_ACTIONS = (RobotMove, LinearMove, ServoMove, SetOutputs, CheckAttachment, Wait)
ROBOT_ACTIONS = (RobotMove,)
# Why a rotary job (a platform prediction) is refused when the controller is not to track the platform.
ROTARY_NEEDS_CONVEYOR = ("a rotary job (a platform prediction) runs only with the controller tracking the platform: "
                         "set [rotary] follow_stall = true and conveyor_tracking = true, and give a prediction that "
                         "knows its platform (core.tracking.platform.StallPrediction)")
# Clock seconds from TRACK ON to the plan that runs: the controller's synchronisation (0.24 s at
# 0.1 m/s, docs/protocols/robot.md) and one STATUS; the re-plan's own time is added per job.
CONVEYOR_SYNC_ALLOWANCE_S = 0.35


class JobPlanning:
    def __init__(self, ctx: ExecutorContext) -> None:
        self.ctx = ctx

    # -- checking ------------------------------------------------------------------------

    def guard_for(self, plan: Plan) -> TargetGuard:
        lab = self.ctx.lab
        workspace = lab.robot.workspace
        if is_conveyor_plan(plan):
            # poses in C: the robot-frame y limits are checked on the carried path (check_plan) and by
            # the controller, which faults if tracking ever carries the arm out of its box
            workspace = workspace_in_C(workspace)
        return TargetGuard(workspace, lab.effector, plan.ceiling_flange_z_mm, plan.envelope)

    def check_plan(self, plan: Plan) -> list[str]:
        """Every reason not to run `plan`: the planner's validate, then the executor's guard on each target."""
        lab = self.ctx.lab
        reasons = list(plan.reasons)
        if not plan.steps and not reasons:
            reasons.append("the plan has no steps")
        conveyor = is_conveyor_plan(plan)
        if plan.steps and conveyor:  # validated in C, its carried path against the robot-frame box
            reasons += conveyor_plan_reasons(plan, lab.robot.workspace, lab.effector)
        elif plan.steps:
            reasons += list(validate(plan, lab.robot.workspace, constants=lab.effector, limits=self.ctx.limits).reasons)
        guard = self.guard_for(plan)
        for step in plan.steps:
            a = step.action
            if isinstance(a, RobotTrack):  # retired: the controller tracks the platform (conveyor.py)
                reasons.append(f"step {step.name!r}: the executor no longer runs RobotTrack segment chains; a "
                               "rotary plan runs with the controller tracking the platform ([rotary] "
                               "follow_stall = true, conveyor_tracking = true)")
                continue
            if not isinstance(a, KNOWN_ACTIONS):  # never skip a step silently: refuse the plan
                reasons.append(f"step {step.name!r}: the executor does not know the action {type(a).__name__}")
                continue
            try:
                if isinstance(a, RobotMove):
                    for pose in a.path:
                        guard.check_robot(pose)
            except TargetRefusedError as error:
                reasons.append(f"step {step.name!r}: {error}")
        return list(dict.fromkeys(reasons))

    def checked(self, plan: Plan, what: str) -> Plan:
        """`plan`, or NoValidPlanError with every reason not to run it."""
        reasons = self.check_plan(plan)
        if reasons:
            raise NoValidPlanError(reasons, what)
        return plan

    # -- the job's plans -------------------------------------------------------------------

    def retrieval(self) -> Plan:
        """Fetch the cups from the stand, from where the devices are now."""
        ctx = self.ctx
        return self.checked(plan_retrieval(ctx.lab.effector, ctx.limits, start=ctx.device_state(), t0_s=0.0,
                                           workspace=ctx.lab.robot.workspace), "retrieval plan")

    def application_at(self, run: JobRun, tips: NDArray, predict: TipsPredictor | None, t0_s: float) -> Plan:
        ctx = self.ctx
        lab, limits = ctx.lab, ctx.limits
        assert run.retrieval is not None
        platform = conveyor_platform(predict, limits)
        if platform is not None:  # the controller will track the platform from t0_s (see conveyor.py)
            # The plan that runs starts later than TRACK ON by the synchronisation and its own planning
            # (`ConveyorTracking.start`), during which the platform carries the arm on: plan for that start
            # now, so that the accepted plan's workspace check holds for the one that runs.
            delay = CONVEYOR_SYNC_ALLOWANCE_S + 2.0 * limits.planning_latency_s
            plan = plan_conveyor_application(predict, platform.centre_mm[:2], platform.omega_rad_s,  # type: ignore[arg-type]
                                             lab.effector, limits, t_on_s=t0_s, t0_s=t0_s + delay,
                                             schedule=run.schedule,  # type: ignore[arg-type]
                                             start=run.retrieval.final_state(), workspace=lab.robot.workspace)
            return self.checked(plan, "application plan")
        if predict is not None:  # the RobotTrack segment chain and the predicted static plan are retired
            raise NoValidPlanError([ROTARY_NEEDS_CONVEYOR], "application plan")
        plan = plan_application(tips, lab.effector, limits, schedule=run.schedule,  # type: ignore[arg-type]
                                start=run.retrieval.final_state(), t0_s=t0_s, workspace=lab.robot.workspace)
        return self.checked(plan, "application plan")

    def application_t0(self, run: JobRun) -> float:
        """When the application can start: after the retrieval (and, planned now, after planning)."""
        now = self.ctx.waits.now_s()
        retrieval_end = run.job.planned.get("retrieval_expected_end_s")
        if retrieval_end is None:  # not started yet (sequential, or teats given at the start)
            retrieval_end = now + (run.retrieval.duration_s if run.retrieval is not None else 0.0)
        return max(now, retrieval_end)

    def accept_teats(self, run: JobRun, tips: NDArray, predict: TipsPredictor | None,
                     observed_at_s: float | None = None) -> None:
        """Plan the application for these tips (NoValidPlanError: the job keeps waiting), then wake the worker."""
        waits = self.ctx.waits
        known = waits.now_s()
        started = waits.perf_s()
        if run.track is not None:
            # the watch's motion counts from the images the tips came from; fixed before planning, which
            # takes clock time too (the samples around that instant must still be there)
            def expected(t: float, tips: NDArray = tips, predict: TipsPredictor | None = predict) -> NDArray:
                return np.asarray(predict(t), float) if predict is not None else tips

            run.track.set_reference(known if observed_at_s is None else float(observed_at_s), expected)
        try:
            t0 = self.application_t0(run) if predict is not None else 0.0
            if predict is not None:  # leave room for the planning itself: two calls, modelled (config [latency])
                probe = self.application_at(run, tips, predict, t0)
                t0 = max(t0, known + 2.0 * self.ctx.limits.planning_latency_s + 0.05)
                plan = self.application_at(run, tips, predict, t0)
                del probe
            else:
                plan = self.application_at(run, tips, predict, t0)
        except BaseException:
            if run.track is not None:
                run.track.clear_reference()  # not accepted: the next selection sets its own
            raise
        run.application, run.teats, run.predict = plan, tips, predict
        job = run.job
        job.teats_known_s = known
        job.teats_robot_mm = np.round(tips, 3).tolist()
        job.planned.update({
            "application_s": round(plan.duration_s, 4),
            "application_to_release_s": round(plan.step("release").end_s - plan.t0_s, 4),
            "planning_wall_s": round(waits.perf_s() - started, 4),
            "application_t0_s": round(plan.t0_s, 4) if predict is not None else None,
            "steps": [{"name": s.name, "phase": s.phase, "start_s": round(s.start_s - plan.t0_s, 4),
                       "duration_s": round(s.duration_s, 4)} for s in plan.steps],
        })
        run.teats_event.set()
        self.ctx.events.emit("teats", run, tips_robot_mm=job.teats_robot_mm, application_s=job.planned["application_s"])
