"""Each kind of plan action done on the lab's drivers, blocking, with a deadline and a cancel flag.

Joint values of the plan (eq. 2.1: x_L from each arm's home, θ the effector's joint angle) are
converted to drive targets (`core.effector.actuator_targets_from_joints`: the drives count from
their home sensors) and every target passes the `TargetGuard` right before it is sent.

Drive targets then pass the actuator correction (`core.actuator_correction`, thesis §5.1, the maps
in config/calibration/actuators.toml; identity when the rig is uncalibrated): the linear axes get
their offset/scale, each servo its Fourier map, and a servo whose move would not end travelling
the calibration's approach direction first visits an approach angle, then its command (so the
gear flank the calibration used is in contact and Table 5.3's backlash does not show). Folding to
home (the home sensors define the folded pose) is sent uncorrected and skips the approach (backlash does not matter for the fold, and the approach could leave the
folded envelope by a fraction of a mm between the legs).

Every send goes through the `SendGate`: a latched E-stop closes it (nothing is sent after an
E-stop until reset), and the E-stop path uses its `epoch` to notice a send that was already
on the wire while the stops went out (it then sends the stops again).

Waiting is done here, not with the drivers' blocking waits, so that a cancel (abort, E-stop)
ends every wait within one tick — a feed-held linear axis never reaches "Idle", and the drivers'
own waits would sit out their timeouts.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np

from core.actuator_correction import ActuatorCorrection, corrected_drive_targets
from core.effector import actuator_targets_from_joints
from drivers.errors import DeviceFaultError, DeviceTimeoutError
from drivers.servo import ServoState
from drivers.clock import Clock, ClockBarrier, ClockEvent
from server.executor.errors import EstopLatchedError
from server.executor.guard import TargetGuard
from server.executor.latch import EstopLatch
from server.executor.waits import Waits

TICK_S = 0.002       # clock seconds between polls near a move's planned end (and of the robot's event flag)
SLOW_TICK_S = 0.01   # clock seconds between polls of a serial device earlier in the move (faults are still seen)


class Cancelled(Exception):
    """The job's cancel flag was set while the action waited (abort or E-stop)."""


class StepTimeout(DeviceTimeoutError):
    """A step did not finish within its deadline."""


class SendGate:
    """Closed while the E-stop latch is latched; counts sends so the E-stop path can tell if one slipped through.

    Sends to different devices run at the same time (each device has its own link and driver
    lock; the arm-following threads, server/executor/following.py, send to five drives at once):
    `send()` checks the latch and registers the send in one step, `held()` (the E-stop path)
    waits until no send is in flight — so a send that passed the latch check before the E-stop
    latched has ended, and bumped `epoch`, before `held()` returns. The latch is the executor's
    (server/executor/latch.py), not a copy: latching it closes the gate at once.
    """

    def __init__(self, latch: EstopLatch, clock: Clock) -> None:
        self.latch = latch
        # the clock's lock and condition: a send holds it across a device exchange (a clock wait)
        self._lock = clock.lock()
        self._idle = clock.condition(self._lock)
        self._in_flight = 0
        self.epoch = 0

    @contextmanager
    def send(self) -> Iterator[None]:
        with self._lock:
            source = self.latch.source
            if source is not None:
                raise EstopLatchedError(source)
            self._in_flight += 1
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= 1
                self.epoch += 1
                if self._in_flight == 0:
                    self._idle.notify_all()

    @contextmanager
    def held(self) -> Iterator[None]:
        with self._lock:
            while self._in_flight:
                self._idle.wait(0.5)
            yield


class DeviceActions:
    """The lab's drivers, driven by plan targets. One instance per executor; thread-safe per device."""

    def __init__(self, lab: Any, limits: Any, gate: SendGate, *, observe: Callable[[], Any] | None = None,
                 io_lock: Any = None, tick_s: float = TICK_S, slow_tick_s: float = SLOW_TICK_S,
                 correction: ActuatorCorrection | None = None, waits: Waits | None = None) -> None:
        self.lab, self.limits, self.gate = lab, limits, gate
        self.waits = waits if waits is not None else Waits(lab.clock)
        if correction is None:
            from server.calibration.actuator_calibration import load_actuator_correction  # noqa: PLC0415

            correction = load_actuator_correction(missing_ok=True)
        self.correction = correction
        # the last drive command per servo (None: unknown, then the drive's reported angle stands
        # in for it — 0 right after homing)
        self.servo_command_rad: list[float | None] = [None] * len(lab.servos)
        # held around each output switch and by every cup observation: the simulated world reads the
        # pads' current state for all the path samples of one update, so a pad must not switch while
        # an update is sampling (a sample computed before the switch would be applied after it)
        self.io_lock = io_lock if io_lock is not None else self.waits.rlock()
        self.observe = observe or (lambda: None)
        self.tick_s = float(tick_s)
        self.slow_tick_s = float(slow_tick_s)
        self.clock = lab.clock

    def _poll_pause(self, expected_end_s: float | None) -> None:
        """Sleep one poll interval: slow until 0.1 s (clock) before the planned end, then fast."""
        if expected_end_s is not None and self.clock.now_s() < expected_end_s - 0.1:
            self.waits.sleep_s(self.slow_tick_s)
        else:
            self.waits.sleep_s(self.tick_s)

    # -- deadlines -----------------------------------------------------------------------

    def deadline(self, duration_s: float, *, margin_s: float = 3.0) -> float:
        """Wall-clock deadline for a step planned to take `duration_s` clock seconds: twice that plus 2 s
        of clock time, plus `margin_wall_s` of wall time for the links (and a loaded simulation host)."""
        return self.waits.step_deadline(duration_s, margin_s=margin_s)

    def _check(self, cancel: ClockEvent, deadline: float, what: str) -> None:
        if cancel.is_set():
            raise Cancelled(what)
        if self.waits.past(deadline):
            raise StepTimeout("executor", f"{what} did not finish in time (step timeout)")

    def sleep(self, duration_s: float, cancel: ClockEvent) -> None:
        """Sleep `duration_s` of clock time, waking for a cancel."""
        self.waits.sleep_cancellable(duration_s, cancel.is_set, lambda: Cancelled("wait"), tick_s=self.tick_s)

    # -- the robot ----------------------------------------------------------------------

    def robot_move(self, T_robot_flange: np.ndarray, speed_mm_s: float, guard: TargetGuard, cancel: ClockEvent,
                   deadline: float, *, on_start: Callable[[], None] | None = None) -> None:
        robot = self.lab.robot
        guard.check_robot(T_robot_flange)
        robot.check_pose(T_robot_flange)  # the driver's own check, still before anything is sent
        with self.gate.send():
            self.observe()
            move_id = robot.move_linear(T_robot_flange, speed=float(speed_mm_s))
        if on_start is not None:
            on_start()
        what = f"robot move {move_id} to {np.round(T_robot_flange[:3, 3], 1).tolist()}"
        # Woken the moment the driver's reader sees EVT DONE/ERR; every slow tick meanwhile, a look at
        # the cancel and the deadline (an abort's stop goes to the devices at once, not through here).
        while not robot.wait_idle(self.slow_tick_s):
            self._check(cancel, deadline, what)
        robot.wait_done(move_id, 1.0)  # returns, or RobotMoveError with the controller's code
        self.observe()

    # -- the linear axes ----------------------------------------------------------------

    def linear_move(self, x_L_mm: Sequence[float], guard: TargetGuard, cancel: ClockEvent, deadline: float,
                    *, duration_s: float | None = None, on_start: Callable[[], None] | None = None) -> None:
        linear = self.lab.linear
        theta_any = np.array([arm.theta_home_rad for arm in self.lab.effector.arms])
        x_L = np.asarray(x_L_mm, float)
        true_mm, servo_any = actuator_targets_from_joints(self.lab.effector, x_L, theta_any)
        x_home = np.array([arm.linear_home_mm for arm in self.lab.effector.arms])
        # home is the home sensor (the folded envelope): folding goes there uncorrected
        folding = bool(np.all(np.abs(x_L - x_home) < 1e-9))
        drive_mm = true_mm if folding else self.corrected(true_mm, servo_any).linear_mm
        guard.check_linear(drive_mm, linear)
        feed = self.limits.linear_speed_mm_s * 60.0
        checked = linear.check_targets(drive_mm)
        linear.check_feed(feed)
        with self.gate.send():
            self.observe()
            linear.move_to_mm(checked, feed_mm_min=feed)
        if on_start is not None:
            on_start()
        end = None if duration_s is None else self.clock.now_s() + duration_s
        self.wait_linear_idle(cancel, deadline, "linear move", expected_end_s=end)
        self.observe()

    def wait_linear_idle(self, cancel: ClockEvent, deadline: float, what: str, *,
                         expected_end_s: float | None = None) -> None:
        linear = self.lab.linear
        while True:
            status = linear.status()
            if status.state == "Idle":
                return
            if status.state == "Alarm":
                raise DeviceFaultError(linear.name, f"{what}: the controller went into alarm {status.alarm_code}"
                                       f"{_alarm_text(status.alarm_code)}; soft_reset() and unlock() (or home) "
                                       "before moving again")
            self._check(cancel, deadline, what)
            self._poll_pause(expected_end_s)

    # -- the servos ---------------------------------------------------------------------

    def servo_move(self, theta_rad: Sequence[float], axes: Sequence[int], guard: TargetGuard, cancel: ClockEvent,
                   deadline: float, *, duration_s: float | None = None,
                   on_start: Callable[[], None] | None = None, approach_servo: bool = True) -> None:
        """Move the servos in `axes` to the joint angles `theta_rad` (corrected; with the approach
        unless `approach_servo` is False or the move folds to home); `on_start()` once every axis
        has accepted its (first) target."""
        x_any = np.array([arm.linear_home_mm for arm in self.lab.effector.arms])
        theta = np.asarray(theta_rad, float)
        linear_any, true_rad = actuator_targets_from_joints(self.lab.effector, x_any, theta)
        d = self.corrected(linear_any, true_rad)
        th_home = np.array([arm.theta_home_rad for arm in self.lab.effector.arms])
        # folding to the home sensors: uncorrected and without the approach (backlash does not matter
        # for the fold, and the approach could leave the folded envelope between the legs)
        folding = bool(np.all(np.abs(theta[list(axes)] - th_home[list(axes)]) < 1e-9))
        drive_rad = true_rad if folding else d.servo_rad
        approach = {i: float(d.approach_servo_rad[i]) for i in axes
                    if approach_servo and not folding and bool(d.needs_approach[i])}
        servos = self.lab.servos
        for i in axes:  # every axis checked before the first byte goes to any of them
            for value in (float(drive_rad[i]),) + ((approach[i],) if i in approach else ()):
                guard.check_servo(i, value, servos[i])
                servos[i].check_angle_rad(value)
        end = None if duration_s is None else self.clock.now_s() + duration_s
        started = self.waits.barrier(len(axes), action=on_start) if on_start is not None else None
        if len(axes) == 1:
            self._servo_axis(axes[0], float(drive_rad[axes[0]]), cancel, deadline, end, started,
                             approach.get(axes[0]))
        else:
            # each servo has its own EPOS and serial line: command and watch them in parallel
            errors: list[BaseException] = []

            def run(i: int) -> None:
                try:
                    self._servo_axis(i, float(drive_rad[i]), cancel, deadline, end, started, approach.get(i))
                except BaseException as error:  # noqa: BLE001 - re-raised below
                    errors.append(error)

            threads = [self.waits.start_thread(run, name=f"servo{i + 1}-move", args=(i,)) for i in axes]
            for thread in threads:
                self.waits.join(thread, None)
            if errors and started is not None:
                started.abort()
            if errors:
                real = [e for e in errors if not isinstance(e, Cancelled)]
                raise (real or errors)[0]
        self.observe()

    def _servo_axis(self, i: int, drive_rad: float, cancel: ClockEvent, deadline: float,
                    expected_end_s: float | None, started: ClockBarrier | None = None,
                    approach_rad: float | None = None) -> None:
        servo = self.lab.servos[i]
        try:
            if approach_rad is not None:  # the approach angle first, waited for, then the command
                self.servo_command_rad[i] = None  # unknown until the approach is sent
                with self.gate.send():
                    self.observe()
                    servo.move_to_angle_rad(approach_rad)
                self.servo_command_rad[i] = approach_rad
                self._wait_servo(i, cancel, deadline, expected_end_s)
            with self.gate.send():
                self.observe()
                servo.move_to_angle_rad(drive_rad)
            self.servo_command_rad[i] = drive_rad
        except BaseException:
            if started is not None:
                started.abort()  # the other axes must not wait for this one
            raise
        if started is not None:
            self.waits.wait_barrier_until(started, deadline)
        self._wait_servo(i, cancel, deadline, expected_end_s)

    def _wait_servo(self, i: int, cancel: ClockEvent, deadline: float, expected_end_s: float | None) -> None:
        servo = self.lab.servos[i]
        while True:
            reached, state = _servo_status(servo)
            if state in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
                code = servo.drive_fault_code()
                raise DeviceFaultError(servo.name, f"servo {i + 1} faulted during its move (code 0x{code:04X}"
                                       f"{_fault_text(servo, code)}); fault_reset() and home() it")
            if state is not ServoState.OPERATION_ENABLED:
                raise DeviceFaultError(servo.name, f"servo {i + 1} left operation enabled during its move "
                                       f"(now '{state.value}')")
            if reached:
                return
            self._check(cancel, deadline, f"servo {i + 1} move")
            self._poll_pause(expected_end_s)

    # -- the correction ----------------------------------------------------------------

    def corrected(self, linear_mm: np.ndarray, servo_rad: np.ndarray) -> Any:
        """`corrected_drive_targets` for TRUE drive positions, within the drives' limits, from the last commands."""
        linear, servos = self.lab.linear, self.lab.servos
        # an unknown last command (never sent by us, or a send that failed): the drive's own position
        current = [float(servos[i].angle_rad()) if c is None else c for i, c in enumerate(self.servo_command_rad)]
        return corrected_drive_targets(
            self.correction, linear_mm, servo_rad, current_servo_rad=np.array(current, float),
            linear_range_mm=np.array([[linear.travel_min_mm, linear.travel_max_mm]] * 4, float),
            servo_range_rad=np.array([[s.min_angle_rad, s.max_angle_rad] for s in servos], float))

    def note_servos_homed(self) -> None:
        """After homing every servo: their commands are 0 (the approach rule needs the last command)."""
        self.servo_command_rad = [0.0] * len(self.lab.servos)

    # -- the I/O board ------------------------------------------------------------------

    def set_outputs(self, outputs: Mapping[str, bool]) -> None:
        self.observe()  # the world's path up to the switching instant
        for name, value in outputs.items():
            with self.io_lock, self.gate.send():
                self.lab.io.set_output(name, bool(value))
        self.observe()


def _alarm_text(code: int | None) -> str:
    """" (<what the grbl alarm means>: <what to check>)" for a known alarm code, "" otherwise."""
    if code is None:
        return ""
    from drivers.grbl import protocol as grbl  # noqa: PLC0415 - the alarm table of the grbl controllers

    text, check = grbl.describe_alarm(int(code))
    return f" ({text}: {check})"


def _fault_text(servo: Any, code: int) -> str:
    """": <what the code means>" for an EPOS drive (its fault table), "" for another kind."""
    if getattr(servo, "read_object", None) is None:
        return ""
    from drivers.epos import objects as od  # noqa: PLC0415 - only for EPOS drives

    return f": {od.fault_message(code)}"


def _servo_status(servo: Any) -> tuple[bool, ServoState]:
    """(target reached, state) — from ONE statusword read on an EPOS (each exchange costs the link time)."""
    read = getattr(servo, "read_object", None)
    if read is not None:
        from drivers.epos import objects as od  # noqa: PLC0415 - only for EPOS drives

        word = read(*od.STATUSWORD)
        return bool(word & od.SW_TARGET_REACHED), od.state_from_statusword(word)
    return servo.is_target_reached(), servo.state


__all__ = ["DeviceActions", "SendGate", "Cancelled", "StepTimeout", "TICK_S"]
