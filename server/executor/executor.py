"""`JobExecutor`: runs the mothership routine's plans on the lab's drivers (thesis §1.5.3, §2.2.1, Fig. 2.10).

One job at a time, in a worker thread (the drivers block); every public method returns at once
and is safe to call from any thread, so FastAPI calls it from async code via a thread.

A job: retrieval (plan_retrieval from where the devices are) — then, or first with the
sequential schedule, the wait for the teats (given at start or by `provide_teats`) — then the
application (plan_application from the retrieval's end state). Before a plan runs it passes
`core.planning.plan.validate` and the executor's own `TargetGuard` on every target; if not,
`NoValidPlanError` with the reasons, and nothing is sent.

Running a plan: each step starts when its predecessors (`after`) have ended plus its delay, and
never earlier than its planned offset from the plan's actual start plus the largest lateness
seen so far (step starts, step ends, robot waypoint segments): the plan's timeline slides later
when the devices run late but never compresses, so the overlapped schedule never unfolds the
arms earlier relative to the robot than the planner proved safe; and a robot move waits until the
arm moves planned to start with it have been accepted by their drives (so a slow link delays the
robot, not the fold, on the way out between the legs). No step starts before every
step the plan ends before it has ended. Each step has a timeout (2 × planned + 2 s of clock time, + 3 s wall for the links).

Safety, checked every tick while a plan runs:
- E-stop — `estop(source)` from the API, the `estop` input, or a device that cannot be
  recovered after a fault: the stop goes to every device at once (`StopAll`), the gate closes
  (nothing is sent until `reset()`), the job ends `aborted` without moving again.
- Abort — the cow-movement input (while the effector is at or under the cow: approaching to
  releasing), the tracked teats (`teat_watch() -> (4, 3) | None`, read by a `TeatTrack`) more than
  `limits.teat_movement_abort_mm` from where the plan put the cups (approach to application) —
  the displacement since the click instant, averaged over three reads, so neither the click's own
  error nor one frame's noise counts as movement (server/executor/following.py) —
  or `abort(job_id)`: stop everything, then retract (down first, then fold, then out through the
  entry point to neutral); the job ends `aborted`.
- Device fault or timeout: stop everything, try to bring the devices back (robot reset, linear
  soft reset/unlock, servo fault reset/enable); if they come back, retract as for an abort; the
  job ends `fault` and the executor latches (source "fault: ...") until `reset()` — an operator
  must look at a fault before the next cow. If they do not come back, nothing moves.
- Arm following: from the end of the approach to the top of the rise each drive re-aims its cup
  at its teat predicted for when the command takes effect — one thread per drive, `ArmFollower` in
  server/executor/following.py (the robot itself never shifts).
- Re-attach (static stall, arms following): at the top of the rise, before the pads let go, a
  cup no teat went into (`cups.engaged()`: the milk-line vacuum sensor; the world in simulation)
  is tried again — the cups go back down the planned rise, the missed cups' arms re-aim along the
  cameras' line of sight, the rise is made again, up to `limits.reattach_attempts` times, all
  inside the rise step so every abort check above keeps running (server/executor/reattach.py).
- Rotary (a platform prediction, `predict_tips_at`): only with the controller tracking the
  platform (TRACK ON, server/executor/conveyor.py): the static routine runs in the platform's
  frame C, arms following included. Without `[rotary] follow_stall` and `conveyor_tracking` a
  rotary job is refused (the RobotTrack segment chain and the predicted static plan with its last
  look are retired); a plan with a RobotTrack step, or any action the executor does not know, is
  refused by check_plan, never skipped. If TRACK ON comes late and the plan for the actual
  instant finds no valid plan, the job aborts with the planner's reasons.
- Park: after an application whose cups all left their pads the robot goes to the park pose
  below the stand (`limits.park_at_stand`, `_park`); the next retrieval starts there.
- Cups: every state change of any cup is an event; each job reports its four cups at the end,
  with their placement errors at the top of the stroke where the world (ground truth) is known.

Events (`on_event(dict)`, called from the executor's threads one at a time): every event has
`type`, `seq`, `job_id`, `state`, `t_s` (clock), `wall_time`; types: job_started, state, step_started,
step_done, cups, teats, placement_error, reattach, abort, fault, estop, reset, job_finished.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import joints_from_actuators
from core.planning.durations import robot_segment_length_mm
from core.motion_profile import TrapezoidalProfile
from core.planning.conveyor import (ConveyorFrame, conveyor_plan_reasons, is_conveyor_plan, plan_conveyor_application,
                                    workspace_in_C)
from core.planning.limits import MotionLimits
from core.planning.envelope import envelope_violations
from core.planning.mothership import neutral_pose, plan_application, plan_park, plan_retrieval
from core.planning.plan import (
    CheckAttachment,
    DeviceState,
    LinearMove,
    Plan,
    RobotMove,
    RobotTrack,
    ServoMove,
    SetOutputs,
    Step,
    Wait,
    validate,
)
from core.validation import as_array
from drivers.errors import DeviceError
from drivers.servo import ServoState
from server.executor.actions import Cancelled, DeviceActions, SendGate, StepTimeout
from server.executor.conveyor import TrackInFrame, conveyor_platform
from server.executor.cups import count_states, cup_source_for
from server.executor.errors import (
    EstopLatchedError,
    JobBusyError,
    JobNotFoundError,
    JobStateError,
    NoValidPlanError,
    ResetRefusedError,
    TargetRefusedError,
)
from server.executor.estop import StopAll, StopReport
from server.executor.following import ArmFollower, TeatTrack
from server.executor.guard import TargetGuard
from server.executor.reattach import reattach_missed_cups
from server.executor.job import Job
from server.executor.latch import EstopLatch

log = logging.getLogger(__name__)

SCHEDULES = ("sequential", "overlapped")
COW_PHASES = ("approaching", "positioning", "applying", "releasing")  # cow-movement input aborts here
WATCH_PHASES = ("approaching", "positioning", "applying")             # tracked teats abort here (§2.2.1)
APPLICATION_PHASES = ("approaching", "positioning", "applying", "releasing", "retracting")
INPUT_POLL_S = 0.01       # wall seconds between reads of the estop / cow_movement inputs
OBSERVE_S = 0.02          # wall seconds between cup observations while nothing is sent
KNOWN_ACTIONS = (RobotMove, LinearMove, ServoMove, SetOutputs, CheckAttachment, Wait)
ROBOT_ACTIONS = (RobotMove,)
TeatWatch = Callable[[], "ArrayLike | None"]
TipsPredictor = Callable[[float], ArrayLike]


class _Estopped(Exception):
    pass


class _Abort(Exception):
    pass


# Why a rotary job (a platform prediction) is refused when the controller is not to track the platform.
ROTARY_NEEDS_CONVEYOR = ("a rotary job (a platform prediction) runs only with the controller tracking the platform: "
                         "set [rotary] follow_stall = true and conveyor_tracking = true, and give a prediction that "
                         "knows its platform (core.tracking.platform.StallPrediction)")
# Clock seconds from TRACK ON to the plan that runs: the controller's synchronisation (0.24 s at
# 0.1 m/s, docs/protocols/robot.md) and one STATUS; the re-plan's own time is added per job.
CONVEYOR_SYNC_ALLOWANCE_S = 0.35


class _Failure(Exception):
    def __init__(self, message: str, error: BaseException | None = None) -> None:
        super().__init__(message)
        self.error = error


@dataclass
class _Run:
    job: Job
    schedule: str
    teat_watch: TeatWatch | None
    predict: TipsPredictor | None
    cancel: threading.Event = field(default_factory=threading.Event)
    teats_event: threading.Event = field(default_factory=threading.Event)
    retrieval: Plan | None = None
    application: Plan | None = None
    teats: NDArray[np.float64] | None = None
    abort_reason: str | None = None
    phase: str = "idle"
    under_cow: bool = False
    threads: list[threading.Thread] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    thread: threading.Thread | None = None
    track: TeatTrack | None = None         # the watch relative to the clicks (server/executor/following.py)
    follower: ArmFollower | None = None    # the arms following the tracked teats (static plans)
    conveyor: ConveyorFrame | None = None  # the controller tracks the platform: the plan's poses are in C
    tracking: bool = False                 # TRACK ON was accepted and not yet ended

    def expected_tips(self, t_s: float) -> NDArray[np.float64] | None:
        if self.predict is not None:
            return np.asarray(self.predict(t_s), float)
        return self.teats


class JobExecutor:
    """Runs plans on `lab` (drivers.lab.Lab). `limits` default: the lab's config/motion.toml.

    on_event: called with each event dict (see the module docstring); exceptions it raises are logged.
    cup_sensor: on hardware, `cup_sensor(index) -> bool` says whether cup index 0..3 is on a teat.
    """

    def __init__(self, lab: Any, limits: MotionLimits | None = None, *, on_event: Callable[[dict], Any] | None = None,
                 cup_sensor: Callable[[int], bool] | None = None,
                 on_plan: Callable[[Plan, str], Any] | None = None, latch: EstopLatch | None = None) -> None:
        self.lab = lab
        # Told each plan as it starts to run ("retrieval" or "application"): the 3D view draws its path.
        self.on_plan = on_plan
        self.limits = limits if limits is not None else MotionLimits.from_mapping(lab.motion_table)
        self.clock = lab.clock
        self.on_event = on_event
        # the one E-stop latch (server/executor/latch.py): given by whoever else must see it (the API's
        # Services), else the executor's own; the send gate reads the same object
        self.latch = latch if latch is not None else EstopLatch()
        self.gate = SendGate(self.latch)
        self.cups = cup_source_for(lab, cup_sensor=cup_sensor)
        self._observe_lock = threading.RLock()
        self.actions = DeviceActions(lab, self.limits, self.gate, observe=self._observe_quietly,
                                     io_lock=self._observe_lock)
        self._stop_all = StopAll(lab)
        self._lock = threading.RLock()
        self._emit_lock = threading.Lock()
        self._seq = itertools.count(1)
        self._jobs: dict[str, Job] = {}
        self._order: list[str] = []
        self._run: _Run | None = None
        self._last_stop: StopReport | None = None
        self._last_cups: list[dict[str, Any]] | None = None
        self._observed_s = -math.inf  # clock time of the last cup observation (the world brought up to it)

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
        predict_tips_at(t_s) -> (4, 3): on a rotary platform, where the tips will be at clock time t_s.
        Raises JobBusyError, EstopLatchedError, NoValidPlanError (with reasons), ValueError.
        """
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule: expected one of {', '.join(SCHEDULES)}, got {schedule!r}")
        called_s = self.clock.now_s()
        teats = None if teats_robot_mm is None else as_array("teats_robot_mm", teats_robot_mm, (4, 3))
        with self._lock:
            self._refuse_if_busy_or_latched()
            job = Job(uuid.uuid4().hex[:12], schedule, created_s=self.clock.now_s(), cow_tag=cow_tag)
            run = _Run(job, schedule, teat_watch, predict_tips_at)
            if teat_watch is not None:  # the tracker's view from the start (following.py TeatTrack)
                run.track = TeatTrack(teat_watch, self.clock)
                run.track.start()
            try:
                run.retrieval = self._checked(plan_retrieval(self.lab.effector, self.limits, start=self.device_state(),
                                                             t0_s=0.0, workspace=self.lab.robot.workspace),
                                              "retrieval plan")
                if teats is not None:
                    self._accept_teats(run, teats, predict_tips_at,
                                       called_s if observed_at_s is None else observed_at_s)
            except BaseException:
                if run.track is not None:
                    run.track.stop()
                raise
            self._jobs[job.job_id] = job
            self._order.append(job.job_id)
            self._run = run
            self.cups.set_fine(False)
            job.cups = self._observe()
            job.planned["retrieval_s"] = round(run.retrieval.duration_s, 4)
            run.thread = threading.Thread(target=self._work, args=(run,), name=f"job-{job.job_id}", daemon=True)
            self._emit("job_started", run, schedule=schedule, teats_known=teats is not None)
            run.thread.start()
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
        called_s = self.clock.now_s()
        tips = as_array("tips_robot_mm", tips_robot_mm, (4, 3))
        with self._lock:
            run = self._run
            if run is None or run.job.job_id != job_id:
                if job_id in self._jobs:
                    raise JobStateError(f"job {job_id} is {self._jobs[job_id].state}; it does not take teats")
                raise JobNotFoundError(job_id)
            if run.job.state not in ("idle", "retrieving", "waiting_for_teats") or run.teats_event.is_set():
                raise JobStateError(f"job {job_id} is {run.job.state}; teats are taken only before the approach")
            self._accept_teats(run, tips, predict_tips_at if predict_tips_at is not None else run.predict,
                               called_s if observed_at_s is None else observed_at_s)
            return dict(run.job.planned)

    def abort(self, job_id: str, reason: str = "operator abort") -> None:
        """Abort a running job: stop, retract safely, end `aborted`."""
        with self._lock:
            run = self._run
            if run is None or run.job.job_id != job_id or run.job.finished:
                raise JobNotFoundError(job_id) if job_id not in self._jobs else JobStateError(
                    f"job {job_id} is {self._jobs[job_id].state}")
            run.abort_reason = reason
            run.teats_event.set()

    def estop(self, source: str = "api") -> dict[str, Any]:
        """E-stop: stop every device at once, latch, end the job. Returns the stop report (latency)."""
        requested = time.perf_counter()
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
                if not run.job.finished:
                    run.job.stop = report.as_dict()
        self._emit("estop", run, **report.as_dict())
        return report.as_dict()

    def reset(self, *, timeout_s: float = 10.0) -> dict[str, Any]:
        """Clear the E-stop / fault latch after the cause is gone, and make the devices commandable.

        Refused (ResetRefusedError) while the estop input is pressed, while a job is still ending,
        or if a device does not come back. Nothing moves during a reset (on a rotary platform it ends
        the controller's tracking of the platform, which the E-stop has stopped).
        """
        with self._lock:
            run = self._run
        if run is not None and run.thread is not None and not run.job.finished:
            if not self.latch.is_latched:
                raise JobBusyError(run.job.job_id, run.job.state)
            run.thread.join(timeout_s)
            if run.thread.is_alive():
                raise ResetRefusedError(f"job {run.job.job_id} is still ending; try again")
        try:
            inputs = self.lab.io.inputs()
        except DeviceError as error:
            raise ResetRefusedError(f"cannot read the inputs ({error}); check the robot controller link") from error
        if inputs.get("estop"):
            raise ResetRefusedError("the E-stop input is still active: release the E-stop button, then reset")
        for attempt in (1, 2):  # one retry: a single garbled exchange should not need a second reset
            try:
                self._recover_devices()
                break
            except (DeviceError, TimeoutError) as error:
                if attempt == 2:
                    raise ResetRefusedError(f"a device did not come back: {error}") from error
                time.sleep(0.1)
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
        self._emit("reset", None, cleared=was)
        return self.state()

    def job(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            if job_id not in self._jobs:
                raise JobNotFoundError(job_id)
            return self._jobs[job_id].as_dict()

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            return [self._jobs[j].as_dict() for j in self._order]

    def state(self) -> dict[str, Any]:
        """{state: idle | <job state> | estopped | fault, job_id, latched_by, estop: last stop report, cups}."""
        with self._lock:
            run = self._run
            active = run is not None and not run.job.finished
            latched_by = self.latch.source
            if latched_by is not None:
                state = "fault" if latched_by.startswith("fault") else "estopped"
            else:
                state = run.job.state if active else "idle"
            return {
                "state": state,
                "job_id": run.job.job_id if run is not None else None,
                "job_state": run.job.state if run is not None else None,
                "busy": active,
                "latched_by": latched_by,
                "estop": None if self._last_stop is None else self._last_stop.as_dict(),
                "cups": self._last_cups,
            }

    def wait(self, job_id: str, timeout_s: float | None = None) -> dict[str, Any]:
        """Block until the job has ended (or timeout_s wall seconds); returns the job."""
        with self._lock:
            if job_id not in self._jobs:
                raise JobNotFoundError(job_id)
            job = self._jobs[job_id]
        job.done_event.wait(timeout_s)
        return job.as_dict()

    def wait_for_state(self, job_id: str, states: tuple[str, ...] | str, timeout_s: float = 10.0) -> str:
        """Block until the job reaches one of `states` (or ends); returns its state (for tests and scripts)."""
        wanted = (states,) if isinstance(states, str) else tuple(states)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            if job_id not in self._jobs:
                raise JobNotFoundError(job_id)
            job = self._jobs[job_id]
        while time.monotonic() < deadline:
            if job.state in wanted or job.finished:
                return job.state
            time.sleep(0.001)
        return job.state

    def close(self) -> None:
        with self._lock:
            run = self._run
        if run is not None and not run.job.finished:
            self.estop("shutdown")
            if run.thread is not None:
                run.thread.join(5.0)
        self._stop_all.close()

    def device_state(self) -> DeviceState:
        """Where the devices are now, in plan terms (flange pose, joint values of eq. 2.1)."""
        T = np.asarray(self.lab.robot.pose(), float)
        linear = np.asarray(self.lab.linear.positions_mm(), float)
        servo = np.array([s.angle_rad() for s in self.lab.servos], float)
        x_L, theta = joints_from_actuators(self.lab.effector, linear, servo)
        return DeviceState(T, x_L, theta)

    # ------------------------------------------------------------------------------------
    # Planning and checking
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
            raise EstopLatchedError("the estop input")

    def guard_for(self, plan: Plan) -> TargetGuard:
        workspace = self.lab.robot.workspace
        if is_conveyor_plan(plan):
            # poses in C: the robot-frame y limits are checked on the carried path (check_plan) and by
            # the controller, which faults if tracking ever carries the arm out of its box
            workspace = workspace_in_C(workspace)
        return TargetGuard(workspace, self.lab.effector, plan.ceiling_flange_z_mm, plan.envelope)

    def check_plan(self, plan: Plan) -> list[str]:
        """Every reason not to run `plan`: the planner's validate, then the executor's guard on each target."""
        reasons = list(plan.reasons)
        if not plan.steps and not reasons:
            reasons.append("the plan has no steps")
        conveyor = is_conveyor_plan(plan)
        if plan.steps and conveyor:  # validated in C, its carried path against the robot-frame box
            reasons += conveyor_plan_reasons(plan, self.lab.robot.workspace, self.lab.effector)
        elif plan.steps:
            reasons += list(validate(plan, self.lab.robot.workspace, constants=self.lab.effector,
                                     limits=self.limits).reasons)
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

    def _checked(self, plan: Plan, what: str) -> Plan:
        reasons = self.check_plan(plan)
        if reasons:
            raise NoValidPlanError(reasons, what)
        return plan

    def _speed(self) -> float:
        real = self.clock.real_seconds(1.0)
        return 1.0 / real if real > 0 else math.inf

    def _plan_application_at(self, run: _Run, tips: NDArray, predict: TipsPredictor | None, t0_s: float) -> Plan:
        assert run.retrieval is not None
        platform = conveyor_platform(predict, self.limits)
        if platform is not None:  # the controller will track the platform from t0_s (see _start_conveyor)
            # The plan that runs starts later than TRACK ON by the synchronisation and its own planning
            # (`_start_conveyor`), during which the platform carries the arm on: plan for that start
            # now, so that the accepted plan's workspace check holds for the one that runs.
            delay = CONVEYOR_SYNC_ALLOWANCE_S + 2.0 * float(run.job.planned.get("planning_wall_s") or 0.1) * self._speed()
            plan = plan_conveyor_application(predict, platform.centre_mm[:2], platform.omega_rad_s,  # type: ignore[arg-type]
                                             self.lab.effector, self.limits, t_on_s=t0_s, t0_s=t0_s + delay,
                                             schedule=run.schedule,  # type: ignore[arg-type]
                                             start=run.retrieval.final_state(), workspace=self.lab.robot.workspace)
            return self._checked(plan, "application plan")
        if predict is not None:  # the RobotTrack segment chain and the predicted static plan are retired
            raise NoValidPlanError([ROTARY_NEEDS_CONVEYOR], "application plan")
        plan = plan_application(tips, self.lab.effector, self.limits, schedule=run.schedule,  # type: ignore[arg-type]
                                start=run.retrieval.final_state(), t0_s=t0_s, workspace=self.lab.robot.workspace)
        return self._checked(plan, "application plan")

    def _application_t0(self, run: _Run) -> float:
        """When the application can start: after the retrieval (and, planned now, after planning)."""
        now = self.clock.now_s()
        retrieval_end = run.job.planned.get("retrieval_expected_end_s")
        if retrieval_end is None:  # not started yet (sequential, or teats given at the start)
            retrieval_end = now + (run.retrieval.duration_s if run.retrieval is not None else 0.0)
        return max(now, retrieval_end)

    def _accept_teats(self, run: _Run, tips: NDArray, predict: TipsPredictor | None,
                      observed_at_s: float | None = None) -> None:
        known = self.clock.now_s()
        started = time.perf_counter()
        if run.track is not None:
            # the watch's motion counts from the images the tips came from; fixed before planning, which
            # takes clock time too (the samples around that instant must still be there)
            def expected(t: float, tips: NDArray = tips, predict: TipsPredictor | None = predict) -> NDArray:
                return np.asarray(predict(t), float) if predict is not None else tips

            run.track.set_reference(known if observed_at_s is None else float(observed_at_s), expected)
        try:
            t0 = self._application_t0(run) if predict is not None else 0.0
            if predict is not None:  # leave room for the planning itself (it takes clock time too)
                probe = self._plan_application_at(run, tips, predict, t0)
                cost = (time.perf_counter() - started) * self._speed()
                t0 = max(t0, known + 2.0 * cost + 0.05)
                plan = self._plan_application_at(run, tips, predict, t0)
                del probe
            else:
                plan = self._plan_application_at(run, tips, predict, t0)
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
            "planning_wall_s": round(time.perf_counter() - started, 4),
            "application_t0_s": round(plan.t0_s, 4) if predict is not None else None,
            "steps": [{"name": s.name, "phase": s.phase, "start_s": round(s.start_s - plan.t0_s, 4),
                       "duration_s": round(s.duration_s, 4)} for s in plan.steps],
        })
        run.teats_event.set()
        self._emit("teats", run, tips_robot_mm=job.teats_robot_mm, application_s=job.planned["application_s"])

    # ------------------------------------------------------------------------------------
    # The worker
    # ------------------------------------------------------------------------------------

    def _work(self, run: _Run) -> None:
        job = run.job
        final, reason = "done", None
        try:
            try:
                if run.schedule == "sequential":
                    self._wait_for_teats(run)
                    self._run_plan(run, run.retrieval, "retrieval")
                else:
                    self._run_plan(run, run.retrieval, "retrieval")
                    self._wait_for_teats(run)
                plan = self._application_now(run)
                run.under_cow = True
                self._run_plan(run, plan, "application")
                run.under_cow = False
                self._end_conveyor(run)
                self._park(run)
            except _Estopped:
                final, reason = "aborted", f"E-stop ({self.latch.source})"
                job.retracted = False
                self._settle_threads(run)
            except _Abort as abort:
                final, reason = "aborted", str(abort)
                self._emit("abort", run, reason=reason)
                job.retracted = self._stop_and_retract(run, reason)
                if self.latch.is_latched and not job.retracted:
                    reason += f"; then E-stop ({self.latch.source})"
            except _Failure as failure:
                final, reason = "fault", str(failure)
                self._emit("fault", run, reason=reason)
                job.retracted = self._stop_and_retract(run, reason, fault=True)
                self.latch.latch(f"fault: {reason}"[:300])  # kept if an E-stop latched first
        except Exception as error:  # noqa: BLE001 - whatever happens, the job must end and report
            log.exception("job %s: unexpected error", job.job_id)
            final, reason = "fault", f"executor error: {type(error).__name__}: {error}"
            try:
                self.estop(f"fault: {reason}"[:300])
            except Exception:  # noqa: BLE001
                pass
        finally:
            self._stop_following(run)
            if run.track is not None:
                run.track.stop()
            job.cups = self._observe()
            self.cups.set_fine(True)
            job.reason = reason
            job.ended_s = self.clock.now_s()
            self._set_state(run, final)
            counts = count_states(job.cups)
            self._emit("job_finished", run, result=final, reason=reason, cups=job.cups, cup_counts=counts,
                       cups_on_time_s=job.cups_on_time_s, placement_error_mm=job.placement_error_mm)
            job.done_event.set()

    def _park(self, run: _Run) -> None:
        """After the application (back at neutral, arms folded): wait at the park pose below the stand
        (`limits.park_at_stand`), so the next retrieval starts with the rise into contact. Only when no
        cup is on a pad (a held cup would hit the stand); a park plan the checks refuse is skipped
        (the robot stays at neutral, said in `planned["park"]`)."""
        if not self.limits.park_at_stand:
            return
        cups = self._observe()
        if any(c["state"] == "held" for c in cups):
            run.job.planned["park"] = "not parked: a cup is still on its pad"
            return
        plan = plan_park(self.lab.effector, self.limits, start=self.device_state(), workspace=self.lab.robot.workspace)
        reasons = self.check_plan(plan) if plan.steps else list(plan.reasons)
        if reasons:
            run.job.planned["park"] = "not parked: " + "; ".join(reasons)
            return
        if plan.steps:
            self._run_plan(run, plan, "park")
        run.job.planned["park"] = "parked"

    def _wait_for_teats(self, run: _Run) -> None:
        if run.teats_event.is_set() and run.application is not None:
            self._check_safety(run)
            return
        self._set_state(run, "waiting_for_teats")
        while not (run.teats_event.is_set() and run.application is not None):
            self._check_safety(run)
            run.teats_event.wait(0.005)
            if run.teats_event.is_set() and run.application is None:
                self._check_safety(run)  # woken by an abort or an E-stop
        self._check_safety(run)

    def _application_now(self, run: _Run) -> Plan:
        """The application plan for now: static plans run at once; rotary ones once the controller tracks the platform."""
        assert run.application is not None and run.teats is not None
        plan = run.application
        if run.predict is None:
            return plan
        assert is_conveyor_plan(plan), "a platform prediction is planned with the controller tracking it"
        return self._start_conveyor(run, plan)

    def _start_conveyor(self, run: _Run, plan: Plan) -> Plan:
        """TRACK ON when the plan says the stall is in reach, then the plan for the actual instant.

        Frame C is the robot frame at the TRACK ON instant, which the PC knows only to the link's
        latency (1 ms at 0.1 m/s is 0.1 mm), so the plan is made again for the instant the
        controller reports (a static plan: tens of ms; the arm meanwhile stands still in C)."""
        frame: ConveyorFrame = plan.info["conveyor"]
        while self.clock.now_s() < frame.t_on_s:  # the stall is not in reach before (wait_for_reach)
            self._check_safety(run)
            time.sleep(0.001)
        self._check_safety(run)
        robot = self.lab.robot
        platform = conveyor_platform(run.predict, self.limits)
        try:
            robot.start_tracking(frame.centre_xy_mm)
            run.tracking = True
            # The instant C was fixed, in clock time, from the controller's own angle since then
            # (θ − θ0 over ω): exact to the status round trip, whatever the TRACK ON's latency was.
            before = self.clock.now_s()
            state, angle_rad = robot.tracking_state()
            after = self.clock.now_s()
        except DeviceError as error:
            raise _Failure(f"the robot controller did not start tracking the platform: {error}", error) from error
        if state != "ON":
            raise _Failure(f"the robot controller reports tracking {state} right after synchronising")
        omega = float(platform.omega_rad_s)  # type: ignore[union-attr]
        t_on = 0.5 * (before + after) - (float(angle_rad) / omega if omega != 0.0 else 0.0)
        run.job.planned["conveyor_t_on_s"] = round(t_on, 4)
        run.job.planned["conveyor_t_on_late_s"] = round(t_on - frame.t_on_s, 4)
        cost = float(run.job.planned.get("planning_wall_s") or 0.05) * self._speed()
        started = time.perf_counter()
        try:
            fresh = plan_conveyor_application(run.predict, platform.centre_mm[:2], platform.omega_rad_s,  # type: ignore[arg-type, union-attr]
                                              self.lab.effector, self.limits, t_on_s=t_on,
                                              t0_s=max(t_on, self.clock.now_s() + 1.5 * cost + 0.02),
                                              schedule=run.schedule,  # type: ignore[arg-type]
                                              start=run.retrieval.final_state(),  # type: ignore[union-attr]
                                              workspace=robot.workspace, allow_wait=False)
            fresh = self._checked(fresh, "application plan")
        except (NoValidPlanError, ValueError) as error:
            reasons = list(getattr(error, "reasons", [str(error)]))
            run.job.planned["replan_refused"] = reasons
            raise _Abort("tracking the platform, the plan for the actual start found no valid plan: "
                         + "; ".join(reasons)) from error
        run.job.planned["conveyor_replan_wall_s"] = round(time.perf_counter() - started, 4)
        run.application, run.conveyor = fresh, fresh.info["conveyor"]
        return fresh

    def _end_conveyor(self, run: _Run) -> None:
        """TRACK OFF after the routine (the arm back behind the cow): it coasts to rest in the robot frame."""
        if not run.tracking:
            return
        try:
            self.lab.robot.stop_tracking()
        except DeviceError as error:
            raise _Failure(f"the robot controller did not stop tracking the platform: {error}", error) from error
        run.tracking = False

    # -- running one plan ----------------------------------------------------------------

    def _run_plan(self, run: _Run, plan: Plan, kind: str) -> None:
        guard = self.guard_for(plan)
        if self.on_plan is not None:
            try:
                self.on_plan(plan, kind)
            except Exception:  # noqa: BLE001 - drawing a plan must never stop the job
                pass
        origin = self.clock.now_s()
        if kind == "retrieval":
            run.job.planned["retrieval_expected_end_s"] = origin + plan.duration_s
            self._set_state(run, "retrieving")
        lag = [0.0]
        steps = sorted(plan.steps, key=lambda s: (s.start_s, plan.steps.index(s)))
        offsets = self._segment_offsets(plan)
        pending = list(steps)
        active: dict[str, tuple[Step, threading.Thread, dict[str, Any]]] = {}
        ended: dict[str, float] = {}
        last_observe = time.monotonic()

        def planned(t_plan: float) -> float:
            return origin + (t_plan - plan.t0_s)

        def note_late(actual: float, planned_time: float) -> None:
            with run.lock:
                lag[0] = max(lag[0], actual - planned_time)

        while pending or active:
            self._check_safety(run)
            for name, (step, thread, box) in list(active.items()):
                if thread.is_alive():
                    continue
                del active[name]
                if box.get("error") is not None:
                    self._fail_step(run, step, box["error"])
                end = box["end_s"]
                ended[name] = end
                note_late(end, planned(step.end_s))
                self._record_step(run, step, box, "done")
                self._emit("step_done", run, step=step.name, phase=step.phase, started_s=box["start_s"], ended_s=end)
                if step.name == "release":
                    run.job.cups_released_s = end
            if kind == "application":
                self._follow_from_approach(run, plan, guard, ended)
            now = self.clock.now_s()
            held_robot: list[Step] = []  # robot steps due but waiting for their arms' drives
            for step in list(pending):
                if any(a not in ended for a in step.after):
                    continue
                if any(other.name not in ended and other.end_s <= step.start_s - 1e-6
                       for other in steps if other is not step):
                    continue
                # a robot move never starts before the arm moves planned to start with or before it have
                # been accepted by their drives (their lateness then delays the robot: folding on the way
                # out must not lag the robot leaving between the legs)
                due = max([planned(step.start_s) + lag[0]] + [ended[a] + step.delay_s for a in step.after])
                if now < due:
                    continue
                if isinstance(step.action, ROBOT_ACTIONS) and any(
                        isinstance(other.action, (LinearMove, ServoMove)) and other.name not in ended
                        and other.start_s <= step.start_s + 1e-6
                        and (other.name not in active or "commanded_s" not in active[other.name][2])
                        for other in steps if other is not step):
                    held_robot.append(step)
                    continue
                pending.remove(step)
                box: dict[str, Any] = {"start_s": self.clock.now_s()}
                note_late(box["start_s"], planned(step.start_s))
                seg = offsets.get(step.name, ())

                def on_segment(k: int, step=step, seg=seg) -> None:
                    if k < len(seg):
                        note_late(self.clock.now_s(), planned(step.start_s + seg[k]))

                def on_commanded(step=step, box=box) -> None:
                    box["commanded_s"] = self.clock.now_s()
                    note_late(box["commanded_s"], planned(step.start_s))

                thread = threading.Thread(target=self._step_thread, args=(run, step, guard, box, on_segment, on_commanded),
                                          name=f"step-{step.name}", daemon=True)
                active[step.name] = (step, thread, box)
                run.threads.append(thread)
                self._update_phase(run, plan, active, held_robot)
                self._emit("step_started", run, step=step.name, phase=step.phase, planned_start_s=round(
                    step.start_s - plan.t0_s, 4), started_s=round(box["start_s"] - origin, 4))
                thread.start()
            self._update_phase(run, plan, active, held_robot)
            if time.monotonic() - last_observe > OBSERVE_S:
                self._observe()
                last_observe = time.monotonic()
            time.sleep(0.001)

    # -- following the swaying teats (static plans) -----------------------------------------

    def _static_following(self, run: _Run, plan: Plan) -> bool:
        """The arms follow the tracked teats from the end of the approach (server/executor/following.py)
        on a static stall, and in the platform's frame C when the controller tracks it (server/executor/conveyor.py)."""
        return (run.track is not None and (run.predict is None or run.conveyor is not None) and run.teats is not None
                and any(s.name == "rise" for s in plan.steps) and any(s.name == "approach" for s in plan.steps))

    def _follow_from_approach(self, run: _Run, plan: Plan, guard: TargetGuard, ended: dict[str, float]) -> None:
        if run.follower is None and "approach" in ended and "rise" not in ended and self._static_following(run, plan):
            groups: dict[Any, list[str]] = {}
            for s in plan.steps:
                if s.phase != "positioning":
                    continue
                if isinstance(s.action, LinearMove):
                    groups.setdefault("linear", []).append(s.name)
                elif isinstance(s.action, ServoMove):
                    for axis in s.action.axes:
                        groups.setdefault(axis, []).append(s.name)

            def ready(device: Any, groups: dict[Any, list[str]] = groups) -> bool:
                return all(name in ended for name in groups.get(device, ()))

            placement = plan.info.get("arm_placement") or plan.info.get("placement")
            rise = plan.step("rise").action
            assert run.teats is not None and placement is not None
            track, tips = run.track, run.teats
            if run.conveyor is not None:  # the plan aims in C: the clicks carried to TRACK ON, motion turned
                track, tips = TrackInFrame(run.track, run.conveyor), np.asarray(plan.info["tips_C_mm"], float)
            run.follower = ArmFollower(self, track, tips, np.asarray(rise.T_robot_flange, float),  # type: ignore[arg-type]
                                       placement.x_L_mm, placement.theta_rad, guard, ready, run.cancel)
            run.threads += run.follower.start()
        elif run.follower is not None and "rise" in ended and not run.follower._stop.is_set():  # noqa: SLF001
            self._stop_following(run, join=False)

    def _stop_following(self, run: _Run, *, join: bool = True) -> None:
        follower = run.follower
        if follower is None:
            return
        stopping = not follower._stop.is_set()  # noqa: SLF001
        if join:
            follower.stop()
        else:
            follower._stop.set()  # noqa: SLF001 - the threads end within one send; joined at the job's end
        if stopping or follower.stopped_s is None:
            follower.stopped_s = self.clock.now_s()
        summary = follower.summary()
        run.job.planned["arm_follow"] = summary
        run.job.planned["arm_follow_updates"] = int(sum(summary["updates"].values()))

    def _segment_offsets(self, plan: Plan) -> dict[str, tuple[float, ...]]:
        """Per robot step: planned start of each straight segment after the first, from the step start."""
        out: dict[str, tuple[float, ...]] = {}
        T = np.array(plan.initial.T_robot_flange)
        for step in sorted(plan.steps, key=lambda s: s.start_s):
            a = step.action
            if not isinstance(a, RobotMove):
                continue
            t, starts = 0.0, []
            for k, pose in enumerate(a.path):
                if k > 0:
                    starts.append(t)
                length = robot_segment_length_mm(T, pose, self.limits.robot_rotation_radius_mm)
                t += TrapezoidalProfile(length, a.speed_mm_s, self.limits.robot_acceleration_mm_s2).duration_s
                T = np.array(pose)
            out[step.name] = tuple(starts)
        return out

    def _step_thread(self, run: _Run, step: Step, guard: TargetGuard, box: dict[str, Any],
                     on_segment: Callable[[int], None], on_commanded: Callable[[], None] | None = None) -> None:
        try:
            deadline = self.actions.deadline(step.duration_s)
            a = step.action
            if isinstance(a, RobotMove):
                # the arms follow the tracked teats (run.follower, from the end of the approach): the robot
                # itself never shifts
                arms_follow = run.follower is not None
                if step.name == "rise":
                    self.cups.set_fine(True)
                    if arms_follow:
                        run.follower.precise.set()  # type: ignore[union-attr]
                        moved = run.track.movement_mm() if run.track is not None else None
                        if moved is not None:  # the udder's tracked shift the arms absorb (no robot shift)
                            run.job.planned["tracked_shift_mm"] = np.round(moved.mean(axis=0), 3).tolist()
                for k, pose in enumerate(a.path):
                    self.actions.robot_move(np.array(pose), a.speed_mm_s, guard, run.cancel, deadline,
                                            on_start=(lambda k=k: on_segment(k - 1)) if k > 0 else None)
                if step.name == "rise" and arms_follow:  # cups no teat went into: try again (reattach.py)
                    reattach_missed_cups(self, run, np.array(a.path[-1]), a.speed_mm_s, guard)
                if step.name == "rise" and self.cups.ground_truth:
                    errors = self.cups.placement_errors()
                    run.job.placement_error_mm = errors
                    self._emit("placement_error", run, cups=errors)
            elif isinstance(a, LinearMove):
                self.actions.linear_move(a.targets_mm, guard, run.cancel, deadline, duration_s=step.duration_s,
                                         on_start=on_commanded)
            elif isinstance(a, ServoMove):
                self.actions.servo_move(a.targets_rad, a.axes, guard, run.cancel, deadline, duration_s=step.duration_s,
                                        on_start=on_commanded)
            elif isinstance(a, SetOutputs):
                on = any(a.outputs.values())
                self.actions.set_outputs(a.outputs)
                self.cups.note_pads(on, at_stand=step.phase == "retrieving", at_top=step.phase == "releasing")
                self.actions.sleep(step.duration_s, run.cancel)
            elif isinstance(a, CheckAttachment):
                run.job.cups = self._observe()
                self.cups.set_fine(False)
                self.actions.sleep(step.duration_s, run.cancel)
            elif isinstance(a, Wait):
                self.actions.sleep(step.duration_s, run.cancel)
            else:  # check_plan refuses these; never let one pass as "done"
                raise _Failure(f"step {step.name!r}: the executor does not know the action {type(a).__name__}")
        except Cancelled:
            box["cancelled"] = True
        except BaseException as error:  # noqa: BLE001 - handed to the worker
            box["error"] = error
        finally:
            box["end_s"] = self.clock.now_s()

    def _fail_step(self, run: _Run, step: Step, error: BaseException) -> None:
        if isinstance(error, _Abort):
            raise error
        if isinstance(error, EstopLatchedError) or self.latch.is_latched:
            raise _Estopped()
        kind = "timeout" if isinstance(error, (StepTimeout, TimeoutError)) or "Timeout" in type(error).__name__ else "fault"
        raise _Failure(f"step {step.name!r} ({step.phase}): device {kind}: {type(error).__name__}: {error}", error)

    def _record_step(self, run: _Run, step: Step, box: dict[str, Any], status: str) -> None:
        run.job.steps.append({"name": step.name, "phase": step.phase, "status": status,
                              "planned_duration_s": round(step.duration_s, 4),
                              "started_s": round(box["start_s"], 4), "ended_s": round(box.get("end_s", math.nan), 4)})

    def _update_phase(self, run: _Run, plan: Plan, active: dict[str, tuple[Step, threading.Thread, dict]],
                      held_robot: list[Step] | None = None) -> None:
        """The job's state: the robot's step phase if it moves (or is about to), else the furthest
        active phase; never backwards."""
        if not active and not held_robot:
            return
        robot = [s.phase for s, _, _ in active.values() if isinstance(s.action, ROBOT_ACTIONS)]
        robot += [s.phase for s in held_robot or ()]
        phases = [p for p in (robot or [s.phase for s, _, _ in active.values()]) if p in APPLICATION_PHASES]
        if not phases:
            return
        target = max(phases, key=APPLICATION_PHASES.index)
        current = run.phase
        if current in APPLICATION_PHASES and APPLICATION_PHASES.index(target) <= APPLICATION_PHASES.index(current):
            return
        # visit the phases the plan has between (overlapped: positioning runs during the approach)
        present = {s.phase for s in plan.steps}
        start = APPLICATION_PHASES.index(current) + 1 if current in APPLICATION_PHASES else 0
        for phase in APPLICATION_PHASES[start:APPLICATION_PHASES.index(target) + 1]:
            if phase in present:
                self._set_state(run, phase)

    def _set_state(self, run: _Run, state: str) -> None:
        if run.job.state == state:
            return
        run.phase = state
        run.job.state = state
        run.job.states.append((state, self.clock.now_s()))
        self._emit("state", run)

    # -- safety --------------------------------------------------------------------------

    def _check_safety(self, run: _Run) -> None:
        if self.latch.is_latched:
            raise _Estopped()
        if run.abort_reason is not None:
            raise _Abort(run.abort_reason)
        now_wall = time.monotonic()
        if now_wall - getattr(run, "_last_input_poll", 0.0) >= INPUT_POLL_S:
            run._last_input_poll = now_wall  # type: ignore[attr-defined]
            try:
                inputs = self.lab.io.inputs()
            except DeviceError as error:
                raise _Failure(f"cannot read the inputs: {error}", error) from error
            if inputs.get("estop"):
                self.estop("estop input")
                raise _Estopped()
            if inputs.get("cow_movement") and run.phase in COW_PHASES:
                raise _Abort(f"the cow moved (cow_movement input) while {run.phase}")
            if run.teat_watch is not None and run.phase in WATCH_PHASES:
                self._check_teats(run)

    def _check_teats(self, run: _Run) -> None:
        track = run.track
        if track is not None and track.failed is not None:
            error = track.failed
            raise _Abort(f"the teat watch failed ({type(error).__name__}: {error}); cannot see the teats")
        if track is not None and track.ready:
            # the tracked displacement since the click (the click's own error is not a movement)
            moved_mm = track.movement_mm()
            if moved_mm is None:
                return
            moved = np.linalg.norm(moved_mm, axis=1)
            worst = int(np.argmax(moved))
            if moved[worst] > self.limits.teat_movement_abort_mm:
                raise _Abort(f"teat {worst + 1} moved {moved[worst]:.1f} mm from where the plan put its cup "
                             f"(> {self.limits.teat_movement_abort_mm:g} mm) while {run.phase}")
            return
        try:
            seen = run.teat_watch()  # type: ignore[misc]
        except Exception as error:  # noqa: BLE001 - a broken tracker must not hide a moving cow
            raise _Abort(f"the teat watch failed ({type(error).__name__}: {error}); cannot see the teats") from error
        if seen is None:
            return
        tips = np.asarray(seen, float).reshape(4, 3)
        expected = run.expected_tips(self.clock.now_s())
        if expected is None:
            return
        moved = np.linalg.norm(tips - expected, axis=1)
        worst = int(np.argmax(moved))
        if moved[worst] > self.limits.teat_movement_abort_mm:
            raise _Abort(f"teat {worst + 1} moved {moved[worst]:.1f} mm from where the plan put its cup "
                         f"(> {self.limits.teat_movement_abort_mm:g} mm) while {run.phase}")

    # -- stopping, recovering, retracting ------------------------------------------------

    def _settle_threads(self, run: _Run, timeout_s: float = 2.0) -> None:
        run.cancel.set()
        deadline = time.monotonic() + timeout_s
        for thread in list(run.threads):
            thread.join(max(0.0, deadline - time.monotonic()))

    def _stop_and_retract(self, run: _Run, reason: str, *, fault: bool = False) -> bool:
        """Stop everything at once, make the devices commandable, retract; False if it could not."""
        report = self._stop_all(f"{'fault' if fault else 'abort'}: {reason}"[:200])
        run.job.stop = report.as_dict()
        self._settle_threads(run)
        if self.latch.is_latched:
            return False
        try:
            self._recover_devices()
        except (DeviceError, TimeoutError) as error:
            self._latch_after_failure(run, f"recovery failed: {error}")
            return False
        try:
            self._retract(run)
            self._end_conveyor(run)  # on a rotary platform the retract ran in C, behind the cow now
            return True
        except _Estopped:
            return False
        except (DeviceError, TimeoutError, TargetRefusedError, Cancelled, _Failure) as error:
            self._stop_all(f"retract failed: {error}"[:200])
            self._latch_after_failure(run, f"retract failed: {error}")
            return False

    def _latch_after_failure(self, run: _Run, why: str) -> None:
        self.latch.latch(f"fault: {why}"[:300])
        self._emit("fault", run, reason=why)

    def _recover_devices(self, timeout_s: float = 5.0) -> None:
        """After stops/faults: robot idle and reset, linear axes Idle, servos enabled. Nothing moves."""
        lab = self.lab
        deadline = time.monotonic() + timeout_s
        while lab.robot.is_moving and time.monotonic() < deadline:
            time.sleep(0.002)
        refresh = getattr(lab.robot, "refresh_status", None)
        robot_state = refresh() if refresh is not None else None
        if robot_state in (None, "FAULT", "ESTOP"):
            lab.robot.reset()
        if refresh is not None and refresh() not in ("IDLE",):
            raise TimeoutError(f"the robot controller stays {refresh()} after reset")
        # linear: wait for a feed hold to come to rest, then reset (grbl keeps the position) and unlock
        while time.monotonic() < deadline:
            status = lab.linear.status()
            if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0):
                break
            time.sleep(0.003)
        status = lab.linear.status()
        if status.state != "Idle":
            status = lab.linear.soft_reset()
        if status.state == "Alarm" or status.needs_reset:
            if status.needs_reset:
                status = lab.linear.soft_reset()
            lab.linear.unlock()
            status = lab.linear.status()
        if status.state != "Idle":
            raise TimeoutError(f"linear axes stay '{status.state}' (alarm {status.alarm_code}) after reset/unlock")
        for servo in lab.servos:
            state = servo.state
            if state in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
                servo.fault_reset()
            if servo.state is not ServoState.OPERATION_ENABLED:
                servo.enable()
            if not servo.is_homed():
                raise TimeoutError(f"{servo.name} lost its home after the fault; home it before moving the arm")

    def _retract(self, run: _Run) -> None:
        """Down first (by the stroke), fold the arms, then out (through the entry point if under the cow) to neutral.

        Tracking the platform (poses in C, `run.tracking`): the two folds run at once (the platform
        carries the arm ≈ 0.1 m for every second spent under the cow), the arm goes out to the entry
        behind her legs, then TRACK OFF — from there her legs pass it sideways, never backwards —
        and straight back to the neutral distance and to neutral in the robot frame."""
        self._set_state(run, "retracting")
        cancel = threading.Event()
        workspace = self.lab.robot.workspace
        tracking = run.tracking
        if tracking:  # y is checked on the robot-frame pose by the controller (it faults outside its box)
            workspace = workspace_in_C(workspace)
        guard = TargetGuard(workspace, self.lab.effector)
        limits = self.limits
        fast = limits.robot_fast_speed_mm_s

        def check() -> None:
            if self.latch.is_latched:
                raise _Estopped()

        def move_to(pose: NDArray[np.float64], guard: TargetGuard = guard) -> None:
            check()
            length = float(np.linalg.norm(pose[:3, 3] - self.lab.robot.pose()[:3, 3]))
            self.actions.robot_move(pose, fast, guard, cancel, self.actions.deadline(length / fast + 2.0))

        check()
        T = np.asarray(self.lab.robot.pose(), float)
        down = T.copy()
        down[2, 3] = max(T[2, 3] - limits.stroke_mm, self.lab.robot.workspace.z_min_mm)
        self.actions.robot_move(down, fast, guard, cancel, self.actions.deadline(limits.stroke_mm / fast + 1.0))
        check()
        state = self.device_state()
        x_home = np.array([arm.linear_home_mm for arm in self.lab.effector.arms])
        th_home = np.array([arm.theta_home_rad for arm in self.lab.effector.arms])
        fold_linear = bool(np.any(np.abs(state.x_L_mm - x_home) > 0.01))
        entry = run.application.info.get("entry_pose") if (run.under_cow and run.application is not None) else None
        out = None
        if entry is not None:
            out = np.array(entry, float)
            out[2, 3] = down[2, 3]
        left_early = False
        if tracking and fold_linear:
            # servos and linear axes fold at once; the arm leaves as soon as the servos are home if the
            # band allows it with the linear axes anywhere between where they are and home
            envelope = run.application.envelope if run.application is not None else None
            clear = (lambda: out is not None and envelope is not None and not envelope.moving
                     and self._out_is_clear(envelope, down, out, state.x_L_mm, x_home, th_home))
            left_early = self._fold_together(th_home, x_home, guard, cancel,
                                             while_linear=(lambda: move_to(out)) if clear() else None)
        else:
            self.actions.servo_move(th_home, (0, 1, 2, 3), guard, cancel, self.actions.deadline(2.0))
            check()
            if fold_linear:
                self.actions.linear_move(x_home, guard, cancel, self.actions.deadline(4.0))
        check()
        neutral = neutral_pose(limits)
        if tracking:
            if out is not None and not left_early:
                move_to(out)
            self._end_conveyor(run)
            check()
            back = np.asarray(self.lab.robot.pose(), float).copy()   # the robot frame from TRACK OFF on
            back[0, 3] = min(float(neutral[0, 3]), float(back[0, 3]))
            # the platform may have carried it to the box's edge (the driver's box is inside the
            # controller's): straight back, into the box
            ws = self.lab.robot.workspace
            back[1, 3] = min(max(float(back[1, 3]), ws.y_min_mm), ws.y_max_mm)
            robot_guard = TargetGuard(self.lab.robot.workspace, self.lab.effector)
            for pose in (back, neutral):
                move_to(pose, robot_guard)
        else:
            for pose in ([out, neutral] if out is not None else [neutral]):
                move_to(pose)
        self._observe()

    def _fold_together(self, th_home: NDArray[np.float64], x_home: NDArray[np.float64], guard: TargetGuard,
                       cancel: threading.Event, *, while_linear: Callable[[], None] | None = None) -> bool:
        """Servos and linear axes home at once (each its own link; the SendGate lets them overlap);
        `while_linear()` (the robot leaving) runs once the servos are home, while the linear axes may
        still fold. True if it ran."""
        errors: list[BaseException] = []

        def linear() -> None:
            try:
                self.actions.linear_move(x_home, guard, cancel, self.actions.deadline(4.0))
            except BaseException as error:  # noqa: BLE001 - re-raised in the retract's thread
                errors.append(error)

        thread = threading.Thread(target=linear, name="retract-linear", daemon=True)
        thread.start()
        ran = False
        try:
            self.actions.servo_move(th_home, (0, 1, 2, 3), guard, cancel, self.actions.deadline(2.0))
            if while_linear is not None and not errors:
                while_linear()
                ran = True
        finally:
            thread.join(5.0)
        if errors:
            raise errors[0]
        return ran

    def _out_is_clear(self, envelope: Any, T_from: NDArray[np.float64], T_to: NDArray[np.float64],
                      x_now: NDArray[np.float64], x_home: NDArray[np.float64], th_home: NDArray[np.float64]) -> bool:
        """The straight move T_from → T_to keeps the legs band with the servos home and the linear axes
        at either end of their fold (the band's lateral rule does not depend on them; its length
        does, so both ends are checked), sampled every 5 mm."""
        steps = max(2, int(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / 5.0) + 1)
        u = np.linspace(0.0, 1.0, steps)
        T = np.broadcast_to(T_from, (steps, 4, 4)).copy()
        T[:, :3, 3] = T_from[:3, 3] + u[:, None] * (T_to[:3, 3] - T_from[:3, 3])
        for x_L in (np.asarray(x_now, float), np.asarray(x_home, float)):
            bad, _ = envelope_violations(envelope, self.lab.effector, T, np.broadcast_to(x_L, (steps, 4)),
                                         np.broadcast_to(th_home, (steps, 4)))
            if bad.any():
                return False
        return True

    # -- cups and events -----------------------------------------------------------------

    def _observe_quietly(self) -> None:
        self._observe()

    def _observe_if_older(self, max_age_s: float) -> None:
        """Bring the cups (the simulated world) up to now unless that was done within `max_age_s` of
        clock time — the arm-following threads call it before each send: the first one updates the
        world, the others find it fresh and skip (each update costs ms of CPU and holds the lock)."""
        if self.clock.now_s() - self._observed_s <= max_age_s:
            return
        self._observe()

    def _observe(self) -> list[dict[str, Any]]:
        with self._observe_lock:
            self._observed_s = self.clock.now_s()
            try:
                cups = self.cups.observe()
            except Exception as error:  # noqa: BLE001 - accounting must not crash a move
                log.warning("cup observation failed: %s", error)
                return self._last_cups or []
            changed = cups_changed(self._last_cups, cups)
            self._last_cups = cups
        if changed:
            run = self._run
            if run is not None and not run.job.finished:
                run.job.cups = cups
            self._emit("cups", run, cups=cups, cup_counts=count_states(cups))
        return cups

    def _emit(self, kind: str, run: _Run | None, **fields: Any) -> None:
        if self.on_event is None:
            return
        event = {"type": kind, "seq": next(self._seq), "job_id": run.job.job_id if run is not None else None,
                 "state": run.job.state if run is not None else self.state()["state"],
                 "t_s": round(self.clock.now_s(), 4), "wall_time": time.time(), **fields}
        with self._emit_lock:
            try:
                self.on_event(event)
            except Exception:  # noqa: BLE001
                log.exception("on_event raised for %s", kind)


def cups_changed(before: list[dict[str, Any]] | None, after: list[dict[str, Any]]) -> bool:
    if before is None:
        return True
    return [(c["state"], c["teat"], c["engaged"]) for c in before] != [(c["state"], c["teat"], c["engaged"]) for c in after]


__all__ = ["JobExecutor", "SCHEDULES", "cups_changed"]
