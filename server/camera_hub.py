"""One grabber thread for both cameras; a bounded buffer of recent frame pairs; shared JPEGs.

The thesis's 'Grab and Snap' VI (§3.2.3) grabbed both cameras in one loop and froze them on
'Snap'. Here a background thread calls `stereo.read_pair()` as fast as the cameras deliver and
keeps the last `capacity` pairs keyed by frame id, so a selection can name the exact pair it was
clicked on. Every pair is JPEG-encoded at most once per side, lazily, and the bytes are shared by
all clients (the MJPEG streams, frame.jpg, the WebSocket).

Freeze pins one pair: while frozen, streams and `latest()` give that pair (both feeds stop on
the same frame id) and it cannot fall out of the buffer, though grabbing goes on.

Back-pressure lives in the consumers (routers/cameras.py): each client waits for "a newer frame
than the one I sent" and then takes the newest, so a slow client skips frames and nothing queues.

Grabbing only while someone looks (`idle_after_s`): every consumer's call (a stream's next frame,
`latest()`, `get()`, the live tracker's `newest_after()`, `wait_for_frame()`) says "frames are
wanted" for the next `idle_after_s` wall seconds; with no such call for that long the grabber
stops reading the cameras (in simulation: stops rendering) until the next one. The last pair
stays buffered, so a late caller gets it at once and fresh ones follow. `peek_latest()` is for
the state monitor: it looks without asking for frames.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from drivers.camera import Frame

__all__ = ["FramePair", "CameraHub", "SIDES", "FrameNotBufferedError"]

SIDES = ("left", "right")
log = logging.getLogger(__name__)


class FrameNotBufferedError(LookupError):
    """The frame id is not (or no longer) in the recent-frames buffer."""


@dataclass(eq=False)
class FramePair:
    frame_id: int
    left: Frame
    right: Frame
    grabbed_monotonic_s: float
    _encoded: dict[tuple[str, str], bytes] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def frame(self, side: str) -> Frame:
        return self.left if side == "left" else self.right

    def encoded(self, side: str, fmt: str = "jpg", *, quality: int = 80) -> bytes:
        """The image of `side` as JPEG or PNG bytes, encoded once and cached (thread safe)."""
        key = (side, fmt)
        data = self._encoded.get(key)
        if data is not None:
            return data
        with self._lock:
            data = self._encoded.get(key)
            if data is None:
                image = self.frame(side).image
                if fmt == "jpg":
                    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
                else:
                    ok, buffer = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    raise RuntimeError(f"could not encode the {side} frame {self.frame_id} as {fmt}")
                data = buffer.tobytes()
                self._encoded[key] = data
        return data


class CameraHub:
    """Grabs `stereo.read_pair()` in a thread into a bounded buffer; see the module docstring."""

    def __init__(self, stereo: Any, *, capacity: int = 32, jpeg_quality: int = 80,
                 on_fault: Any = None, min_period_s: float = 0.0, idle_after_s: float | None = None) -> None:
        if capacity < 2:
            raise ValueError(f"capacity: at least 2 frame pairs, got {capacity}")
        self.stereo = stereo
        self.capacity = int(capacity)
        self.jpeg_quality = int(jpeg_quality)
        self.on_fault = on_fault
        self.min_period_s = float(min_period_s)
        self._buffer: OrderedDict[int, FramePair] = OrderedDict()
        self._lock = threading.Lock()
        self._frozen: FramePair | None = None
        self._new_frame = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        self.grabbed = 0
        self.errors = 0
        self.last_error: str | None = None
        self._grab_times: list[float] = []
        if idle_after_s is not None and not idle_after_s > 0:
            raise ValueError(f"idle_after_s: must be > 0 (or None: always grab), got {idle_after_s!r}")
        self.idle_after_s = idle_after_s
        self._wanted_until = -float("inf")   # wall time (monotonic) until which frames are wanted
        self._wanted = threading.Event()     # set by want(): wakes an idle grabber
        self.idle = False                    # the grabber is waiting for someone to want frames

    # -- lifecycle --------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera-hub", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        with self._lock:
            self._new_frame.notify_all()  # wake newest_after / wait_for_frame waiters
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self._notify()

    def want(self) -> None:
        """Frames are wanted for the next `idle_after_s` seconds (every consumer calls this)."""
        if self.idle_after_s is None:
            return
        self._wanted_until = time.monotonic() + self.idle_after_s  # wall time: how much work to do, not control
        self._wanted.set()

    def _wait_until_wanted(self) -> bool:
        """True at once while frames are wanted; else wait (idle) until they are or the hub stops."""
        if self.idle_after_s is None or time.monotonic() < self._wanted_until:
            return True
        self._wanted.clear()
        if time.monotonic() < self._wanted_until:  # a want() between the check and the clear
            return True
        self.idle = True
        try:
            while not self._stop.is_set() and not self._wanted.wait(1.0):
                pass
        finally:
            self.idle = False
        return not self._stop.is_set()

    def _run(self) -> None:
        backoff_s = 0.1
        while not self._stop.is_set():
            if not self._wait_until_wanted():
                break
            started = time.monotonic()
            try:
                left, right = self.stereo.read_pair()
            except Exception as error:  # noqa: BLE001 - a camera fault must not kill the grabber
                self.errors += 1
                message = f"{type(error).__name__}: {error}"
                repeated = message == self.last_error
                self.last_error = message
                if self.on_fault is not None and not repeated:  # one fault per streak, not one per retry
                    try:
                        self.on_fault("camera", self.last_error)
                    except Exception:  # noqa: BLE001
                        log.exception("camera fault handler failed")
                self._stop.wait(backoff_s)
                backoff_s = min(backoff_s * 2, 2.0)
                continue
            backoff_s = 0.1
            if self.last_error is not None:
                log.info("cameras recovered after: %s", self.last_error)
                self.last_error = None
            self.add(left, right)
            rest_s = self.min_period_s - (time.monotonic() - started)
            if rest_s > 0:
                self._stop.wait(rest_s)

    # -- buffer -----------------------------------------------------------------------------------

    def add(self, left: Frame, right: Frame) -> FramePair:
        """Put a pair in the buffer (the grabber does; tests and benchmarks may too)."""
        pair = FramePair(int(left.frame_id), left, right, time.monotonic())
        with self._lock:
            self._buffer[pair.frame_id] = pair
            self._buffer.move_to_end(pair.frame_id)
            while len(self._buffer) > self.capacity:
                self._buffer.popitem(last=False)
            self.grabbed += 1
            self._grab_times.append(pair.grabbed_monotonic_s)
            del self._grab_times[:-30]
            self._new_frame.notify_all()
        self._notify()
        return pair

    def _notify(self) -> None:
        for loop, event in list(self._waiters):
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:  # that loop is closed
                self._waiters.discard((loop, event))

    def latest(self) -> FramePair | None:
        """The frozen pair if frozen, else the newest grabbed (and frames are wanted: see want())."""
        self.want()
        return self.peek_latest()

    def peek_latest(self) -> FramePair | None:
        """latest() without asking for frames (the state monitor's look)."""
        with self._lock:
            if self._frozen is not None:
                return self._frozen
            if not self._buffer:
                return None
            return next(reversed(self._buffer.values()))

    def get(self, frame_id: int | None) -> FramePair:
        """The pair `frame_id` (None: `latest()`); FrameNotBufferedError if it is gone or never was."""
        self.want()
        if frame_id is None:
            pair = self.latest()
            if pair is None:
                raise FrameNotBufferedError("frame_id: no frame has been grabbed yet; wait for the cameras")
            return pair
        with self._lock:
            if self._frozen is not None and self._frozen.frame_id == frame_id:
                return self._frozen
            pair = self._buffer.get(int(frame_id))
            ids = list(self._buffer)
        if pair is None:
            span = f"{ids[0]}–{ids[-1]}" if ids else "none yet"
            raise FrameNotBufferedError(f"frame_id: frame {frame_id} is not in the recent-frames buffer "
                                        f"(buffered: {span}); freeze the feeds before selecting")
        return pair

    def wait_for_frame(self, timeout_s: float) -> FramePair | None:
        """Block until at least one pair is grabbed (for start-up, tests, the CLI)."""
        self.want()
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not self._buffer and not self._stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._new_frame.wait(remaining)
        return self.latest()

    def newest_grabbed_id(self) -> int | None:
        """The id of the newest pair grabbed (frozen or not), None before the first."""
        with self._lock:
            return next(reversed(self._buffer)) if self._buffer else None

    def newest_after(self, after_id: int | None, timeout_s: float) -> FramePair | None:
        """The newest grabbed pair (frozen or not) once one newer than `after_id` is in; None on timeout
        or stop. For the live tracker: it follows the cameras even while the operator's feeds are frozen."""
        self.want()
        deadline = time.monotonic() + timeout_s  # wall time: the grabber's own pace
        with self._lock:
            while not self._stop.is_set():
                if self._buffer:
                    newest = next(reversed(self._buffer.values()))
                    if after_id is None or newest.frame_id > after_id:
                        return newest
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._new_frame.wait(remaining)
        return None

    def buffered_ids(self) -> list[int]:
        with self._lock:
            return list(self._buffer)

    def fps(self) -> float:
        """Pairs per second over the last 30 grabs (0 while idle: nobody wants frames)."""
        with self._lock:
            times = list(self._grab_times)
        if self.idle or len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    # -- freeze -----------------------------------------------------------------------------------

    @property
    def frozen(self) -> FramePair | None:
        return self._frozen

    def freeze(self, frozen: bool, frame_id: int | None = None) -> FramePair | None:
        """Freeze both feeds on the newest pair (returns it), or unfreeze (returns None). `frame_id`:
        freeze on that buffered pair instead, frozen already or not (FrameNotBufferedError if it is gone)."""
        with self._lock:
            if not frozen:
                self._frozen = None
            elif frame_id is not None:
                pinned = self._frozen if self._frozen is not None and self._frozen.frame_id == frame_id else None
                pair = pinned or self._buffer.get(int(frame_id))
                if pair is None:
                    ids = list(self._buffer)
                    span = f"{ids[0]}–{ids[-1]}" if ids else "none yet"
                    raise FrameNotBufferedError(f"frame_id: frame {frame_id} is not in the recent-frames buffer "
                                                f"(buffered: {span}); freeze on the newest pair instead")
                self._frozen = pair
            elif self._frozen is None:
                if not self._buffer:
                    raise FrameNotBufferedError("frozen: no frame has been grabbed yet; nothing to freeze on")
                self._frozen = next(reversed(self._buffer.values()))
            pair = self._frozen
        self._notify()
        return pair

    # -- async consumers --------------------------------------------------------------------------

    async def next_pair(self, after_id: int | None, *, frozen_sent: bool = False) -> FramePair | None:
        """Wait (asyncio) until the pair to show differs from `after_id`; return the newest.
        Returns None when the hub stops. A slow consumer simply gets the newest pair it has not sent."""
        loop = asyncio.get_running_loop()
        event = asyncio.Event()
        key = (loop, event)
        self._waiters.add(key)
        try:
            while not self._stop.is_set():
                pair = self._to_show()
                if pair is not None and pair.frame_id != after_id:
                    return pair
                event.clear()
                pair = self._to_show()
                if pair is not None and pair.frame_id != after_id:
                    return pair
                try:
                    await asyncio.wait_for(event.wait(), timeout=1.0)
                except TimeoutError:
                    pass
            return None
        finally:
            self._waiters.discard(key)

    def _to_show(self) -> FramePair | None:
        """What a stream shows: the frozen pair (which asks for no new frames: a stream of a frozen feed
        consumes none), else the newest, wanting frames while a stream watches."""
        with self._lock:
            frozen = self._frozen
        return frozen if frozen is not None else self.latest()

    def encode_jpeg(self, pair: FramePair, side: str) -> bytes:
        return pair.encoded(side, "jpg", quality=self.jpeg_quality)


def image_size(pair: FramePair, side: str) -> tuple[int, int]:
    image: np.ndarray = pair.frame(side).image
    return int(image.shape[1]), int(image.shape[0])
