"""The console's live teat tracking: after a selection, every new frame pair is measured (issue 15).

A selection starts it from the clicked (or snapped) tips with their covariance, at the instant of
the pair they were clicked on. From then a thread takes each newer pair from the camera hub (the
newest one: a slow step skips frames, nothing queues; frozen feeds do not stop it) and runs the
stereo tip tracker (core/vision/tip_tracking.py) on it, for the scene the console's detector looks at
(`detect_scene`: each tip's hole in the lab, each teat's rounded end in the parlour). What it knows is:

- `as_json()`: the tracked tips with their 1σ, each tip's age and whether this pair measured it,
  why the others were not, the rate (pairs per second, wall) and the latency (frame instant →
  estimate, clock seconds) — in `GET /api/v1/state` and the `/ws` state messages, drawn on both
  feeds and in the 3D view;
- `watch()`: the executor's teat watch (server/executor/teat_track.py): the latest estimate of a pair
  that measured at least three tips, with the clock time of its frame (while the cups cover the tips
  during the rise it stays the same, and the executor's motion model holds);
- `lost_too_long()`: teats not measured for longer than the limit (shown; while the cups cover the
  tips during the rise every tip is lost and the job's motion model holds);
- `cameras_lost()`: no pair measured for `frames_lost_limit_s` of clock time while following and the
  cameras' reads failing — the cameras themselves stopped (a timeout, a camera unplugged or in alarm,
  every frame refused), not the tips hidden nor a slow grabber. `watch()` then raises
  `CamerasLostError` naming the camera's error, and the executor's teat track stops the job on it (a
  blind tracker must not hide a moving cow).

It reads only images, the calibrated rig and the clock: never the simulated world's truth.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.vision.tip_tracking import StereoTipTracker, TrackedTips
from drivers.errors import DeviceTimeoutError

__all__ = ["LiveTracking", "CamerasLostError", "FRAMES_LOST_LIMIT_S"]

log = logging.getLogger(__name__)

# The executor gets a sample only from a pair that measured at least three tips: the udder moves as one
# body, so three fix where the fourth is; one or two seen past a cup's rim are too easily a false match.
MIN_TIPS_FOR_WATCH = 3
WAIT_FOR_PAIR_S = 0.5       # wall seconds the loop waits for a new pair before looking at its stop flag
HOLD_MAX_S = 1.0            # wall seconds a held tracker waits at most (a stuck request never stops it for good)
# Clock seconds without a measured pair before the cameras count as lost: several frame periods of the
# slowest camera rate the console runs (a rendered pair every 0.2–0.5 s on a loaded simulation host),
# so one lost or refused frame is ridden through while the tracker predicts.
FRAMES_LOST_LIMIT_S = 2.0


class CamerasLostError(DeviceTimeoutError):
    """No frame pair has been measured for too long while following: the cameras stopped delivering."""


class _Superseded(Exception):
    """A selection restarted the tracker while it measured a pair: that pair is given up."""


class LiveTracking:
    """See the module docstring. `rig()` gives the calibrated rig in use (it may be re-calibrated).
    `hub` None: no thread is started; the caller hands each pair to `measure` itself."""

    def __init__(self, hub: Any, rig: Callable[[], Any], clock: Any, *, search_radius_px: float = 10.0,
                 lost_limit_s: float = 0.5, on_update: Callable[[dict[str, Any]], None] | None = None,
                 carry: Callable[..., NDArray[np.float64]] | None = None,
                 scene: str | Callable[[], str] = "lab", frames_lost_limit_s: float = FRAMES_LOST_LIMIT_S) -> None:
        self.hub, self.rig, self.clock = hub, rig, clock
        self.frames_lost_limit_s = float(frames_lost_limit_s)
        self._last_pair_s: float | None = None    # clock time of the newest measured pair (or of the selection)
        self._camera_fault: str | None = None     # the last camera fault told (note_camera_fault) or seen (hub)
        self.carry = carry   # a moving platform's motion (core/vision/tip_tracking.py), None: a standing stall
        # what a tip is measured by: "lab" its hole, "parlour" its rounded end (core/vision/tip_tracking.py);
        # a callable is asked at each selection (the console's detect_scene setting may change)
        self.scene = scene
        self.search_radius_px = float(search_radius_px)
        self.lost_limit_s = float(lost_limit_s)
        self.on_update = on_update
        self._lock = threading.Lock()
        self._tracker: StereoTipTracker | None = None
        self._generation = 0
        self._after_id: int | None = None
        self._cow: str | None = None
        self._stopped_reason: str | None = "no selection yet"
        self._last: TrackedTips | None = None
        self._last_frame_id: int | None = None
        self._last_good: TrackedTips | None = None   # the latest with MIN_TIPS_FOR_WATCH tips measured
        self._latencies_s: deque[float] = deque(maxlen=30)
        self._pair_walls: deque[float] = deque(maxlen=30)
        self._error: str | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._held = 0
        self._released = threading.Condition(self._lock)

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="live-tracking", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def follow(self, tips_robot_mm: ArrayLike, covariances_mm2: ArrayLike, time_s: float, frame_id: int,
               cow: str | None) -> None:
        """Start (again) from a selection: its tips (4, 3), covariances (4, 3, 3), its pair's instant and id."""
        scene = self.scene() if callable(self.scene) else self.scene
        tracker = StereoTipTracker(self.rig(), search_radius_px=self.search_radius_px, lost_limit_s=self.lost_limit_s,
                                   carry=self.carry, scene=scene)
        tracker.start(tips_robot_mm, covariances_mm2, time_s)
        # The pairs grabbed after the selection, not one already in the buffer: the tracker measures
        # each new pair once, so selections made faster than the camera rate (an automation client)
        # cost one step per pair rather than one per selection, and the first estimate is at most a
        # frame period later.
        newest = None if self.hub is None else self.hub.newest_grabbed_id()
        after_id = int(frame_id) if newest is None else max(int(frame_id), int(newest))
        with self._lock:
            self._tracker, self._after_id, self._cow = tracker, after_id, cow
            self._generation += 1
            self._stopped_reason, self._last, self._error = None, None, None
            self._last_good = None
            self._last_pair_s, self._camera_fault = float(time_s), None
            self._latencies_s.clear()
            self._pair_walls.clear()
        self._wake.set()

    @contextmanager
    def held(self) -> Iterator[None]:
        """While this is held the tracker pauses between a pair's tips (within one tip's measurement: a
        hole's ~1 ms, a parlour end's ~10 ms). A
        selection holds it from its request's arrival: it restarts the tracker anyway (the pair under way
        is then given up), and on a 2-core machine a pair's measurement would compete with the operator's
        request for the interpreter. Never longer than HOLD_MAX_S at a time."""
        with self._lock:
            self._held += 1
        try:
            yield
        finally:
            with self._lock:
                self._held -= 1
                if not self._held:
                    self._released.notify_all()

    def stop_following(self, reason: str) -> None:
        with self._lock:
            self._tracker, self._stopped_reason = None, reason
            self._last_good = None
            self._generation += 1

    # -- what it knows -----------------------------------------------------------------------------

    @property
    def following(self) -> bool:
        with self._lock:
            return self._tracker is not None and self._error is None

    def watch(self) -> tuple[NDArray[np.float64], float, NDArray[np.float64]] | None:
        """(tips (4, 3), the clock time of their frame, their 1σ per axis (4, 3)) of the latest pair that
        measured at least three tips, or None before the first (the executor's teat watch; a reader tells
        a new one by its time; the σ weighs a tip seen in one image below one seen in both).
        Raises CamerasLostError once no pair has been measured for `frames_lost_limit_s` (cameras_lost)."""
        lost = self.cameras_lost()
        if lost is not None:
            raise CamerasLostError("cameras", lost)
        with self._lock:
            good = self._last_good
        return None if good is None else (good.tips_mm.copy(), float(good.time_s), good.sigma_mm.copy())

    def note_camera_fault(self, message: str) -> None:
        """A pair could not be read (its reader says why: the camera and its fault)."""
        with self._lock:
            self._camera_fault = message

    def cameras_lost(self) -> str | None:
        """Why the cameras count as lost — no pair measured for `frames_lost_limit_s` of clock time while
        following, and the cameras' reads failing (the hub's, or those told by `note_camera_fault`) — naming
        the camera's error; None while pairs come. A grabber that is only slow (a busy host: no read fails)
        is not a lost camera."""
        with self._lock:
            following = self._tracker is not None and self._error is None
            last_s, fault = self._last_pair_s, self._camera_fault
        if not following or last_s is None:
            return None
        age_s = self.clock.now_s() - last_s
        if age_s <= self.frames_lost_limit_s:
            return None
        if fault is None and self.hub is not None:
            fault = getattr(self.hub, "last_error", None)  # the grabber's error while its reads fail, else None
        if fault is None:
            return None
        return f"no frame pair measured for {age_s:.1f} s (> {self.frames_lost_limit_s:g} s): {fault}"

    def lost_too_long(self) -> list[int]:
        with self._lock:
            tracker = self._tracker
        return [] if tracker is None or not tracker.started else tracker.lost_too_long(self.clock.now_s())

    def as_json(self) -> dict[str, Any]:
        with self._lock:
            last, tracker = self._last, self._tracker
            walls = list(self._pair_walls)
            latencies = list(self._latencies_s)
            body: dict[str, Any] = {"following": tracker is not None and self._error is None, "cow": self._cow,
                                    "stopped": self._stopped_reason, "error": self._error,
                                    "pairs": 0 if tracker is None else tracker.pairs,
                                    "scene": None if tracker is None else tracker.scene}
        body["rate_hz"] = round((len(walls) - 1) / (walls[-1] - walls[0]), 2) if len(walls) > 1 and walls[-1] > walls[0] \
            else None
        body["latency_ms"] = round(1000.0 * float(np.median(latencies)), 1) if latencies else None
        if last is not None:
            body.update({
                "time_s": round(float(last.time_s), 4),
                "frame_id": self._last_frame_id,
                "tips_mm": np.round(last.tips_mm, 3).tolist(),
                "sigma_mm": np.round(last.sigma_mm, 4).tolist(),
                "age_s": np.round(last.age_s, 3).tolist(),
                "measured": [bool(v) for v in last.measured],
                # how each measured tip was taken: "stereo", or "left"/"right" (one image's line of sight)
                "views": [v or None for v in last.views],
                "lost_reasons": [r[:160] for r in last.lost_reasons],
                "pixels": {side: [None if not np.isfinite(m.matches[side].pixel).all() else
                                  np.round(m.matches[side].pixel if m.matches[side].found else m.predicted_px[side],
                                           2).tolist()
                                  if side in m.matches else None for m in last.measurements]
                           for side in ("left", "right")},
            })
            if tracker is not None:
                body["lost_too_long"] = tracker.lost_too_long(self.clock.now_s())
        return body

    # -- the loop ----------------------------------------------------------------------------------

    def _checkpoint(self, generation: int) -> None:
        """Between a pair's tips (and before it): wait while a selection holds the tracker, and give the
        pair up when a selection restarted it (its measurement would be of the old selection)."""
        with self._lock:
            if self._held:
                self._released.wait_for(lambda: not self._held, HOLD_MAX_S)
            if generation != self._generation:
                raise _Superseded

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                tracker, after_id, generation = self._tracker, self._after_id, self._generation
            if tracker is None:
                self._wake.wait(WAIT_FOR_PAIR_S)
                self._wake.clear()
                continue
            pair = self.hub.newest_after(after_id, WAIT_FOR_PAIR_S)
            if pair is None:
                continue
            self._measure(pair, tracker, generation, checkpoint=lambda: self._checkpoint(generation))

    def measure(self, pair: Any) -> TrackedTips | None:
        """Measure one pair now, in the caller's thread (what the tracking thread does with each new
        pair of the hub): for a caller that makes its own pairs on its own clock (a benchmark's
        cameras rendered on the virtual clock, server/tracking_on_demand.py). None when nothing is
        followed or the pair was skipped."""
        with self._lock:
            tracker, generation = self._tracker, self._generation
        if tracker is None:
            return None
        return self._measure(pair, tracker, generation, checkpoint=None)

    def _measure(self, pair: Any, tracker: StereoTipTracker, generation: int,
                 checkpoint: Callable[[], None] | None) -> TrackedTips | None:
        try:
            if checkpoint is not None:
                checkpoint()
            out = tracker.step(pair.left.image, pair.right.image, float(pair.left.timestamp_s), checkpoint=checkpoint)
        except _Superseded:
            return None  # a selection came meanwhile: start again from it
        except ValueError as error:  # e.g. a pair no newer than the last: skip it, say so
            log.debug("live tracking skipped pair %s: %s", pair.frame_id, error)
            with self._lock:
                if generation == self._generation:
                    self._after_id = pair.frame_id
            return None
        except Exception as error:  # noqa: BLE001 - a broken tracker is reported, the console keeps going
            log.exception("live tracking failed")
            with self._lock:
                if generation == self._generation:
                    self._error = f"{type(error).__name__}: {error}"
                    self._tracker = None
                    self._stopped_reason = "tracker error"
            return None
        latency_s = max(0.0, self.clock.now_s() - float(pair.left.timestamp_s))
        with self._lock:
            if generation != self._generation:
                return None  # a new selection came meanwhile: this result is of the old one
            self._after_id = pair.frame_id
            self._last, self._last_frame_id = out, int(pair.frame_id)
            self._last_pair_s = max(self._last_pair_s or -np.inf, float(pair.left.timestamp_s))
            self._camera_fault = None  # the cameras deliver again
            if int(out.measured.sum()) >= MIN_TIPS_FOR_WATCH:
                self._last_good = out
            self._latencies_s.append(latency_s)
            self._pair_walls.append(time.monotonic())  # wall time: the rate shown, never a decision
        if self.on_update is not None:
            try:
                self.on_update(self.as_json())
            except Exception:  # noqa: BLE001
                log.exception("live tracking update handler failed")
        return out
