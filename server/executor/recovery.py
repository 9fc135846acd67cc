"""After an abort or a fault: stop everything, make the devices commandable, and retract.

- `stop_and_retract`: the stop goes to every device at once (`StopAll`), the job's step threads
  end (their cancel flag), the devices are brought back (`recover_devices`: robot reset, linear
  soft reset/unlock, servo fault reset/enable — nothing moves); then the retract. If the devices
  do not come back, or the retract fails, the executor latches (source "fault: ...") and nothing
  moves until `reset()`.
- `retract`: down first (by the stroke), fold the arms home (`fold_home`, the one fold used by
  every retract), then out — through the plan's entry point if the effector is under the cow, back
  along the aisle to neutral's distance first if it is ahead of neutral beside her (the cup stand)
  — to neutral. Tracking the platform (poses in C, `run.tracking`): the two folds run at once (the
  platform carries the arm ≈ 0.1 m for every second spent under the cow), the arm may leave as
  soon as the servos are home when the band allows it with the linear axes anywhere on their
  way home, out to the entry behind her legs, then TRACK OFF — from there her legs pass it
  sideways, never backwards — and straight back to the neutral distance and to neutral in the
  robot frame.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.planning.conveyor import workspace_in_C
from core.planning.envelope import envelope_violations
from core.planning.mothership import neutral_pose
from drivers.errors import DeviceError
from drivers.servo import ServoState
from server.executor.actions import Cancelled
from server.executor.context import ExecutorContext
from server.executor.errors import TargetRefusedError
from server.executor.guard import TargetGuard
from server.executor.run_state import Estopped, Failed, JobRun

__all__ = ["Recovery"]

SERVO_FOLD_S = 2.0     # clock seconds planned for the servos' fold home (the step deadline's base)
LINEAR_FOLD_S = 4.0    # ...and for the linear axes'
AHEAD_OF_NEUTRAL_MM = 1.0   # a flange this far past neutral's distance (x), not under the cow, backs out first


class Recovery:
    """end_tracking(run): TRACK OFF (conveyor.py), once the retract has the arm behind the cow."""

    def __init__(self, ctx: ExecutorContext, end_tracking: Callable[[JobRun], None]) -> None:
        self.ctx = ctx
        self.end_tracking = end_tracking

    # -- stopping --------------------------------------------------------------------------

    def settle_threads(self, run: JobRun, timeout_s: float = 2.0) -> None:
        """Cancel the job's step and follower threads and wait (wall seconds, in all) for them to end."""
        waits = self.ctx.waits
        run.cancel.set()
        deadline = waits.deadline(timeout_s)
        for thread in list(run.threads):
            waits.join(thread, waits.left(deadline))

    def stop_and_retract(self, run: JobRun, reason: str, *, fault: bool = False) -> bool:
        """Stop everything at once, make the devices commandable, retract; False if it could not."""
        ctx = self.ctx
        report = ctx.stop_all(f"{'fault' if fault else 'abort'}: {reason}"[:200])
        run.job.stop = report.as_dict()
        self.settle_threads(run)
        if ctx.latch.is_latched:
            return False
        try:
            self.recover_devices()
        except (DeviceError, TimeoutError) as error:
            self.latch_after_failure(run, f"recovery failed: {error}")
            return False
        try:
            self.retract(run)
            self.end_tracking(run)  # on a rotary platform the retract ran in C, behind the cow now
            return True
        except Estopped:
            return False
        except (DeviceError, TimeoutError, TargetRefusedError, Cancelled, Failed) as error:
            ctx.stop_all(f"retract failed: {error}"[:200])
            self.latch_after_failure(run, f"retract failed: {error}")
            return False

    def latch_after_failure(self, run: JobRun, why: str) -> None:
        self.ctx.latch.latch(f"fault: {why}"[:300])
        self.ctx.events.emit("fault", run, reason=why)

    def recover_devices(self, timeout_s: float = 5.0) -> None:
        """After stops/faults: robot idle and reset, linear axes Idle, servos enabled. Nothing moves."""
        lab, waits = self.ctx.lab, self.ctx.waits
        deadline = waits.deadline(timeout_s)
        # woken the moment the move's end is heard (one wait, not a 2 ms poll: a move whose end was lost on
        # a dead link stays "moving" until the STATUS below settles it)
        lab.robot.wait_idle(waits.left(deadline))
        refresh = getattr(lab.robot, "refresh_status", None)
        robot_state = refresh() if refresh is not None else None
        if robot_state in (None, "FAULT", "ESTOP"):
            lab.robot.reset()
        if refresh is not None and refresh() not in ("IDLE",):
            raise TimeoutError(f"the robot controller stays {refresh()} after reset")
        # linear: wait for a feed hold to come to rest, then reset (grbl keeps the position) and unlock
        while waits.before(deadline):
            status = lab.linear.status()
            if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0):
                break
            waits.sleep_s(0.003)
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

    # -- retracting ------------------------------------------------------------------------

    def retract(self, run: JobRun) -> None:
        """Down, fold home, out to neutral (module docstring)."""
        ctx = self.ctx
        lab, limits, actions, waits = ctx.lab, ctx.limits, ctx.actions, ctx.waits
        ctx.events.set_state(run, "retracting")
        cancel = waits.event()
        workspace = lab.robot.workspace
        tracking = run.tracking
        if tracking:  # y is checked on the robot-frame pose by the controller (it faults outside its box)
            workspace = workspace_in_C(workspace)
        guard = TargetGuard(workspace, lab.effector)
        fast = limits.robot_fast_speed_mm_s

        def move_to(pose: NDArray[np.float64], guard: TargetGuard = guard) -> None:
            ctx.raise_if_latched()
            length = float(np.linalg.norm(pose[:3, 3] - lab.robot.pose()[:3, 3]))
            actions.robot_move(pose, fast, guard, cancel, waits.step_deadline(length / fast + 2.0))

        ctx.raise_if_latched()
        T = np.asarray(lab.robot.pose(), float)
        down = T.copy()
        down[2, 3] = max(T[2, 3] - limits.stroke_mm, lab.robot.workspace.z_min_mm)
        actions.robot_move(down, fast, guard, cancel, waits.step_deadline(limits.stroke_mm / fast + 1.0))
        ctx.raise_if_latched()
        state = ctx.device_state()
        x_home, th_home = self.home_joints()
        fold_linear = bool(np.any(np.abs(state.x_L_mm - x_home) > 0.01))
        entry = run.application.info.get("entry_pose") if (run.under_cow and run.application is not None) else None
        out = None
        if entry is not None:
            out = np.array(entry, float)
            out[2, 3] = down[2, 3]
        def leave_now() -> None:
            move_to(out)  # type: ignore[arg-type]

        leave: Callable[[], None] | None = None
        if tracking and fold_linear:
            # the arm leaves as soon as the servos are home if the band allows it with the linear axes
            # anywhere between where they are and home
            envelope = run.application.envelope if run.application is not None else None
            if (out is not None and envelope is not None and not envelope.moving
                    and self._out_is_clear(envelope, down, out, state.x_L_mm, x_home, th_home)):
                leave = leave_now
        left_early = self.fold_home(state.x_L_mm, guard, cancel, together=tracking, while_linear=leave)
        ctx.raise_if_latched()
        neutral = neutral_pose(limits)
        if tracking:
            if out is not None and not left_early:
                move_to(out)
            self.end_tracking(run)
            ctx.raise_if_latched()
            back = np.asarray(lab.robot.pose(), float).copy()   # the robot frame from TRACK OFF on
            back[0, 3] = min(float(neutral[0, 3]), float(back[0, 3]))
            # the platform may have carried it to the box's edge (the driver's box is inside the
            # controller's): straight back, into the box
            ws = lab.robot.workspace
            back[1, 3] = min(max(float(back[1, 3]), ws.y_min_mm), ws.y_max_mm)
            robot_guard = TargetGuard(lab.robot.workspace, lab.effector)
            for pose in (back, neutral):
                move_to(pose, robot_guard)
        else:
            route = [out, neutral] if out is not None else [neutral]
            here = np.asarray(lab.robot.pose(), float)
            if out is None and float(here[0, 3]) > float(neutral[0, 3]) + AHEAD_OF_NEUTRAL_MM:
                # Ahead of neutral and not under her (beside the cow at the cup stand, in the retrieval):
                # back along the aisle to neutral's distance first, then sideways to neutral — the
                # retrieval's route reversed (core/planning/retrieval.py). A straight line from the
                # stand to neutral sweeps the effector through her hind leg.
                aisle = here.copy()
                aisle[0, 3] = float(neutral[0, 3])
                aisle[2, 3] = float(down[2, 3])
                route = [aisle, neutral]
            for pose in route:
                move_to(pose)
        ctx.observer.observe()

    def home_joints(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(x_L (4,), θ (4,)) of the folded arms: each at its home sensors."""
        arms = self.ctx.lab.effector.arms
        return (np.array([arm.linear_home_mm for arm in arms]), np.array([arm.theta_home_rad for arm in arms]))

    def fold_home(self, x_now_mm: Any, guard: TargetGuard, cancel: threading.Event, *, together: bool = False,
                  while_linear: Callable[[], None] | None = None) -> bool:
        """The arms to their home sensors (the folded envelope): the servos, then — if any linear axis is
        away from home (> 0.01 mm at `x_now_mm`) — the linear axes, with the E-stop latch checked between.
        `together` (tracking the platform: every second counts): both at once instead (each its own
        link; the SendGate lets them overlap), and `while_linear()` (the robot leaving) runs once the
        servos are home while the linear axes may still fold. Returns True if `while_linear` ran."""
        ctx = self.ctx
        actions, waits = ctx.actions, ctx.waits
        x_home, th_home = self.home_joints()
        fold_linear = bool(np.any(np.abs(np.asarray(x_now_mm, float) - x_home) > 0.01))
        if not (together and fold_linear):
            actions.servo_move(th_home, (0, 1, 2, 3), guard, cancel, waits.step_deadline(SERVO_FOLD_S))
            ctx.raise_if_latched()
            if fold_linear:
                actions.linear_move(x_home, guard, cancel, waits.step_deadline(LINEAR_FOLD_S))
            return False
        errors: list[BaseException] = []

        def linear() -> None:
            try:
                actions.linear_move(x_home, guard, cancel, waits.step_deadline(LINEAR_FOLD_S))
            except BaseException as error:  # noqa: BLE001 - re-raised in the retract's thread
                errors.append(error)

        thread = waits.start_thread(linear, name="retract-linear")
        ran = False
        try:
            actions.servo_move(th_home, (0, 1, 2, 3), guard, cancel, waits.step_deadline(SERVO_FOLD_S))
            if while_linear is not None and not errors:
                while_linear()
                ran = True
        finally:
            waits.join(thread, 5.0)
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
            bad, _ = envelope_violations(envelope, self.ctx.lab.effector, T, np.broadcast_to(x_L, (steps, 4)),
                                         np.broadcast_to(th_home, (steps, 4)))
            if bad.any():
                return False
        return True
