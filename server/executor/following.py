"""Keeping the cups under swaying teats: the tracked motion of the udder and the arms that follow it.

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
about one cow in twelve.

`TeatTrack` — the tracker's view of the motion since the teats became known. One thread reads
the watch every `WATCH_PERIOD_S` of clock time (a 20 Hz camera tracker); each sample is the tips
`watch.latency_s` ago. The motion is RELATIVE: at the click instant the watch and the clicks
disagree by a fixed offset (the click's pixel error; on hardware also the calibration, which a
camera tracker shares with the clicks), `reference` fits it from the first `REFERENCE_S` of
samples, and every later sample is the displacement from there. So the aim is "clicked tips +
tracked displacement": the watch's knowledge of the true tips (it is world truth + noise in
simulation) never corrects the click, as a real tracker could not either.
- `movement_mm()`: per teat, the displacement averaged over the last `MOVEMENT_SAMPLES` reads
  (the executor's teat-movement abort, thesis §2.2.1: one noisy frame is not a movement);
- `predict_mm(t)`: the udder's displacement predicted at clock time t — the udder sways as one
  body, so the four teats' mean displacement (half the noise of one) is fitted with a constant
  velocity over the last `FIT_S` (offline, against the herd's sway with 80 ms latency and
  0.25 mm noise: 0.45 mm mean / 1.1 mm p99 error 0.1 s ahead, 0.65 / 1.6 mm 0.2 s ahead; a
  constant-acceleration fit needs a 1 s window to do as well, and a longer one lags).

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
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.effector import actuator_targets_from_joints, arm_inverse
from core.motion_profile import TrapezoidalProfile
from core.planning.durations import linear_move_duration_s

log = logging.getLogger(__name__)

WATCH_PERIOD_S = 0.05      # clock seconds between watch reads (a 20 Hz tracker)
REFERENCE_S = 0.4          # clock seconds either side of the click: the udder's offset there (local fit)
SHAPE_S = 1.0              # clock seconds after the click over which each teat's offset from the udder is averaged
HISTORY_S = 2.0            # clock seconds of samples kept
FIT_S = 0.35               # constant-velocity fit window (≈ 7 samples)
MOVEMENT_SAMPLES = 3       # reads averaged for the movement abort (0.15 s: a 0.3 s step still shows)
FOLLOW_PERIOD_S = 0.1      # clock seconds between re-aims of one drive (10 Hz; each command holds until the next)
FOLLOW_MIN_MM = 0.2        # smaller corrections are not sent
LINEAR_POLL_S = 0.005      # clock seconds between status reads while a linear correction ends
DEFAULT_LINK_S = 0.01      # clock seconds assumed for a send before one was measured
# Simulation only: before a send during the rise the world is brought up to within this much clock
# time (the simulated drive replaces its profile; the path before the send must be sampled with the
# old one). 20 ms of a following servo is ≤ 0.2 mm of path; one update serves all five threads.
WORLD_MAX_AGE_S = 0.02


class TeatTrack:
    """The watch's samples, relative to the clicked tips once the teats are known (module docstring).

    watch() -> (4, 3) | None (robot frame, mm; `watch.latency_s` old). `start()` runs the reader
    thread (from the job's start: samples around the click instant pin down the offset there)
    until `stop()`; `set_reference(known_s, expected)` when the teats are known: `known_s` is the
    clock time of the images the clicks came from, `expected(t) -> (4, 3)` where the plan puts the
    tips at clock time t (the clicks; on a rotary platform their prediction).
    """

    def __init__(self, watch: Callable[[], Any], clock: Any) -> None:
        self.watch, self.clock = watch, clock
        self.latency_s = float(getattr(watch, "latency_s", 0.0))
        self.known_s: float | None = None
        self.expected: Callable[[float], NDArray | None] | None = None
        self._lock = threading.Lock()
        self._samples: list[tuple[float, NDArray[np.float64]]] = []    # (sample time, watch (4, 3))
        self._bias: NDArray[np.float64] | None = None                  # (4, 3) watch − expected at known_s
        self._model: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None  # (mean, velocity, t_mean)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.failed: BaseException | None = None
        self.reads = 0

    # -- the reader ----------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._read_loop, name="teat-track", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)

    def set_reference(self, known_s: float, expected: Callable[[float], NDArray | None]) -> None:
        with self._lock:
            self.known_s, self.expected = float(known_s), expected
            self._bias = self._model = None
            self._update()

    def clear_reference(self) -> None:
        with self._lock:
            self.known_s = self.expected = None
            self._bias = self._model = None

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            tick = self.clock.now_s()
            try:
                self.read_once()
            except Exception as error:  # noqa: BLE001 - the executor aborts on it (a blind tracker)
                self.failed = error
                return
            wait = WATCH_PERIOD_S - (self.clock.now_s() - tick)
            self._stop.wait(max(self.clock.real_seconds(wait), 0.0005))

    def read_once(self) -> None:
        seen = self.watch()
        if seen is None:
            return
        t = self.clock.now_s() - self.latency_s
        with self._lock:
            self.reads += 1
            self._samples.append((t, np.asarray(seen, float).reshape(4, 3)))
            keep_from = t - HISTORY_S
            if self.known_s is not None and t <= self.known_s + SHAPE_S + 0.5:
                keep_from = min(keep_from, self.known_s - REFERENCE_S)  # the reference window stays
            while len(self._samples) > 2 * MOVEMENT_SAMPLES and self._samples[0][0] < keep_from:
                self._samples.pop(0)
            self._update()

    def _residual(self, t: float, seen: NDArray[np.float64]) -> NDArray[np.float64] | None:
        expected = self.expected(t) if self.expected is not None else None
        return None if expected is None else seen - np.asarray(expected, float).reshape(4, 3)

    def _update(self) -> None:
        """Under the lock: fix the offset once the window around the click is read, then the motion fit."""
        if self.known_s is None or not self._samples:
            return
        t_last = self._samples[-1][0]
        if t_last >= self.known_s + REFERENCE_S and (self._bias is None or t_last <= self.known_s + SHAPE_S + 0.1):
            self._bias = self._fit_bias(self._bias)
        if self._bias is not None:
            self._model = self._fit_model()

    def _fit_bias(self, previous: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        """watch − clicks at the click instant, per teat: the udder's offset there (its mean over the
        teats, a local constant-velocity fit within ±REFERENCE_S) plus each teat's offset from the
        udder's mean (no motion in it for an udder that sways as one body, so averaged over SHAPE_S)."""
        assert self.known_s is not None
        known = self.known_s
        rows = [(t, self._residual(t, w)) for t, w in self._samples if known - REFERENCE_S <= t <= known + SHAPE_S]
        rows = [(t, r) for t, r in rows if r is not None]
        if len(rows) < 3:
            return previous
        ts = np.array([t for t, _ in rows])
        rs = np.stack([r for _, r in rows])                          # (K, 4, 3)
        common = rs.mean(axis=1)                                      # (K, 3)
        shape = (rs - common[:, None, :]).mean(axis=0)                # (4, 3)
        near = np.abs(ts - known) <= REFERENCE_S
        if np.count_nonzero(near) < 3:  # the reader started late (a loaded host): the first samples
            near = np.arange(len(ts)) < 5
        if previous is not None:
            udder = previous.mean(axis=0)  # the offset at the click, fixed once (later samples do not see it)
        else:
            tn, cn = ts[near], common[near]
            udder = cn.mean(axis=0) + _slope(tn, cn) * (known - tn.mean()) if len(tn) >= 3 else cn.mean(axis=0)
        return shape + udder

    def _fit_model(self) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """The common displacement's constant-velocity fit over the last FIT_S."""
        t_last = self._samples[-1][0]
        bias = self._bias.mean(axis=0)  # type: ignore[union-attr]
        window = []
        for t, w in self._samples:
            if t >= t_last - FIT_S:
                r = self._residual(t, w)
                if r is not None:
                    window.append((t, r.mean(axis=0) - bias))
        ts = np.array([t for t, _ in window])
        common = np.stack([c for _, c in window])
        if len(window) < 3:
            return common[-1], np.zeros(3), float(ts[-1])
        return common.mean(axis=0), _slope(ts, common), float(ts.mean())

    # -- what the executor asks --------------------------------------------------------

    @property
    def ready(self) -> bool:
        with self._lock:
            return self._model is not None

    @property
    def bias_mm(self) -> NDArray[np.float64] | None:
        """(4, 3) watch − clicked tips at the click instant (the click's error as the watch sees it)."""
        with self._lock:
            return None if self._bias is None else self._bias.copy()

    def movement_mm(self) -> NDArray[np.float64] | None:
        """(4, 3) each teat's displacement from where the plan put it, over the last few reads."""
        with self._lock:
            if self._bias is None or not self._samples:
                return None
            recent = [self._residual(t, w) for t, w in self._samples[-MOVEMENT_SAMPLES:]]
            recent = [r for r in recent if r is not None]
            if not recent:
                return None
            return np.mean(recent, axis=0) - self._bias

    def predict_mm(self, t_s: float) -> NDArray[np.float64] | None:
        """(3,) the udder's displacement predicted at clock time t_s (constant velocity over FIT_S)."""
        with self._lock:
            model = self._model
        if model is None:
            return None
        mean, velocity, t_mean = model
        return mean + velocity * (float(t_s) - t_mean)

    def velocity_mm_s(self) -> NDArray[np.float64] | None:
        with self._lock:
            return None if self._model is None else self._model[1].copy()


def _slope(ts: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    dt = ts - ts.mean()
    denominator = float(np.sum(dt * dt))
    if denominator < 1e-12:
        return np.zeros(values.shape[1:])
    return np.tensordot(dt, values - values.mean(axis=0), axes=(0, 0)) / denominator


class ArmFollower:
    """The arms re-aimed at the tracked teats, one thread per drive (module docstring).

    executor: the JobExecutor (lab, actions, limits, clock, gate, latch); tips_mm (4, 3): where the
    plan put the tips (the clicks); T_place (4, 4): the flange pose of the placement (the rise is
    vertical from it); x_plan / th_plan (4,): the plan's joint targets; ready(device) -> bool for
    "linear" and 0..3: that drive's positioning step has ended; guard: the plan's TargetGuard.
    """

    def __init__(self, executor: Any, track: TeatTrack, tips_mm: NDArray, T_place: NDArray, x_plan: NDArray,
                 th_plan: NDArray, guard: Any, ready: Callable[[Any], bool], cancel: threading.Event) -> None:
        self.ex, self.track, self.guard, self.ready, self.cancel = executor, track, guard, ready, cancel
        self.lab, self.actions, self.limits, self.clock = executor.lab, executor.actions, executor.limits, executor.clock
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
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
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
        self.precise = threading.Event()

    # -- control -------------------------------------------------------------------------

    def start(self) -> list[threading.Thread]:
        self.started_s = self.clock.now_s()
        self._cpu0 = (time.process_time(), time.perf_counter())
        targets: list[tuple[str, Callable[..., None], tuple]] = [("follow-linear", self._linear_loop, ())]
        targets += [(f"follow-servo{i + 1}", self._servo_loop, (i,)) for i in range(len(self.lab.servos))]
        for name, fn, args in targets:
            thread = threading.Thread(target=self._guarded, args=(fn, args), name=name, daemon=True)
            self._threads.append(thread)
            thread.start()
        return list(self._threads)

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(2.0)

    def summary(self) -> dict[str, Any]:
        span = (self.stopped_s or self.clock.now_s()) - (self.started_s or 0.0)
        return {"updates": {("linear" if k == "linear" else f"servo{k + 1}"): v for k, v in self.updates.items()},
                "span_s": round(span, 3),
                "link_ms": {("linear" if k == "linear" else f"servo{k + 1}"): round(1000.0 * v, 1)
                            for k, v in self.link_s.items()},
                "lead_ms_mean": round(1000.0 * float(np.mean(self.lead_s)), 1) if self.lead_s else None,
                "refused": self.refused,
                "cpu_fraction": round((time.process_time() - self._cpu0[0]) / max(time.perf_counter() - self._cpu0[1], 1e-9), 2)}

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
            joints = self._joints_at(self.clock.now_s(), arms)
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
        return not self._stop.is_set() and not self.cancel.is_set() and not self.ex.latch.is_latched

    def _guarded(self, fn: Callable[..., None], args: tuple) -> None:
        try:
            fn(*args)
        except Exception as error:  # noqa: BLE001 - following is best effort; safety is checked elsewhere
            log.warning("arm following (%s) stopped: %s: %s", threading.current_thread().name,
                        type(error).__name__, error)

    def _sleep_clock(self, duration_s: float) -> None:
        self._stop.wait(max(self.clock.real_seconds(duration_s), 0.0005))

    # -- aiming --------------------------------------------------------------------------

    def _joints_at(self, t_s: float, arms: tuple[int, ...] = (0, 1, 2, 3)) -> tuple[NDArray, NDArray] | None:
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
        aims = self.tips[:, :2] + shift - self.T_place[:2, 3]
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

    def _note_link(self, device: Any, wall_s: float) -> None:
        clock_s = wall_s * self.ex._speed()  # noqa: SLF001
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
            joints = self._joints_at(tick + lead, (i,))
            if joints is not None:  # once more, for the drive's own profile time of this correction
                with self._state_lock:
                    current = float(self.th_sent[i])
                # ...and to the middle of the interval it stands for (the next re-aim comes a period later)
                lead = (link + TrapezoidalProfile(abs(float(joints[1][i]) - current), speed, accel).duration_s
                        + 0.5 * FOLLOW_PERIOD_S)
                joints = self._joints_at(tick + lead, (i,))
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
        started = time.perf_counter()
        # the world's path up to now: the simulated drive replaces its profile. Outside the gate: a
        # pad switch holds the observe lock while it waits for the gate, and this must not wait the
        # other way round
        if self.precise.is_set():
            self.ex._observe_if_older(WORLD_MAX_AGE_S)  # noqa: SLF001
        with actions.gate.send():
            servo.move_to_angle_rad(target)
        self._note_link(i, time.perf_counter() - started)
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
            joints = self._joints_at(tick + link)
            if joints is not None:
                with self._state_lock:
                    current = self.x_sent.copy()
                lead = link + linear_move_duration_s(current, joints[0], speed, accel)
                joints = self._joints_at(tick + lead)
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
            started = time.perf_counter()
            if self.precise.is_set():
                self.ex._observe_if_older(WORLD_MAX_AGE_S)  # noqa: SLF001 - outside the gate (see _send_servo)
            with self.actions.gate.send():
                linear.move_to_mm(checked, feed_mm_min=feed)
            self._note_link("linear", time.perf_counter() - started)
            busy_until = self.clock.now_s() + linear_move_duration_s(current, x_L, speed, accel)
            with self._state_lock:
                self.x_sent = x_L.copy()
            self.updates["linear"] += 1
            self.lead_s.append(lead)


__all__ = ["TeatTrack", "ArmFollower", "WATCH_PERIOD_S", "FOLLOW_PERIOD_S"]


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
