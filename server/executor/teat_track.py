"""The tracker's view of the udder's motion since the teats became known (thesis §2.2.1: the teats move).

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
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.tracking.sway import SwayFit, fit_sway
from drivers.clock import ClockThread
from server.executor.waits import Waits

__all__ = ["TeatTrack", "WATCH_PERIOD_S", "REFERENCE_S", "MOVEMENT_SAMPLES"]

WATCH_PERIOD_S = 0.05      # clock seconds between watch reads (a 20 Hz tracker)
REFERENCE_S = 0.4          # clock seconds either side of the click: the udder's offset there (local fit)
SHAPE_S = 1.0              # clock seconds after the click over which each teat's offset from the udder is averaged
HISTORY_S = 10.0           # clock seconds of samples kept (the sway fit's window: two periods of most sways)
FIT_S = 0.35               # constant-velocity fit window (≈ 7 samples)
MOVEMENT_SAMPLES = 3       # reads averaged for the movement abort (0.15 s: a 0.3 s step still shows)
# A camera tracker slower than 20 Hz (the console's, a few Hz while it renders full frames): the fits
# take its first / last three samples instead, if they lie within these spans.
MAX_EXTRAPOLATION_S = 0.3  # clock seconds the fitted velocity is carried on once no new sample comes
SLOW_SHAPE_S = 2.0
SLOW_FIT_S = 1.0
# The sway fit (core/tracking/sway.py) predicts once its samples fit it this closely and pin its
# prediction 2 s ahead down to this 1σ (its trial periods' spread included); otherwise the constant
# velocity below does. Replayed on the executor bench's traced tracks (120 cows × 2 schedules, seed
# 1; /work/scratch/replay.py), the aim's error at the top of the rise: p95 2.61 mm with 6 s kept and
# the best period alone (gate 0.4 mm), 1.88 mm with 10 s, the periods averaged and the gate at 1 mm
# (a refused fit's constant velocity is worse than an uncertain fit's average). On the rotary
# platform the tracker sees a stall for only ~2 s before the rise, and neither gate predicts that
# well (`bench --only rotary`, 0.1 m/s): at 1 mm two own-hock cows lost all four cups at the top of
# the rise (2 s of a 5 s, 3 mm sway refused at σ 1.03 mm, the held velocity 5–7 mm off), at 2 mm
# those two attached and two worst-band cows lost theirs — 84 of 92 cups either way; and at 2 mm the
# static replay's p95 at the rise's top went 1.88 → 2.08 mm. So it stays at 1 mm (what the 200-cow
# bench measured); what the rotary case needed was the refused fit's fallback drawn back to the
# sway's centre when blind for long (CENTRE_AFTER_S above).
# Blind for longer than a sway keeps one direction, the held value drifts towards where the udder
# swings about — the mean of the kept samples' common displacement: from CENTRE_AFTER_S after the
# carry, over CENTRE_BLEND_S. Held at an extreme, the aim is off by up to twice the amplitude when
# the sway turns; at the centre, by at most the amplitude. This is what the rotary platform needed
# (`bench --only rotary`, 0.1 m/s: the two own-hock cows whose four cups missed together at the top
# of the rise attach, 92 of 92 cups; 100 % with 0.2/0.5 s and 1.0/2.0 s too); on the static rig the
# sway fit predicts nearly always, and the replay below moved the aim's p95 at the rise's top 1.88 →
# 1.93 mm.
CENTRE_AFTER_S = 0.5
CENTRE_BLEND_S = 1.0
SWAY_MIN_SPAN_PERIODS = 0.1
SWAY_MAX_RMS_MM = 1.0
SWAY_MAX_PREDICT_SIGMA_MM = 1.0
SWAY_SIGMA_FLOOR_MM = 0.05   # a tip's σ below this weighs no more (a filter's σ can shrink far below the truth)
TEAT_DISAGREES_MM = 2.0      # a teat moved this far from the teats' median motion is mistaken (`_udder_motion`)


class TeatTrack:
    """The watch's samples, relative to the clicked tips once the teats are known (module docstring).

    watch() -> (4, 3) | None (robot frame, mm; `watch.latency_s` old), or ((4, 3), t_s) with the
    clock time t_s of the frame they were measured in. `start()` runs the reader
    thread (from the job's start: samples around the click instant pin down the offset there)
    until `stop()`; `set_reference(known_s, expected)` when the teats are known: `known_s` is the
    clock time of the images the clicks came from, `expected(t) -> (4, 3)` where the plan puts the
    tips at clock time t (the clicks; on a rotary platform their prediction).
    """

    def __init__(self, watch: Callable[[], Any], clock: Any, *, waits: Waits | None = None) -> None:
        self.watch, self.clock = watch, clock
        self.waits = waits if waits is not None else Waits(clock)
        self.latency_s = float(getattr(watch, "latency_s", 0.0))
        # A camera tracker measures the tips themselves (refined on the image in every frame: 0.05 mm
        # median on stereo frames against 1 px clicks' ~0.8 mm), so the arms aim at what it measures.
        # A stand-in whose absolute value is the world's truth says `relative_only`: only its motion
        # since the click is used, as before issue 15.
        self.absolute = not bool(getattr(watch, "relative_only", False))
        self.known_s: float | None = None
        self.expected: Callable[[float], NDArray | None] | None = None
        self._lock = threading.Lock()
        self._samples: list[tuple[float, NDArray[np.float64]]] = []    # (sample time, watch (4, 3))
        self._sigmas: dict[float, NDArray[np.float64]] = {}              # sample time → its tips' 1σ (4, 3), if given
        self._bias: NDArray[np.float64] | None = None                  # (4, 3) watch − expected at known_s
        self._model: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None  # (mean, velocity, t_mean)
        self._centre: NDArray[np.float64] | None = None  # the common displacement's mean over the kept samples
        self._sway: SwayFit | None = None      # the sinusoid fitted to the common displacement (None: not yet)
        self._sway_axes = [False, False, False]  # which axes it predicts (the others: constant velocity)
        self.sway_fits = self.sway_refusals = 0
        self._stop = self.waits.event()
        self._thread: ClockThread | None = None
        self.failed: BaseException | None = None
        self.reads = 0
        self._newest_read_s: float | None = None   # clock time the newest sample came in

    # -- the reader ----------------------------------------------------------------------

    def start(self) -> None:
        self._thread = self.waits.start_thread(self._read_loop, name="teat-track")

    def stop(self) -> None:
        self._stop.set()
        self.join(1.0)

    def join(self, timeout_s: float) -> None:
        """Wait (wall seconds) for the reader to end: after `stop()`, or after the watch failed (`failed`)."""
        if self._thread is not None and not self._thread.is_current():
            self.waits.join(self._thread, timeout_s)

    def newest_sample_s(self) -> float | None:
        """Clock time of the newest sample's frame (None before the first): its age is how stale the watch is."""
        with self._lock:
            return self._samples[-1][0] if self._samples else None

    def set_reference(self, known_s: float, expected: Callable[[float], NDArray | None]) -> None:
        with self._lock:
            self.known_s, self.expected = float(known_s), expected
            self._bias = self._model = self._sway = None
            self._update()

    def clear_reference(self) -> None:
        with self._lock:
            self.known_s = self.expected = None
            self._bias = self._model = self._sway = None

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            tick = self.clock.now_s()
            try:
                self.read_once()
            except Exception as error:  # noqa: BLE001 - the executor aborts on it (a blind tracker)
                self.failed = error
                return
            self.waits.wait_event(self._stop, max(WATCH_PERIOD_S - (self.clock.now_s() - tick), 0.0005))

    def read_once(self) -> None:
        seen = self.watch()
        if seen is None:
            return
        sigma = None
        if isinstance(seen, tuple):  # (tips, the clock time of their frame[, their 1σ]): a camera tracker says when
            if len(seen) > 2 and seen[2] is not None:
                sigma = np.asarray(seen[2], float).reshape(4, 3)
            seen, t = seen[0], float(seen[1])
        else:
            t = self.clock.now_s() - self.latency_s
        with self._lock:
            if self._samples and t <= self._samples[-1][0]:
                return  # the same estimate read again
            self.reads += 1
            self._newest_read_s = self.clock.now_s()
            self._samples.append((t, np.asarray(seen, float).reshape(4, 3)))
            if sigma is not None and np.all(np.isfinite(sigma)) and np.all(sigma > 0):
                self._sigmas[t] = sigma
            keep_from = t - HISTORY_S
            if self.known_s is not None and t <= self.known_s + SHAPE_S + 0.5:
                keep_from = min(keep_from, self.known_s - REFERENCE_S)  # the reference window stays
            while len(self._samples) > 2 * MOVEMENT_SAMPLES and self._samples[0][0] < keep_from:
                self._sigmas.pop(self._samples.pop(0)[0], None)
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
            self._sway = self._fit_sway()

    def _fit_bias(self, previous: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        """watch − clicks at the click instant, per teat: the udder's offset there (its mean over the
        teats, a local constant-velocity fit within ±REFERENCE_S) plus each teat's offset from the
        udder's mean (no motion in it for an udder that sways as one body, so averaged over SHAPE_S)."""
        assert self.known_s is not None
        known = self.known_s
        rows = [(t, self._residual(t, w)) for t, w in self._samples if known - REFERENCE_S <= t <= known + SHAPE_S]
        rows = [(t, r) for t, r in rows if r is not None]
        if len(rows) < 3:  # a slower tracker (a few Hz): its first three samples from the click on
            later = [(t, self._residual(t, w)) for t, w in self._samples if known - REFERENCE_S <= t <= known + SLOW_SHAPE_S]
            rows = [(t, r) for t, r in later if r is not None][:3]
        if len(rows) < 3:
            at_known = [r for t, r in rows if abs(t - known) <= 1e-6]
            if previous is None and at_known:
                # a sample of the very instant the plan's tips are from (a camera tracker whose estimate
                # the plan was made on): its offset is the reference, measured, not fitted
                return at_known[0]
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
        bias = self._common_bias()
        window = []
        # the last FIT_S, or the last three samples when a slower tracker gave fewer (within SLOW_FIT_S)
        recent = [(t, w) for t, w in self._samples if t >= t_last - FIT_S]
        if len(recent) < 3:
            recent = [(t, w) for t, w in self._samples if t >= t_last - SLOW_FIT_S][-3:]
        for t, w in recent:
            r = self._residual(t, w)
            if r is not None:
                window.append((t, r.mean(axis=0) - bias))
        ts = np.array([t for t, _ in window])
        common = np.stack([c for _, c in window])
        if len(window) < 3:
            return common[-1], np.zeros(3), float(ts[-1])
        return common.mean(axis=0), _slope(ts, common), float(ts.mean())

    def _common_bias(self) -> NDArray[np.float64]:
        """What the motion fits subtract: the udder's offset at the click (relative), or nothing (absolute:
        the fits are of where the tracker measures the udder, the clicks' common error included)."""
        if self.absolute:
            return np.zeros(3)
        return self._bias.mean(axis=0)  # type: ignore[union-attr]

    def _fit_sway(self) -> SwayFit | None:
        """The common displacement since HISTORY_S ago, fitted with one sinusoid per axis
        (core/tracking/sway.py); None while too few samples are kept."""
        bias = self._common_bias()
        # Each teat's own offset from the udder's mean (the clicks' error per teat, up to a few mm) comes
        # off before the teats are averaged: their weights change as the effector hides one view of a
        # tip (its σ grows twentyfold), and a weighted mean of offsets that differ would step by a mm
        # or two there, which the fit would take for sway (or refuse as a residual).
        shape = self._bias - self._bias.mean(axis=0) if self._bias is not None else np.zeros((4, 3))
        rows = []
        for t, w in self._samples:
            r = self._residual(t, w)
            if r is None:
                continue
            value, total = _udder_motion(r - shape, self._sigmas.get(t))
            rows.append((t, value - bias, total))
        if len(rows) < 8:
            self._centre = None
            return None
        ts = np.array([t for t, _, _ in rows])
        values = np.stack([c for _, c, _ in rows])
        self._centre = values.mean(axis=0)
        weights = np.stack([w for _, _, w in rows])
        # each axis with its own weights (a tip's σ differs per axis: along a line of sight it is wide)
        axes = [fit_sway(ts, values[:, d], weights=weights[:, d], min_span_periods=SWAY_MIN_SPAN_PERIODS,
                         max_rms_mm=SWAY_MAX_RMS_MM, max_predict_sigma_mm=SWAY_MAX_PREDICT_SIGMA_MM)
                for d in range(3)]
        fit = SwayFit.stacked(axes)
        self._sway_axes = [a.valid for a in axes]
        if any(self._sway_axes):
            self.sway_fits += 1
        else:
            self.sway_refusals += 1
        return fit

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

    def aim_offsets_mm(self) -> NDArray[np.float64] | None:
        """(4, 3) what each cup's aim adds to its clicked tip besides the udder's predicted shift: each
        teat's measured offset from the udder's mean (the clicks' own error per teat; fixed over the
        first SHAPE_S after the click, when the cameras see every tip) — zeros for a relative watch."""
        with self._lock:
            if self._bias is None:
                return None
            if not self.absolute:
                return np.zeros((4, 3))
            return self._bias - self._bias.mean(axis=0)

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

    def summary(self) -> dict[str, Any]:
        """What the job record keeps of the watch: reads, whether its motion model was ready, the clock
        times of the click reference and of the first and newest samples kept."""
        with self._lock:
            first = self._samples[0][0] if self._samples else None
            newest = self._samples[-1][0] if self._samples else None
            return {"reads": self.reads, "ready": self._model is not None, "bias_fitted": self._bias is not None,
                    "aim": "measured" if self.absolute else "clicks + motion",
                    "known_s": None if self.known_s is None else round(self.known_s, 4),
                    "first_sample_s": None if first is None else round(first, 4),
                    "newest_sample_s": None if newest is None else round(newest, 4),
                    "sway": self._sway_summary()}

    def _sway_summary(self) -> dict[str, Any] | None:
        sway = self._sway
        if sway is None:
            return None
        return {"valid": sway.valid, "axes": ["".join("xyz"[d]) for d in range(3) if self._sway_axes[d]],
                "why": sway.why or None, "fits": self.sway_fits, "refusals": self.sway_refusals,
                "period_s": [round(float(p), 2) for p in sway.period_s],
                "amplitude_mm": [round(float(a), 2) for a in sway.amplitude_mm],
                "rms_mm": [round(float(r), 3) for r in sway.rms_mm], "span_s": round(sway.span_s, 2)}

    def predict_mm(self, t_s: float) -> NDArray[np.float64] | None:
        """(3,) the udder's displacement predicted at clock time t_s (constant velocity over FIT_S)."""
        with self._lock:
            model, sway, axes = self._model, self._sway, list(self._sway_axes)
            read_s = self._newest_read_s
            centre = self._centre
        if model is None:
            return None
        if sway is not None and all(axes):
            # the sway's turn is in the fit: no hold needed once the samples stop (module docstring)
            return sway.predict_mm(float(t_s))
        predicted = self._constant_velocity(model, read_s, t_s, centre)
        if sway is not None and any(axes):  # each swaying axis from its fit, the rest as a constant velocity
            fitted = sway.predict_mm(float(t_s))
            predicted = np.where(axes, fitted, predicted)
        return predicted

    def _constant_velocity(self, model: tuple[NDArray[np.float64], NDArray[np.float64], float],
                           read_s: float | None, t_s: float, centre: NDArray[np.float64] | None = None
                           ) -> NDArray[np.float64]:
        mean, velocity, t_mean = model
        t = float(t_s)
        stale_s = self.clock.now_s() - read_s if read_s is not None else 0.0
        if stale_s > MAX_EXTRAPOLATION_S:
            # A sway is an oscillation: its velocity holds for a fraction of a period. When the watch
            # stops giving new samples (the effector and cups in front of the tips during the rise),
            # the motion is carried MAX_EXTRAPOLATION_S on from the last new one, then held there
            # (and, blind for longer, drawn to the centre: CENTRE_AFTER_S).
            t -= stale_s - MAX_EXTRAPOLATION_S
        held = mean + velocity * (t - t_mean)
        if centre is None or stale_s <= MAX_EXTRAPOLATION_S + CENTRE_AFTER_S:
            return held
        # blind for longer than a sway keeps one direction: where it swings about (the kept samples'
        # mean) is off by at most its amplitude, a held extreme by up to twice that
        k = min(1.0, (stale_s - MAX_EXTRAPOLATION_S - CENTRE_AFTER_S) / CENTRE_BLEND_S)
        return (1.0 - k) * held + k * centre

    def velocity_mm_s(self) -> NDArray[np.float64] | None:
        with self._lock:
            return None if self._model is None else self._model[1].copy()


def _udder_motion(motions_mm: NDArray[np.float64], sigma_mm: NDArray[np.float64] | None
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The udder's displacement (3,) from its four teats' (4, 3), and its weight per axis (3,).

    The teats move as one body, so a teat whose displacement is more than TEAT_DISAGREES_MM from the
    teats' median is not the udder moving but its tip mistaken (a tracker locked onto a cup's rim
    beside it as the effector comes under the udder): it is left out, while two or more agree. The
    rest are averaged by their inverse variance per axis (a tip seen in one image counts less); a
    watch without σ weighs every teat and every sample alike."""
    median = np.median(motions_mm, axis=0)
    agree = np.linalg.norm(motions_mm - median, axis=1) <= TEAT_DISAGREES_MM
    if np.count_nonzero(agree) < 2:
        agree = np.ones(len(motions_mm), dtype=bool)
    if sigma_mm is None:
        return motions_mm[agree].mean(axis=0), np.ones(3)
    weight = 1.0 / np.maximum(sigma_mm[agree], SWAY_SIGMA_FLOOR_MM) ** 2
    total = weight.sum(axis=0)
    return (weight * motions_mm[agree]).sum(axis=0) / total, total


def _slope(ts: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    dt = ts - ts.mean()
    denominator = float(np.sum(dt * dt))
    if denominator < 1e-12:
        return np.zeros(values.shape[1:])
    return np.tensordot(dt, values - values.mean(axis=0), axes=(0, 0)) / denominator
