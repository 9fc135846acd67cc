"""`JobExecutor`: runs the mothership routine's plans on the lab's drivers (thesis §1.5.3, §2.2.1, Fig. 2.10).

One job at a time, in a worker thread (the drivers block); every public method returns at once
and is safe to call from any thread, so FastAPI calls it from async code via a thread.

A job: retrieval (plan_retrieval from where the devices are) — then, or first with the
sequential schedule, the wait for the teats (given at start or by `provide_teats`) — then the
application (from the retrieval's end state) — then the park (lifecycle.py). Every plan is
checked before it runs (planning.py) and run step by step (plan_runner.py, step_actions.py).

Safety (safety.py, recovery.py), checked every tick while a plan runs:
- E-stop — `estop(source)` from the API, the `estop` input, or a device that cannot be
  recovered after a fault: the stop goes to every device at once (`StopAll`), the one latch
  (latch.py) closes the send gate (nothing is sent until `reset()`), the job ends `aborted`
  without moving again. No lock on the way: a planner holding the executor's lock never delays it.
- Abort — the cow-movement input, the tracked teats moving too far, or `abort(job_id)`: stop
  everything, then retract (down, fold home, out through the entry point to neutral); `aborted`.
- Device fault or timeout: stop, bring the devices back, retract; `fault`, and the executor
  latches (source "fault: ...") until `reset()`.
- The arms follow the tracked teats from the end of the approach to the top of the rise
  (following.py), and a cup no teat went into is tried again there (reattach.py).
- Rotary (a platform prediction, `predict_tips_at`): only with the controller tracking the
  platform (TRACK ON, conveyor.py): the static routine in the platform's frame C. Without
  `[rotary] follow_stall` and `conveyor_tracking` a rotary job is refused (the RobotTrack segment
  chain and the predicted static plan with its last look are retired).
- Cups: every state change of any cup is an event (cup_observer.py); each job reports its four
  cups at the end, with their placement errors at the top of the stroke where the world (ground
  truth) is known.

Events: see events.py. Who does what: see context.py (the module map).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from typing import Any

from numpy.typing import ArrayLike

from core.planning.limits import MotionLimits
from core.planning.plan import DeviceState, Plan
from core.validation import as_array
from drivers.errors import DeviceError
from server.executor.actions import DeviceActions, SendGate
from server.executor.context import ExecutorContext
from server.executor.conveyor import ConveyorTracking
from server.executor.cup_observer import CupObserver
from server.executor.cups import cup_source_for
from server.executor.errors import (
    EstopLatchedError,
    ExecutorError,
    JobBusyError,
    JobStateError,
    NoValidPlanError,
    ResetRefusedError,
)
from server.executor.estop import StopAll, StopReport
from server.executor.events import EventEmitter
from server.executor.following import ArmFollowing
from server.executor.guard import TargetGuard
from server.executor.job import Job
from server.executor.latch import EstopLatch
from server.executor.lifecycle import JobWorker
from server.executor.plan_runner import PlanRunner
from server.executor.planning import JobPlanning
from server.executor.recovery import Recovery
from server.executor.registry import KEEP_IN_MEMORY, JobArchiveLike, JobRegistry
from server.executor.restart_recovery import is_recovery_source, retract_after_restart
from server.executor.run_state import JobRun, TeatWatch, TipsPredictor
from server.executor.safety import SafetyMonitor
from server.executor.step_actions import StepActions
from server.executor.teat_track import TeatTrack
from server.executor.waits import Waits

__all__ = ["JobExecutor", "SCHEDULES"]

SCHEDULES = ("sequential", "overlapped")
RESET_RETRY_S = 0.1             # clock seconds before the reset's second try at bringing the devices back
STATE_POLL_S = 0.001            # clock seconds between looks at a job's state in wait_for_state
# A running job at shutdown (SIGTERM, Ctrl-C) is aborted and retracted, as the operator's abort; this long
# (clock s) it may take — a retract is a few seconds — before the E-stop ends it where it is.
SHUTDOWN_RETRACT_S = 30.0
SHUTDOWN_REASON = "the console is shutting down"


class JobExecutor:
    """Runs plans on `lab` (drivers.lab.Lab). `limits` default: the lab's config/motion.toml.

    on_event: called with each event dict (events.py); exceptions it raises are logged.
    on_plan(plan, kind): told each plan as it starts to run (the 3D view draws its path).
    cup_sensor: on hardware, `cup_sensor(index) -> bool` says whether cup index 0..3 is on a teat.
    latch: the E-stop latch to share (the console's Services gives its own); default a new one.
    archive: where finished jobs beyond the newest `keep_in_memory` go (the console gives its database's,
    server/storage/job_archive.py); without one every job stays in memory (registry.py).
    """

    def __init__(self, lab: Any, limits: MotionLimits | None = None, *, on_event: Callable[[dict], Any] | None = None,
                 cup_sensor: Callable[[int], bool] | None = None,
                 on_plan: Callable[[Plan, str], Any] | None = None, latch: EstopLatch | None = None,
                 archive: JobArchiveLike | None = None, keep_in_memory: int = KEEP_IN_MEMORY) -> None:
        self.lab = lab
        self.limits = limits if limits is not None else MotionLimits.from_mapping(lab.motion_table)
        self.clock = lab.clock
        waits = Waits(lab.clock)
        self.latch = latch if latch is not None else EstopLatch(event=waits.event())
        self.gate = SendGate(self.latch, lab.clock)  # reads the same latch: latching it closes the gate
        self._events = EventEmitter(waits, lambda: self.state()["state"], on_event=on_event, on_plan=on_plan)
        self.cups = cup_source_for(lab, cup_sensor=cup_sensor)
        self._observer = CupObserver(self.cups, waits, self._events, lambda: self._run)
        self.actions = DeviceActions(lab, self.limits, self.gate, observe=self._observer.observe_quietly,
                                     io_lock=self._observer.lock, waits=waits)
        self._stop_all = StopAll(lab, waits)
        self.context = ExecutorContext(lab, self.limits, waits, self.latch, self.gate, self.actions, self.cups,
                                       self._observer, self._events, self._stop_all)
        ctx = self.context
        self._planning = JobPlanning(ctx)
        self._conveyor = ConveyorTracking(ctx, self._planning.checked)
        safety = SafetyMonitor(ctx, self.estop)
        following = ArmFollowing(ctx)
        runner = PlanRunner(ctx, StepActions(ctx), following, self._planning.guard_for, safety.check)
        recovery = Recovery(ctx, self._conveyor.end)
        self._recovery = recovery
        self._worker = JobWorker(ctx, self._planning, runner, self._conveyor, recovery, following, safety.check,
                                 self.estop)
        self._lock = waits.rlock()  # the registry and the current run; never taken on the E-stop's way
        self._jobs = JobRegistry(archive, keep_in_memory)  # the newest in memory, older finished ones archived
        self._run: JobRun | None = None
        self._last_stop: StopReport | None = None

    # -- the event callbacks (replaceable at any time) ----------------------------------------

    @property
    def on_event(self) -> Callable[[dict], Any] | None:
        return self._events.on_event

    @on_event.setter
    def on_event(self, callback: Callable[[dict], Any] | None) -> None:
        self._events.on_event = callback

    @property
    def on_plan(self) -> Callable[[Plan, str], Any] | None:
        return self._events.on_plan

    @on_plan.setter
    def on_plan(self, callback: Callable[[Plan, str], Any] | None) -> None:
        self._events.on_plan = callback

    # ------------------------------------------------------------------------------------
    # Public API (any thread)
    # ------------------------------------------------------------------------------------

    def start_job(self, *, teats_robot_mm: ArrayLike | None = None, schedule: str = "overlapped",
                  teat_watch: TeatWatch | None = None, predict_tips_at: TipsPredictor | None = None,
                  cow_tag: str | None = None, observed_at_s: float | None = None) -> str:
        """Start a job: retrieval now (overlapped) or once the teats are known (sequential).

        teats_robot_mm (4, 3): the teat tips if already known (else `provide_teats` later);
        observed_at_s: the clock time of the images they were found in (default: now).
        teat_watch: returns the tracked tips (4, 3) now, or None when there is no new estimate.
        predict_tips_at(t_s) -> (4, 3): on a rotary platform, where the tips will be at clock time t_s
        (a StallPrediction: the job runs with the controller tracking the platform, else it is refused).
        Raises JobBusyError, EstopLatchedError, NoValidPlanError (with reasons), ValueError.
        """
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule: expected one of {', '.join(SCHEDULES)}, got {schedule!r}")
        waits = self.context.waits
        called_s = waits.now_s()
        teats = None if teats_robot_mm is None else as_array("teats_robot_mm", teats_robot_mm, (4, 3))
        with self._lock:
            self._refuse_if_busy_or_latched()
            job = Job(uuid.uuid4().hex[:12], schedule, created_s=waits.now_s(), cow_tag=cow_tag,
                      done_event=waits.event())
            run = JobRun(job, schedule, teat_watch, predict_tips_at, cancel=waits.event(), teats_event=waits.event())
            if teat_watch is not None:  # the tracker's view from the start (teat_track.py)
                run.track = TeatTrack(teat_watch, self.clock, waits=waits)
                run.track.start()
            try:
                run.retrieval = self._planning.retrieval()
                if teats is not None:
                    self._planning.accept_teats(run, teats, predict_tips_at,
                                                called_s if observed_at_s is None else observed_at_s)
            except BaseException:
                if run.track is not None:
                    run.track.stop()
                raise
            self._jobs.add(job)
            self._run = run
            self.cups.set_fine(False)
            job.cups = self._observer.observe()
            job.planned["retrieval_s"] = round(run.retrieval.duration_s, 4)
            run.thread = waits.thread(self._worker.work, name=f"job-{job.job_id}", args=(run,))
            self._events.emit("job_started", run, schedule=schedule, teats_known=teats is not None)
            run.thread.start()
        self._jobs.archive_old()  # outside the lock: a database write (only the finished jobs beyond the kept)
        return job.job_id

    def provide_teats(self, job_id: str, tips_robot_mm: ArrayLike, *,
                      predict_tips_at: TipsPredictor | None = None,
                      observed_at_s: float | None = None) -> dict[str, Any]:
        """Give the teat tips (4, 3) (robot frame, mm) to a job that waits for them (or is retrieving).

        observed_at_s: the clock time of the images the tips were found in (default now): the teat
        watch's motion is counted from there.

        Plans the application at once: NoValidPlanError with the reasons if it cannot be run (the
        job keeps waiting, so the operator can select again). Returns the plan summary.
        """
        called_s = self.context.waits.now_s()
        tips = as_array("tips_robot_mm", tips_robot_mm, (4, 3))
        with self._lock:
            run = self._run
            if run is None or run.job.job_id != job_id:
                other = self._jobs.as_dict(job_id)  # JobNotFoundError if there is no such job
                raise JobStateError(f"job {job_id} is {other['state']}; it does not take teats")
            if run.job.state not in ("idle", "retrieving", "waiting_for_teats") or run.teats_event.is_set():
                raise JobStateError(f"job {job_id} is {run.job.state}; teats are taken only before the approach")
            self._planning.accept_teats(run, tips, predict_tips_at if predict_tips_at is not None else run.predict,
                                        called_s if observed_at_s is None else observed_at_s)
            return dict(run.job.planned)

    def abort(self, job_id: str, reason: str = "operator abort") -> None:
        """Abort a running job: stop, retract safely, end `aborted`."""
        with self._lock:
            run = self._run
            if run is None or run.job.job_id != job_id or run.job.finished:
                raise JobStateError(f"job {job_id} is {self._jobs.as_dict(job_id)['state']}")
            run.abort_reason = reason
            run.teats_event.set()
            if run.plan_wake is not None:
                run.plan_wake.set()

    def estop(self, source: str = "api") -> dict[str, Any]:
        """E-stop: stop every device at once, latch, end the job. Returns the stop report (latency)."""
        requested = self.context.waits.perf_s()
        epoch = self.gate.epoch
        self.latch.latch(source)  # closes the gate before anything else; no lock: a planner must not delay the stop
        report = self._stop_all(source, requested_perf_s=requested)
        with self.gate.held():
            if self.gate.epoch != epoch:  # a send was on the wire while the stops went out: stop again
                again = self._stop_all(source)
                report.written_perf_s.update({f"{k} (again)": v for k, v in again.written_perf_s.items()})
                report.errors.update(again.errors)
        with self._lock:
            self._last_stop = report
            run = self._run
            if run is not None:
                run.cancel.set()
                run.teats_event.set()
                if run.plan_wake is not None:
                    run.plan_wake.set()
                if not run.job.finished:
                    run.job.stop = report.as_dict()
        self._events.emit("estop", run, **report.as_dict())
        return report.as_dict()

    def reset(self, *, timeout_s: float = 10.0) -> dict[str, Any]:
        """Clear the E-stop / fault latch after the cause is gone, and make the devices commandable.

        Refused (ResetRefusedError) while the estop input is pressed, while a job is still ending,
        or if a device does not come back. Nothing moves during a reset (on a rotary platform it ends
        the controller's tracking of the platform, which the E-stop has stopped).
        """
        waits = self.context.waits
        with self._lock:
            run = self._run
        if run is not None and run.thread is not None and not run.job.finished:
            if not self.latch.is_latched:
                raise JobBusyError(run.job.job_id, run.job.state)
            waits.join(run.thread, timeout_s)
            if run.thread.is_alive():
                raise ResetRefusedError(f"job {run.job.job_id} is still ending; try again")
        if is_recovery_source(self.latch.source):  # only the confirmed retract clears it (restart_recovery.py)
            raise ResetRefusedError(f"{self.latch.source}; a reset does not retract")
        try:
            inputs = self.lab.io.inputs()
        except DeviceError as error:
            raise ResetRefusedError(f"cannot read the inputs ({error}); check the robot controller link") from error
        if inputs.get("estop"):
            raise ResetRefusedError("the E-stop input is still active: release the E-stop button, then reset")
        for attempt in (1, 2):  # one retry: a single garbled exchange should not need a second reset
            try:
                self._recovery.recover_devices()
                break
            except (DeviceError, TimeoutError) as error:
                if attempt == 2:
                    raise ResetRefusedError(f"a device did not come back: {error}") from error
                waits.sleep_s(RESET_RETRY_S)
        if run is not None and run.tracking:
            # E-stopped while the controller tracked the platform: the arm held still relative to the
            # cow since (a STOP keeps tracking). The parlour's E-stop stops the platform too, so ending
            # the tracking here moves nothing relative to her; the arm coasts to rest in the robot frame.
            try:
                self.lab.robot.stop_tracking()
                run.tracking = False
            except DeviceError as error:
                raise ResetRefusedError(f"the robot controller did not stop tracking the platform: {error}") from error
        with self._lock:
            was = self.latch.clear()
        self._events.emit("reset", None, cleared=was)
        return self.state()

    def adopt_interrupted(self, job: dict[str, Any]) -> None:
        """Show a job a previous run of the console never saw end (its journal, server/job_journal.py)
        among the jobs, state "interrupted"; it does not run."""
        known = {name for name in Job.__dataclass_fields__ if name != "done_event"}
        fields = {k: v for k, v in job.items() if k in known}
        fields["states"] = [(s.get("state"), s.get("t_s")) for s in job.get("states") or []]
        record = Job(**fields)
        record.planned = {**record.planned, "interrupted": job.get("interrupted")}
        record.done_event.set()
        with self._lock:
            self._jobs.add(record)
        self._jobs.archive_old()

    def recover_after_restart(self, job_id: str, *, entry_pose: ArrayLike | None = None,
                              band: Any = None) -> dict[str, Any]:
        """The operator confirmed the recovery of interrupted job `job_id`: clear the "recovery needed"
        latch and retract from where the devices are (restart_recovery.py; `entry_pose` and the legs
        `band` of the job's teats say whether that is under the cow). Blocks until done; no job
        can start meanwhile (a "recovery" run holds the executor). Returns {ok, under_cow, start_mm,
        end_mm, reason, cups}. Raises ResetRefusedError (nothing moved) or JobBusyError."""
        waits = self.context.waits
        with self._lock:
            run = self._run
            if run is not None and not run.job.finished:
                raise JobBusyError(run.job.job_id, run.job.state)
            job = Job(f"recovery-{job_id}", "recovery", created_s=waits.now_s(), done_event=waits.event())
            run = JobRun(job, "recovery", None, None, cancel=waits.event(), teats_event=waits.event())
            self._run = run
        try:
            result = retract_after_restart(self.context, self._recovery, run, entry_pose, band)
            job.retracted = bool(result["ok"])
            job.reason = result.get("reason")
            result["cups"] = self._observer.observe()
            return result
        finally:
            job.ended_s = waits.now_s()
            job.state = "done" if job.retracted else "fault"
            job.done_event.set()

    def job(self, job_id: str) -> dict[str, Any]:
        """The job's snapshot (from memory, or the archive for an older finished one); JobNotFoundError."""
        return self._jobs.as_dict(job_id)

    def job_snapshot(self, job_id: str) -> dict[str, Any]:
        """`job(job_id)` for a caller on the event loop: no executor lock (it may be held by a job's planning
        for a while); the registry's look-up is a dict get, the record's copy safe against its worker writing
        (Job.as_dict); an archived job is one indexed row."""
        return self._jobs.as_dict(job_id)

    def jobs(self) -> list[dict[str, Any]]:
        return self._jobs.all()

    def jobs_page(self, limit: int, before: str | None = None) -> tuple[list[dict[str, Any]], int, str | None]:
        """The `limit` newest jobs made before job `before` (all when None), oldest first; with how many jobs
        there are and the `before` of the next older page (None when this page reaches the first job).
        JobNotFoundError for an unknown `before`. Only the page is copied: a console that ran a thousand
        jobs answers a dashboard's list as fast as one that ran ten (registry.py: memory, then the archive)."""
        return self._jobs.page(limit, before)

    def state(self) -> dict[str, Any]:
        """{state: idle | <job state> | estopped | fault | recovery_needed, job_id, latched_by, estop: last stop
        report, cups}. recovery_needed: the console restarted after a job it never saw end (restart_recovery.py)."""
        with self._lock:
            run = self._run
            active = run is not None and not run.job.finished
            latched_by = self.latch.source
            if latched_by is not None:
                state = ("recovery_needed" if is_recovery_source(latched_by)
                         else "fault" if latched_by.startswith("fault") else "estopped")
            else:
                state = run.job.state if active else "idle"
            return {
                "state": state,
                "job_id": run.job.job_id if run is not None else None,
                "job_state": run.job.state if run is not None else None,
                "busy": active,
                "latched_by": latched_by,
                "estop": None if self._last_stop is None else self._last_stop.as_dict(),
                "cups": self._observer.last,
            }

    def wait(self, job_id: str, timeout_s: float | None = None) -> dict[str, Any]:
        """Block until the job has ended (or timeout_s clock seconds); returns the job."""
        job = self._jobs.in_memory(job_id)
        if job is None:
            return self._jobs.as_dict(job_id)  # archived: long finished (or JobNotFoundError)
        self.context.waits.wait_event(job.done_event, timeout_s)
        return job.as_dict()

    def wait_for_state(self, job_id: str, states: tuple[str, ...] | str, timeout_s: float = 10.0) -> str:
        """Block until the job reaches one of `states` (or ends; timeout_s clock seconds); returns its state
        (for tests and scripts)."""
        waits = self.context.waits
        wanted = (states,) if isinstance(states, str) else tuple(states)
        deadline = waits.deadline(timeout_s)
        job = self._jobs.in_memory(job_id)
        if job is None:
            return str(self._jobs.as_dict(job_id)["state"])  # archived: long finished (or JobNotFoundError)
        while waits.before(deadline):
            if job.state in wanted or job.finished:
                return job.state
            waits.sleep_s(STATE_POLL_S)
        return job.state

    def close(self, retract_timeout_s: float = SHUTDOWN_RETRACT_S) -> dict[str, Any] | None:
        """Shut down. A running job is aborted as an operator's abort is — stop, then the safe retract — and
        given `retract_timeout_s` clock seconds to end; only a job still running then is E-stopped where it is
        (an E-stop under the cow leaves the cups and the arms there). Returns the last job's record (None if
        none ran): the console records one that did not end retracted as needing a recovery at the next start
        (server/crash_recovery.py)."""
        with self._lock:
            run = self._run
        if run is not None and not run.job.finished:
            if not self.latch.is_latched:
                try:
                    self.abort(run.job.job_id, SHUTDOWN_REASON)
                except ExecutorError:  # it ended meanwhile
                    pass
                self.context.waits.wait_event(run.job.done_event, retract_timeout_s)
            if not run.job.finished:
                self.estop("shutdown")
            if run.thread is not None:
                self.context.waits.join(run.thread, 5.0)
        self._stop_all.close()
        return None if run is None else run.job.as_dict()

    def device_state(self) -> DeviceState:
        """Where the devices are now, in plan terms (flange pose, joint values of eq. 2.1)."""
        return self.context.device_state()

    def guard_for(self, plan: Plan) -> TargetGuard:
        """The TargetGuard every target of `plan` passes right before it is sent."""
        return self._planning.guard_for(plan)

    def check_plan(self, plan: Plan) -> list[str]:
        """Every reason not to run `plan`: the planner's validate, then the executor's guard on each target."""
        return self._planning.check_plan(plan)

    # ------------------------------------------------------------------------------------

    def _refuse_if_busy_or_latched(self) -> None:
        latched_by = self.latch.source
        if latched_by is not None:
            raise EstopLatchedError(latched_by)
        run = self._run
        if run is not None and not run.job.finished:
            raise JobBusyError(run.job.job_id, run.job.state)
        try:
            inputs = self.lab.io.inputs()
        except DeviceError as error:
            raise NoValidPlanError([f"cannot read the inputs: {error}"], "start") from error
        if inputs.get("estop"):
            raise EstopLatchedError("the E-stop input")
