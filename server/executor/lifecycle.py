"""A job's life, in its worker thread: retrieval → teats → application → park, and how it ends.

Overlapped (the default): the retrieval runs at once, then the worker waits for the teats (given
at the start or by `provide_teats`); sequential (thesis Fig. 2.10): the teats first, then the
retrieval. Then the application — static at once, on a rotary platform once the controller
tracks it (conveyor.py) — then TRACK OFF, then the park below the stand.

How it ends:
- done: every plan ran;
- aborted, E-stop: the latch was latched — nothing moves again (no retract), the step threads end;
- aborted, abort: the reason is sent as an "abort" event, then stop and retract (recovery.py);
- fault: a device failed or timed out — "fault" event, stop, recover, retract, and the executor
  latches (source "fault: ...") until `reset()`: an operator must look at a fault before the next
  cow;
- anything unexpected: logged, the executor E-stops ("fault: executor error ...").
Whatever the end, the arm following and the teat track stop, the cups are observed once more and
reported with the job ("job_finished"), and `wait()` returns.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from core.planning.conveyor import is_conveyor_plan
from core.planning.mothership import plan_park
from core.planning.plan import Plan
from server.executor.context import ExecutorContext
from server.executor.conveyor import ConveyorTracking
from server.executor.cups import count_states, cups_outcome
from server.executor.following import ArmFollowing
from server.executor.plan_runner import PlanRunner
from server.executor.planning import JobPlanning
from server.executor.recovery import Recovery
from server.executor.run_state import Aborted, Estopped, Failed, JobRun

__all__ = ["JobWorker"]

log = logging.getLogger(__name__)

TEATS_POLL_S = 0.005   # clock seconds between safety checks while waiting for the teats


class JobWorker:
    """estop(source): the executor's E-stop (for an unexpected error)."""

    def __init__(self, ctx: ExecutorContext, planning: JobPlanning, runner: PlanRunner, conveyor: ConveyorTracking,
                 recovery: Recovery, following: ArmFollowing, check_safety: Callable[[JobRun], None],
                 estop: Callable[[str], Any]) -> None:
        self.ctx = ctx
        self.planning = planning
        self.runner = runner
        self.conveyor = conveyor
        self.recovery = recovery
        self.following = following
        self.check_safety = check_safety
        self.estop = estop

    def work(self, run: JobRun) -> None:
        ctx = self.ctx
        job, latch, events = run.job, ctx.latch, ctx.events
        final, reason = "done", None
        try:
            try:
                if run.schedule == "sequential":
                    self.wait_for_teats(run)
                    self.runner.run(run, run.retrieval, "retrieval")  # type: ignore[arg-type]
                else:
                    self.runner.run(run, run.retrieval, "retrieval")  # type: ignore[arg-type]
                    self.wait_for_teats(run)
                plan = self.application_now(run)
                run.under_cow = True
                self.runner.run(run, plan, "application")
                run.under_cow = False
                self.conveyor.end(run)
                self.park(run)
            except Estopped:
                final, reason = "aborted", f"E-stop ({latch.source})"
                job.retracted = False
                self.recovery.settle_threads(run)
            except Aborted as abort:
                final, reason = "aborted", str(abort)
                events.emit("abort", run, reason=reason)
                job.retracted = self.recovery.stop_and_retract(run, reason)
                if latch.is_latched and not job.retracted:
                    reason += f"; then E-stop ({latch.source})"
            except Failed as failure:
                final, reason = "fault", str(failure)
                events.emit("fault", run, reason=reason)
                job.retracted = self.recovery.stop_and_retract(run, reason, fault=True)
                latch.latch(f"fault: {reason}"[:300])  # kept if an E-stop latched first
        except Exception as error:  # noqa: BLE001 - whatever happens, the job must end and report
            log.exception("job %s: unexpected error", job.job_id)
            final, reason = "fault", f"executor error: {type(error).__name__}: {error}"
            try:
                self.estop(f"fault: {reason}"[:300])
            except Exception:  # noqa: BLE001
                pass
        finally:
            self.following.stop(run)
            if run.track is not None:
                run.track.stop()
                job.planned["teat_watch"] = run.track.summary()
            job.cups = ctx.observer.observe()
            ctx.cups.set_fine(True)
            job.outcome = cups_outcome(job.cups, job.planned.get("reattach"))
            if final == "done" and not job.outcome["complete"]:
                reason = job.outcome["summary"]  # a job that leaves a cup off says so: never a bare "done"
            job.reason = reason
            job.ended_s = ctx.waits.now_s()
            events.set_state(run, final)
            counts = count_states(job.cups)
            events.emit("job_finished", run, result=final, reason=reason, outcome=job.outcome, cups=job.cups,
                        cup_counts=counts,
                        cups_on_time_s=job.cups_on_time_s, placement_error_mm=job.placement_error_mm)
            job.done_event.set()

    def wait_for_teats(self, run: JobRun) -> None:
        if run.teats_event.is_set() and run.application is not None:
            self.check_safety(run)
            return
        self.ctx.events.set_state(run, "waiting_for_teats")
        while not (run.teats_event.is_set() and run.application is not None):
            self.check_safety(run)
            self.ctx.waits.wait_event(run.teats_event, TEATS_POLL_S)
            if run.teats_event.is_set() and run.application is None:
                self.check_safety(run)  # woken by an abort or an E-stop
        self.check_safety(run)

    def application_now(self, run: JobRun) -> Plan:
        """The application plan for now: static plans run at once; rotary ones once the controller tracks the platform."""
        assert run.application is not None and run.teats is not None
        plan = run.application
        if run.predict is None:
            return plan
        assert is_conveyor_plan(plan), "a platform prediction is planned with the controller tracking it"
        return self.conveyor.start(run, plan, self.check_safety)

    def park(self, run: JobRun) -> None:
        """After the application (back at neutral, arms folded): wait at the park pose below the stand
        (`limits.park_at_stand`), so the next retrieval starts with the rise into contact. Only when no
        cup is on a pad (a held cup would hit the stand); a park plan the checks refuse is skipped
        (the robot stays at neutral, said in `planned["park"]`)."""
        ctx = self.ctx
        if not ctx.limits.park_at_stand:
            return
        cups = ctx.observer.observe()
        if any(c["state"] == "held" for c in cups):
            run.job.planned["park"] = "not parked: a cup is still on its pad"
            return
        plan = plan_park(ctx.lab.effector, ctx.limits, start=ctx.device_state(), workspace=ctx.lab.robot.workspace)
        reasons = self.planning.check_plan(plan) if plan.steps else list(plan.reasons)
        if reasons:
            run.job.planned["park"] = "not parked: " + "; ".join(reasons)
            return
        if plan.steps:
            self.runner.run(run, plan, "park")
        run.job.planned["park"] = "parked"
