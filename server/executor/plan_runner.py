"""Running one plan on the devices: when each step starts, and what the job's phase is meanwhile.

Each step starts when its predecessors (`after`) have ended plus its delay, and never earlier
than its planned offset from the plan's actual start plus the largest lateness seen so far (step
starts, step ends, robot waypoint segments): the plan's timeline slides later when the devices
run late but never compresses, so the overlapped schedule never unfolds the arms earlier relative
to the robot than the planner proved safe; and a robot move waits until the arm moves planned to
start with it have been accepted by their drives (so a slow link delays the robot, not the fold,
on the way out between the legs). No step starts before every step the plan ends before it has
ended. Each step runs in its own thread (step_actions.py) with a timeout of 2 × planned + 2 s of
clock time, + 3 s for the links; the loop checks safety every tick (safety.py), starts and
stops the arm following (following.py), and observes the cups while nothing is sent.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from core.motion_profile import TrapezoidalProfile
from core.planning.durations import robot_segment_length_mm
from core.planning.plan import LinearMove, Plan, RobotMove, ServoMove, Step
from server.executor.actions import StepTimeout
from server.executor.context import ExecutorContext
from server.executor.errors import EstopLatchedError
from server.executor.following import ArmFollowing
from server.executor.guard import TargetGuard
from server.executor.planning import ROBOT_ACTIONS
from server.executor.run_state import Aborted, Estopped, Failed, JobRun
from server.executor.step_actions import StepActions

__all__ = ["PlanRunner", "APPLICATION_PHASES", "OBSERVE_S"]

APPLICATION_PHASES = ("approaching", "positioning", "applying", "releasing", "retracting")
OBSERVE_S = 0.1           # clock seconds between cup observations while nothing is sent (every send observes
                          # first, so the simulated world is brought up to date before a command changes a path)
SAFETY_TICK_S = 0.02      # clock seconds at most between rounds of the plan loop: the safety checks
                          # read the inputs every INPUT_POLL_S (the same 20 ms), and a step ending, a drive
                          # accepting its command, a step falling due, abort() or an E-stop wakes it sooner,
                          # at that instant (the E-stop's stops go to the devices at once, not through here)


class PlanRunner:
    """guard_for(plan) -> TargetGuard (planning.py); check_safety(run) raises to end the plan (safety.py)."""

    def __init__(self, ctx: ExecutorContext, steps: StepActions, following: ArmFollowing,
                 guard_for: Callable[[Plan], TargetGuard], check_safety: Callable[[JobRun], None]) -> None:
        self.ctx = ctx
        self.steps = steps
        self.following = following
        self.guard_for = guard_for
        self.check_safety = check_safety

    def run(self, run: JobRun, plan: Plan, kind: str) -> None:
        """Run `plan` to its end ("retrieval", "application" or "park"); raises Estopped / Aborted / Failed."""
        ctx, waits, events = self.ctx, self.ctx.waits, self.ctx.events
        guard = self.guard_for(plan)
        events.plan_started(plan, kind)
        origin = waits.now_s()
        if kind == "retrieval":
            run.job.planned["retrieval_expected_end_s"] = origin + plan.duration_s
            events.set_state(run, "retrieving")
        lag = [0.0]
        lag_lock = threading.Lock()  # never held across a wait
        steps = sorted(plan.steps, key=lambda s: (s.start_s, plan.steps.index(s)))
        offsets = self.segment_offsets(plan)
        pending = list(steps)
        active: dict[str, tuple[Step, Any, dict[str, Any]]] = {}
        ended: dict[str, float] = {}
        last_observe = waits.now_s()
        wake = waits.event()  # set by a step thread that ends or whose drives accepted their commands
        run.plan_wake = wake  # and by abort() and the E-stop

        def run_step(*args: Any) -> None:
            try:
                self.steps.run(*args)
            finally:
                wake.set()

        def planned(t_plan: float) -> float:
            return origin + (t_plan - plan.t0_s)

        def note_late(actual: float, planned_time: float) -> None:
            with lag_lock:
                lag[0] = max(lag[0], actual - planned_time)

        while pending or active:
            wake.clear()
            self.check_safety(run)
            for name, (step, thread, box) in list(active.items()):
                if thread.is_alive():
                    continue
                del active[name]
                if box.get("error") is not None:
                    self._fail_step(step, box["error"])
                end = box["end_s"]
                ended[name] = end
                note_late(end, planned(step.end_s))
                self._record_step(run, step, box, "done")
                events.emit("step_done", run, step=step.name, phase=step.phase, started_s=box["start_s"], ended_s=end)
                if step.name == "release":
                    run.job.cups_released_s = end
            if kind == "application":
                self.following.start_if_due(run, plan, guard, ended)
            now = waits.now_s()
            next_due = math.inf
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
                    next_due = min(next_due, due)
                    continue
                if isinstance(step.action, ROBOT_ACTIONS) and any(
                        isinstance(other.action, (LinearMove, ServoMove)) and other.name not in ended
                        and other.start_s <= step.start_s + 1e-6
                        and (other.name not in active or "commanded_s" not in active[other.name][2])
                        for other in steps if other is not step):
                    held_robot.append(step)
                    continue
                pending.remove(step)
                box: dict[str, Any] = {"start_s": waits.now_s()}
                note_late(box["start_s"], planned(step.start_s))
                seg = offsets.get(step.name, ())

                def on_segment(k: int, step: Step = step, seg: tuple[float, ...] = seg) -> None:
                    if k < len(seg):
                        note_late(waits.now_s(), planned(step.start_s + seg[k]))

                def on_commanded(step: Step = step, box: dict[str, Any] = box) -> None:
                    box["commanded_s"] = waits.now_s()
                    note_late(box["commanded_s"], planned(step.start_s))
                    wake.set()  # a robot step held for this drive may go now

                thread = waits.thread(run_step, name=f"step-{step.name}",
                                      args=(run, step, guard, box, on_segment, on_commanded))
                active[step.name] = (step, thread, box)
                run.threads.append(thread)
                self._update_phase(run, plan, active, held_robot)
                events.emit("step_started", run, step=step.name, phase=step.phase, planned_start_s=round(
                    step.start_s - plan.t0_s, 4), started_s=round(box["start_s"] - origin, 4))
                thread.start()
            self._update_phase(run, plan, active, held_robot)
            if waits.now_s() - last_observe > OBSERVE_S:
                ctx.observer.observe()
                last_observe = waits.now_s()
            if pending or active:
                waits.wait_event(wake, min(SAFETY_TICK_S, max(next_due - waits.now_s(), 0.0)))

    def segment_offsets(self, plan: Plan) -> dict[str, tuple[float, ...]]:
        """Per robot step: planned start of each straight segment after the first, from the step start."""
        limits = self.ctx.limits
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
                length = robot_segment_length_mm(T, pose, limits.robot_rotation_radius_mm)
                t += TrapezoidalProfile(length, a.speed_mm_s, limits.robot_acceleration_mm_s2).duration_s
                T = np.array(pose)
            out[step.name] = tuple(starts)
        return out

    def _fail_step(self, step: Step, error: BaseException) -> None:
        if isinstance(error, Aborted):
            raise error
        if isinstance(error, EstopLatchedError) or self.ctx.latch.is_latched:
            raise Estopped()
        kind = "timeout" if isinstance(error, (StepTimeout, TimeoutError)) or "Timeout" in type(error).__name__ else "fault"
        raise Failed(f"step {step.name!r} ({step.phase}): device {kind}: {type(error).__name__}: {error}", error)

    @staticmethod
    def _record_step(run: JobRun, step: Step, box: dict[str, Any], status: str) -> None:
        run.job.steps.append({"name": step.name, "phase": step.phase, "status": status,
                              "planned_duration_s": round(step.duration_s, 4),
                              "started_s": round(box["start_s"], 4), "ended_s": round(box.get("end_s", math.nan), 4)})

    def _update_phase(self, run: JobRun, plan: Plan, active: dict[str, tuple[Step, Any, dict]],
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
                self.ctx.events.set_state(run, phase)
