"""Keeping the cups under swaying teats: the arms follow the tracked motion of the udder (teat_track.py).

Why (measured, issue 5): the herd's udders sway a few mm (three sinusoids, 1–4 mm, periods 3–7 s,
up to ~10 mm/s) between the click ("teats known") and the cup capture ~4–12 s later, and a cup
is pulled on only if its opening rises through the tip's height within 5 mm of it and stays
within 5 mm for the next 20 mm of insertion (~0.4 s at the 50 mm/s rise). The first following
loop re-aimed the arms from the last look onwards only, in ONE thread that sent the linear move
and then up to four servo moves one after the other (three EPOS exchanges each) and read the
robot pose and the world every round: at a 10× clock an update took 0.2–0.5 s of clock time
(5–9 per rise), each prediction was 0.2–0.5 s old when its last servo got it, and the cups
crossed the tip height 2–7 mm off (`capture_miss_mm`, drivers/sim/cup_physics.py). It also
compared the raw watch with the clicked tips, so the click's own error (a few mm in depth) and
one frame's noise counted as "movement": a normal sway excursion tripped the 10 mm abort on
about one cow in twelve. `TeatTrack` (teat_track.py) now gives the motion relative to the clicks.

`ArmFollower` — from the end of the approach (the robot at the placement pose, past the legs
band) to the top of the rise, each drive re-aims its cup at the teat predicted for the instant
its command will have taken effect: the send latency (measured per device, in clock time) plus
the drive's own profile time for the correction. One thread per device so they do not queue
behind each other (each servo has its own EPOS link; the linear axes share one grbl): a servo
takes a new target while moving (EPOS profile position, new set-point at once), so its thread
re-aims every `FOLLOW_PERIOD_S` of clock time or as fast as its exchanges allow; grbl QUEUES
motion lines (a new G1 runs after the one in progress), so the linear thread sends a correction
only once the previous one has ended (its profile, then one status read saying Idle), aimed at
the end of the new move. A device starts once its positioning step has ended. The flange pose is
the plan's placement pose (the robot stands there, then rises vertically): no pose reads.
Every target is the plan's joint target moved by at most `limits.teat_movement_abort_mm` of
displacement (beyond that the job aborts anyway), passes the actuator correction with the
backlash rule of the first loop, the guard's joint limits and the legs band with the plan's
envelope (`TargetGuard.check_arms`), and the world is brought up to the instant of every send
(the simulated drives replace their profile, cups.py). Nothing here raises: a failing device
ends its own following; the abort checks run in the plan loop.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import actuator_targets_from_joints, arm_inverse
from drivers.clock import ClockEvent, ClockThread
from core.motion_profile import TrapezoidalProfile
from core.planning.durations import linear_move_duration_s
from core.planning.plan import LinearMove, Plan, ServoMove
from server.executor.context import ExecutorContext
from server.executor.conveyor import TrackInFrame
from server.executor.guard import TargetGuard
from server.executor.run_state import JobRun
from server.executor.teat_track import TeatTrack

log = logging.getLogger(__name__)

__all__ = ["ArmFollower", "ArmFollowing", "FOLLOW_PERIOD_S", "backlash_compensated"]

FOLLOW_PERIOD_S = 0.1      # clock seconds between re-aims of one drive (10 Hz; each command holds until the next)
FOLLOW_MIN_MM = 0.2        # smaller corrections are not sent
LINEAR_POLL_S = 0.005      # clock seconds between status reads while a linear correction ends
DEFAULT_LINK_S = 0.01      # clock seconds assumed for a send before one was measured
MIN_SLEEP_S = 0.0005      # clock seconds a drive loop sleeps at the least (a loop never spins on the clock)
# Simulation only: before a send during the rise the world is brought up to within this much clock
# time (the simulated drive replaces its profile; the path before the send must be sampled with the
# old one). 20 ms of a following servo is ≤ 0.2 mm of path; one update serves all five threads.
WORLD_MAX_AGE_S = 0.02


class ArmFollower:
    """The arms re-aimed at the tracked teats, one thread per drive (module docstring).

    ctx: the executor's shared collaborators (lab, actions, limits, waits, latch, cup observer);
    track: a TeatTrack (or the same seen in C, conveyor.py); tips_mm (4, 3): where the plan put the
    tips (the clicks); T_place (4, 4): the flange pose of the placement (the rise is vertical from
    it); x_plan / th_plan (4,): the plan's joint targets; ready(device) -> bool for "linear" and
    0..3: that drive's positioning step has ended; guard: the plan's TargetGuard.
    """

    def __init__(self, ctx: ExecutorContext, track: Any, tips_mm: NDArray, T_place: NDArray, x_plan: NDArray,
                 th_plan: NDArray, guard: Any, ready: Callable[[Any], bool], cancel: ClockEvent) -> None:
        self.track, self.guard, self.ready, self.cancel = track, guard, ready, cancel
        self.lab, self.actions, self.limits, self.clock = ctx.lab, ctx.actions, ctx.limits, ctx.clock
        self.waits, self.latch, self.observer = ctx.waits, ctx.latch, ctx.observer
        self.tips = np.asarray(tips_mm, float)
        self._clicked = self.tips.copy()
        self.T_place = np.asarray(T_place, float)
        self.phi = math.atan2(self.T_place[1, 0], self.T_place[0, 0])
        self.x_plan = np.asarray(x_plan, float).copy()
        self.th_plan = np.asarray(th_plan, float).copy()
        # the joint state sent last (the plan's targets until a correction goes out)
        self.x_sent = self.x_plan.copy()
        self.th_sent = self.th_plan.copy()
        self._state_lock = threading.Lock()
        self._stop = self.waits.event()
        self._threads: list[ClockThread] = []
        self.link_s: dict[Any, float] = {}
        self.updates: dict[Any, int] = {"linear": 0, 0: 0, 1: 0, 2: 0, 3: 0}
        self.refused = 0
        self.lead_s: list[float] = []   # how far ahead each command aimed (clock s)
        self._flank: dict[int, int] = {}
        self._base: dict[int, float] = {}
        self.started_s: float | None = None
        self.stopped_s: float | None = None
        # set when the rise starts: from then on the world is brought up to each send (cups can enter
        # teats); before it the cups are a clearance below the tips and the world's coarse path is enough
        self.precise = self.waits.event()

    # -- control -------------------------------------------------------------------------

    def start(self) -> list[ClockThread]:
        self.started_s = self.clock.now_s()
        self._cpu0 = (self.waits.cpu_s(), self.waits.perf_s())
        targets: list[tuple[str, Callable[..., None], tuple]] = [("follow-linear", self._linear_loop, ())]
        targets += [(f"follow-servo{i + 1}", self._servo_loop, (i,)) for i in range(len(self.lab.servos))]
        for name, fn, args in targets:
            self._threads.append(self.waits.start_thread(self._guarded, name=name, args=(fn, args)))
        return list(self._threads)

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if not thread.is_current():
                self.waits.join(thread, 2.0)

    def halt(self) -> None:
        """Tell the drive threads to end (each within one send) without waiting for them."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """stop() or halt() was called."""
        return self._stop.is_set()

    def summary(self) -> dict[str, Any]:
        span = (self.stopped_s or self.clock.now_s()) - (self.started_s or 0.0)
        return {"updates": {("linear" if k == "linear" else f"servo{k + 1}"): v for k, v in self.updates.items()},
                "span_s": round(span, 3),
                "link_ms": {("linear" if k == "linear" else f"servo{k + 1}"): round(1000.0 * v, 1)
                            for k, v in self.link_s.items()},
                "lead_ms_mean": round(1000.0 * float(np.mean(self.lead_s)), 1) if self.lead_s else None,
                "refused": self.refused,
                "cpu_fraction": round((self.waits.cpu_s() - self._cpu0[0]) / max(self.waits.perf_s() - self._cpu0[1], 1e-9),
                                      2)}

    def set_aim_offsets(self, offsets_xy_mm: NDArray) -> None:
        """Aim each cup this far (4, 2) (horizontal, robot frame, mm) from where the plan put its tip:
        the re-attach search (core/planning/reattach.py). Zeros: back to the clicks."""
        offsets = np.asarray(offsets_xy_mm, float).reshape(4, 2)
        tips = self._clicked.copy()
        tips[:, :2] += offsets
        self.tips = tips  # one assignment: the drive threads read either the old aims or the new

    def wait_aimed(self, arms: tuple[int, ...] | list[int], *, tolerance_mm: float = 1.0,
                   timeout_s: float = 1.0) -> bool:
        """Block until the last commands sent to `arms`' drives are within `tolerance_mm` (at the cup)
        of the aims for now, or `timeout_s` of clock time passed (False). The drives' own profile
        time is not waited for: the caller's next move is a rise from below the tips."""
        end = self.clock.now_s() + float(timeout_s)
        arms = tuple(int(n) for n in arms)
        while self._running():
            joints = self.joints_at(self.clock.now_s(), arms)
            if joints is not None:
                with self._state_lock:
                    x_sent, th_sent = self.x_sent.copy(), self.th_sent.copy()
                off = [abs(float(joints[0][n] - x_sent[n])) + abs(float(joints[1][n] - th_sent[n]))
                       * self.lab.effector.arms[n].h_mm for n in arms]
                if all(v <= tolerance_mm for v in off):
                    return True
            if self.clock.now_s() >= end:
                return False
            self._sleep_clock(0.01)
        return False

    def _running(self) -> bool:
        return not self._stop.is_set() and not self.cancel.is_set() and not self.latch.is_latched

    def _guarded(self, fn: Callable[..., None], args: tuple) -> None:
        try:
            fn(*args)
        except Exception as error:  # noqa: BLE001 - following is best effort; safety is checked elsewhere
            log.warning("arm following (%s) stopped: %s: %s", threading.current_thread().name,
                        type(error).__name__, error)

    def _sleep_clock(self, duration_s: float) -> None:
        self.waits.wait_event(self._stop, max(duration_s, MIN_SLEEP_S))

    # -- aiming --------------------------------------------------------------------------

    def joints_at(self, t_s: float, arms: tuple[int, ...] = (0, 1, 2, 3)) -> tuple[NDArray, NDArray] | None:
        """The joint targets (x_L (4,), θ (4,)) putting each cup of `arms` under its teat predicted at
        t_s (the other arms keep the plan's targets)."""
        shift = self.track.predict_mm(t_s)
        if shift is None:
            return None
        shift = np.array(shift[:2], float)
        limit = self.limits.teat_movement_abort_mm
        norm = float(np.hypot(*shift))
        if norm > limit:  # never further from the plan than the abort threshold (the job aborts there)
            shift *= limit / norm
        offsets = self.track.aim_offsets_mm() if hasattr(self.track, "aim_offsets_mm") else None
        aims = self.tips[:, :2] + shift - self.T_place[:2, 3]
        if offsets is not None:
            aims = aims + np.asarray(offsets, float)[:, :2]
        x_L, th = self.x_plan.copy(), self.th_plan.copy()
        for n in arms:
            sol = arm_inverse(self.lab.effector.arms[n], self.phi, aims[n])
            if not sol.reachable:
                return None
            x_L[n], th[n] = sol.x_L_mm, sol.theta_rad
        return x_L, th

    def _check_state(self, x_L: NDArray, th: NDArray) -> bool:
        try:
            self.guard.check_arms(self.T_place, x_L, th)
            return True
        except Exception:  # noqa: BLE001 - a refused correction is not sent (the last one stands)
            self.refused += 1
            return False

    def _note_link(self, device: Any, clock_s: float) -> None:
        """A command's time from its send to the drive's answer (clock s), smoothed: the aim's lead."""
        previous = self.link_s.get(device)
        self.link_s[device] = clock_s if previous is None else 0.7 * previous + 0.3 * clock_s

    # -- the servos ----------------------------------------------------------------------

    def _servo_loop(self, i: int) -> None:
        servo = self.lab.servos[i]
        arm = self.lab.effector.arms[i]
        speed, accel = self.limits.servo_speed_rad_s, self.limits.servo_acceleration_rad_s2
        while self._running():
            tick = self.clock.now_s()
            if not self.ready(i) or not self.track.ready:
                self._sleep_clock(FOLLOW_PERIOD_S)
                continue
            link = self.link_s.get(i, DEFAULT_LINK_S)
            lead = link
            joints = self.joints_at(tick + lead, (i,))
            if joints is not None:  # once more, for the drive's own profile time of this correction
                with self._state_lock:
                    current = float(self.th_sent[i])
                # ...and to the middle of the interval it stands for (the next re-aim comes a period later)
                lead = (link + TrapezoidalProfile(abs(float(joints[1][i]) - current), speed, accel).duration_s
                        + 0.5 * FOLLOW_PERIOD_S)
                joints = self.joints_at(tick + lead, (i,))
            if joints is None:
                self._sleep_clock(FOLLOW_PERIOD_S)
                continue
            x_L, th = joints
            with self._state_lock:
                moved_mm = abs(float(th[i]) - float(self.th_sent[i])) * arm.h_mm
                state_x = self.x_sent.copy()
                state_th = self.th_sent.copy()
            state_th[i] = th[i]
            if moved_mm > FOLLOW_MIN_MM and self._check_state(state_x, state_th):
                self._send_servo(i, servo, x_L, th)
                with self._state_lock:
                    self.th_sent[i] = th[i]
                self.updates[i] += 1
                self.lead_s.append(lead)
            self._sleep_clock(FOLLOW_PERIOD_S - (self.clock.now_s() - tick))

    def _send_servo(self, i: int, servo: Any, x_L: NDArray, th: NDArray) -> None:
        actions, lab = self.actions, self.lab
        linear_true, servo_true = actuator_targets_from_joints(lab.effector, x_L, th)
        d = actions.corrected(linear_true, servo_true)
        # backlash (Table 5.3): the correction's map holds on the approach flank; a following move
        # against the approach direction lands on the other flank, trailing by the backlash, so it
        # is commanded that much further
        target = backlash_compensated(actions.correction.servos[i], float(d.servo_rad[i]), i, self._base, self._flank)
        self.guard.check_servo(i, target, servo)
        servo.check_angle_rad(target)
        started = self.waits.now_s()
        # the world's path up to now: the simulated drive replaces its profile. Outside the gate: a
        # pad switch holds the observe lock while it waits for the gate, and this must not wait the
        # other way round
        if self.precise.is_set():
            self.observer.observe_if_older(WORLD_MAX_AGE_S)
        with actions.gate.send():
            servo.move_to_angle_rad(target)
        self._note_link(i, self.waits.now_s() - started)
        actions.servo_command_rad[i] = target

    # -- the linear axes -----------------------------------------------------------------

    def _linear_loop(self) -> None:
        linear = self.lab.linear
        speed, accel = self.limits.linear_speed_mm_s, self.limits.linear_acceleration_mm_s2
        feed = speed * 60.0
        busy_until = -math.inf
        while self._running():
            tick = self.clock.now_s()
            if not self.ready("linear") or not self.track.ready:
                self._sleep_clock(FOLLOW_PERIOD_S)
                continue
            if tick < busy_until:
                self._sleep_clock(busy_until - tick)
                continue
            if busy_until > -math.inf and linear.status().state != "Idle":
                self._sleep_clock(LINEAR_POLL_S)  # grbl queues lines: never stack a correction behind one
                continue
            link = self.link_s.get("linear", DEFAULT_LINK_S)
            joints = self.joints_at(tick + link)
            if joints is not None:
                with self._state_lock:
                    current = self.x_sent.copy()
                lead = link + linear_move_duration_s(current, joints[0], speed, accel)
                joints = self.joints_at(tick + lead)
            if joints is None:
                self._sleep_clock(FOLLOW_PERIOD_S)
                continue
            x_L, th = joints
            with self._state_lock:
                moved = float(np.max(np.abs(x_L - self.x_sent)))
                state_th = self.th_sent.copy()
                current = self.x_sent.copy()
            if moved <= FOLLOW_MIN_MM or not self._check_state(x_L, state_th):
                self._sleep_clock(FOLLOW_PERIOD_S)
                continue
            linear_true, servo_true = actuator_targets_from_joints(self.lab.effector, x_L, th)
            d = self.actions.corrected(linear_true, servo_true)
            self.guard.check_linear(d.linear_mm, linear)
            checked = linear.check_targets(d.linear_mm)
            started = self.waits.now_s()
            if self.precise.is_set():
                self.observer.observe_if_older(WORLD_MAX_AGE_S)  # outside the gate (see _send_servo)
            with self.actions.gate.send():
                linear.move_to_mm(checked, feed_mm_min=feed)
            self._note_link("linear", self.waits.now_s() - started)
            busy_until = self.clock.now_s() + linear_move_duration_s(current, x_L, speed, accel)
            with self._state_lock:
                self.x_sent = x_L.copy()
            self.updates["linear"] += 1
            self.lead_s.append(lead)


def backlash_compensated(corr: Any, base_rad: float, axis: int, bases: dict[int, float], flanks: dict[int, int]) -> float:
    """The servo command for the corrected angle `base_rad` of `axis`, given the gear flank in contact.

    The correction's map holds on the approach flank; a following move against the approach
    direction lands on the other flank, trailing by the backlash (Table 5.3), so it is commanded
    that much further. `bases` (last uncompensated command) and `flanks` are updated in place.
    """
    previous = bases.get(axis)
    if previous is not None and corr.approach_direction * (base_rad - previous) < 0:
        flanks[axis] = -corr.approach_direction
    elif previous is not None and corr.approach_direction * (base_rad - previous) > 0:
        flanks[axis] = corr.approach_direction
    bases[axis] = base_rad
    if flanks.get(axis, corr.approach_direction) != corr.approach_direction:
        return base_rad - corr.approach_direction * corr.backlash_rad
    return base_rad


class ArmFollowing:
    """When the arms follow, for a running plan: from the end of the approach to the end of the rise.

    `start_if_due(run, plan, guard, ended)` is called by the plan loop every tick with the steps
    ended so far (name → clock end); `stop(run)` at the job's end (and by the loop, without waiting,
    once the rise has ended). What the follower did goes to `job.planned["arm_follow"]`.
    """

    def __init__(self, ctx: ExecutorContext) -> None:
        self.ctx = ctx

    @staticmethod
    def applies(run: JobRun, plan: Plan) -> bool:
        """The arms follow the tracked teats on a static stall, and in the platform's frame C when the
        controller tracks it (conveyor.py): a teat watch, the clicks, and a plan with an approach and a rise."""
        return (run.track is not None and (run.predict is None or run.conveyor is not None) and run.teats is not None
                and any(s.name == "rise" for s in plan.steps) and any(s.name == "approach" for s in plan.steps))

    def start_if_due(self, run: JobRun, plan: Plan, guard: TargetGuard, ended: dict[str, float]) -> None:
        if run.follower is None and "approach" in ended and "rise" not in ended and self.applies(run, plan):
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
            assert run.teats is not None and placement is not None and run.track is not None
            track: TeatTrack | TrackInFrame = run.track
            tips = run.teats
            if run.conveyor is not None:  # the plan aims in C: the clicks carried to TRACK ON, motion turned
                track, tips = TrackInFrame(run.track, run.conveyor), np.asarray(plan.info["tips_C_mm"], float)
            run.follower = ArmFollower(self.ctx, track, tips, np.asarray(rise.T_robot_flange, float),  # type: ignore[attr-defined]
                                       placement.x_L_mm, placement.theta_rad, guard, ready, run.cancel)
            run.threads += run.follower.start()
        elif run.follower is not None and "rise" in ended and not run.follower.stopping:
            self.stop(run, join=False)

    def stop(self, run: JobRun, *, join: bool = True) -> None:
        follower = run.follower
        if follower is None:
            return
        stopping = not follower.stopping
        if join:
            follower.stop()
        else:
            follower.halt()  # the threads end within one send; joined at the job's end
        if stopping or follower.stopped_s is None:
            follower.stopped_s = self.ctx.waits.now_s()
        summary = follower.summary()
        run.job.planned["arm_follow"] = summary
        run.job.planned["arm_follow_updates"] = int(sum(summary["updates"].values()))
