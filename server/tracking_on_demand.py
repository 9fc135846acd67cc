"""The console's live tracker driven by its reader, on the lab's clock: for benchmarks (issue 15).

`mothership serve` tracks in a thread (server/live_tracking.py): the camera hub grabs pairs at the
cameras' rate and the tracker measures each new one. A benchmark runs its lab on a virtual clock
(drivers/virtual_clock.py), where a thread of its own would make time depend on the host's speed.
So here the same `LiveTracking` — the same `StereoTipTracker`, the same hole (in the parlour: rounded
end) measurement on the same rendered frames, the same calibrated rig, the same "three tips
measured" rule for the executor's watch — is fed by the watch's reader instead:

- a call of `watch()` (the executor's teat track reads it at 20 Hz) first takes a camera instant
  when one is due, from the simulated stereo pair (`SimStereoPair.render_pair_at`: both images as
  the pair renders them, the configured effects included), and hands it to `LiveTracking.measure`;
- an estimate is handed out `latency_s` after its frame's instant (exposure, transfer and the
  tracker's own time on the real system), as `(tips (4, 3), frame time)`, the console's watch.

Instants are taken at the calls, at most one per `period_s`, each at the call's clock time, and only while `wanted()` says a decision reads them (as the console's camera hub renders only
while a consumer wants frames): a benchmark's job from its retrieval to the top of its rise, not
while it releases, retracts and parks (the cups then hide the tips anyway). It reads images only:
the world's truth stays for scoring.

A camera that fails an instant (a timeout, a refused incomplete frame, unplugged, in alarm:
drivers/cameras/sim_camera.py) loses that instant, as the console's hub loses a pair: it is kept in
`camera_faults` and told to the tracker, which predicts across it; once no pair has been measured for
the tracker's `frames_lost_limit_s`, `watch()` raises CamerasLostError (server/live_tracking.py).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.errors import DeviceError
from server.live_tracking import CamerasLostError, LiveTracking

__all__ = ["OnDemandTracking", "RenderedPair"]

FRAME_ID_BASE = 1_000_000   # the tracker's instants' ids: apart from the console's own frames (they seed noise)


@dataclass(frozen=True)
class RenderedPair:
    """One instant of both cameras, shaped as the camera hub's pairs (frame_id, left, right)."""

    frame_id: int
    left: Any
    right: Any


class OnDemandTracking:
    """See the module docstring. `stereo`: a SimStereoPair; `rig()`: the calibrated rig in use; `carry`: a
    rotary platform's motion from its encoder (`RotaryPlatform.carry`), for a stall that moves; `scene`: what
    a tip is measured by ("lab" its hole, "parlour" its rounded end: core/vision/tip_tracking.py)."""

    def __init__(self, stereo: Any, rig: Any, clock: Any, *, period_s: float = 1.0 / 15.0, latency_s: float = 0.08,
                 search_radius_px: float = 10.0, lost_limit_s: float = 0.5,
                 wanted: Callable[[], bool] | None = None,
                 carry: Callable[..., NDArray[np.float64]] | None = None, scene: str = "lab") -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: expected a camera period > 0 s, got {period_s!r}")
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency_s: expected a latency >= 0 s, got {latency_s!r}")
        self.stereo, self.clock, self.wanted = stereo, clock, wanted
        self.period_s, self.latency_s = float(period_s), float(latency_s)
        self.live = LiveTracking(None, rig if callable(rig) else (lambda: rig), clock,
                                 search_radius_px=search_radius_px, lost_limit_s=lost_limit_s, carry=carry,
                                 scene=scene)
        self._next_s = math.inf
        self._frame_id = FRAME_ID_BASE
        self._pending: list[tuple[float, tuple[NDArray[np.float64], float, NDArray[np.float64]]]] = []   # (ready at, sample)
        self._ready: tuple[NDArray[np.float64], float, NDArray[np.float64]] | None = None
        self.pairs_rendered = 0
        self.camera_faults: list[tuple[float, str]] = []   # (clock s, the camera's error) per instant lost
        # (t, tips, measured, views, σ per axis)
        self.pairs: list[tuple[float, NDArray[np.float64], NDArray[np.bool_], list[str], NDArray[np.float64]]] = []
        self._lock = threading.Lock()

    def follow(self, tips_robot_mm: ArrayLike, covariances_mm2: ArrayLike, time_s: float, cow: str | None = None) -> None:
        """Start from a selection made on the instant `time_s` (as the console's `/selection` does)."""
        with self._lock:
            self.live.follow(tips_robot_mm, covariances_mm2, float(time_s), self._frame_id, cow)
            self._next_s = float(time_s) + self.period_s
            self._pending.clear()
            self._ready = None

    def watch(self) -> tuple[NDArray[np.float64], float, NDArray[np.float64]] | None:
        """The executor's teat watch: the newest estimate old enough to exist (module docstring)."""
        with self._lock:  # the follower and the executor's checks read from their own threads
            return self._watch()

    def _watch(self) -> tuple[NDArray[np.float64], float, NDArray[np.float64]] | None:
        now = self.clock.now_s()
        wanted = self.wanted is None or self.wanted()
        if now >= self._next_s and self.live.following and wanted:
            # an instant at the call (a reader slower than the
            # cameras skips instants, as the console's tracker skips frames)
            t = now
            self._next_s = t + self.period_s
            self._frame_id += 1
            try:
                pair = RenderedPair(self._frame_id, *self.stereo.render_pair_at(self._frame_id, t))
            except DeviceError as error:  # the instant is lost; the tracker predicts across it
                message = f"{type(error).__name__}: {error}"
                self.camera_faults.append((t, message))
                self.live.note_camera_fault(message)
                return self._deliver(self.clock.now_s(), wanted)
            self.pairs_rendered += 1
            tracked = self.live.measure(pair)
            if tracked is not None:
                # what each pair gave (a bench scores it against the truth; nothing here reads it)
                self.pairs.append((t, tracked.tips_mm.copy(), tracked.measured.copy(), list(tracked.views),
                                   tracked.sigma_mm.copy()))
            if tracked is not None:
                sample = self.live.watch()
                if sample is not None and sample[1] == t:
                    self._pending.append((t + self.latency_s, sample))
        return self._deliver(now, wanted)

    def _deliver(self, now: float, wanted: bool) -> tuple[NDArray[np.float64], float, NDArray[np.float64]] | None:
        """The newest estimate past its latency; CamerasLostError once the cameras count as lost (only while
        a decision wants instants: none are taken otherwise)."""
        lost = self.live.cameras_lost() if wanted else None
        if lost is not None:
            raise CamerasLostError("cameras", lost)
        while self._pending and self._pending[0][0] <= now:
            self._ready = self._pending.pop(0)[1]
        return self._ready

    def as_json(self) -> dict[str, Any]:
        return self.live.as_json() | {"pairs_rendered": self.pairs_rendered}
