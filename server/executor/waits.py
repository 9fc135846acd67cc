"""Every wait, deadline and time reading of the executor, in one place.

Each method says which time it is in:
- clock: the lab's clock (`lab.clock`, simulated time in simulation) — what the plans are made in;
- wall: the host's time (`time.monotonic`, `time.sleep`, `threading` timeouts) — poll periods,
  step deadlines' link margins, thread joins;
- measured: `time.perf_counter` / `time.process_time` — costs measured on the host (planning, a
  send's round trip, the E-stop's latency) for reports, and today also for a few decisions (the
  planning cost × clock speed that moves a rotary plan's start, a link's wall time × speed that
  sets the arm follower's lead).

The executor's modules do not call `time.*` or `threading.Event().wait` themselves: they ask
`Waits`, so that moving the executor to another clock is a change to this file. (The E-stop's
own stamps in estop.py and the send gate's condition wait stay where they are: they measure and
guard the stop path.)
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Waits"]


class Waits:
    def __init__(self, clock: Any) -> None:
        self.clock = clock

    # -- clock time ----------------------------------------------------------------------

    def now_s(self) -> float:
        """Clock seconds now."""
        return self.clock.now_s()

    def real_seconds(self, clock_s: float) -> float:
        """Wall seconds that `clock_s` clock seconds take."""
        return self.clock.real_seconds(clock_s)

    def speed(self) -> float:
        """Clock seconds per wall second (inf for a clock that does not run on its own)."""
        real = self.clock.real_seconds(1.0)
        return 1.0 / real if real > 0 else math.inf

    def sleep_until_clock(self, t_s: float, check: Callable[[], None], *, poll_wall_s: float = 0.001) -> None:
        """Until clock time `t_s`: `check()` (it raises to stop waiting), then sleep `poll_wall_s` wall seconds."""
        while self.clock.now_s() < t_s:
            check()
            time.sleep(poll_wall_s)

    def sleep_clock(self, duration_s: float, cancelled: Callable[[], bool], on_cancel: Callable[[], BaseException],
                    *, tick_wall_s: float) -> None:
        """Let `duration_s` clock seconds pass, in wall sleeps of at most `tick_wall_s` (at least 0.5 ms);
        raises `on_cancel()` once `cancelled()`."""
        end = self.clock.now_s() + float(duration_s)
        while True:
            remaining = end - self.clock.now_s()
            if remaining <= 0:
                return
            if cancelled():
                raise on_cancel()
            time.sleep(min(tick_wall_s, max(self.clock.real_seconds(remaining), 0.0005)))

    def wait_event_clock(self, event: threading.Event, duration_s: float, *, min_wall_s: float = 0.0005) -> bool:
        """Wait on `event` for `duration_s` clock seconds (at least `min_wall_s` wall seconds); True if set."""
        return event.wait(max(self.clock.real_seconds(duration_s), min_wall_s))

    def step_deadline(self, duration_s: float, *, margin_wall_s: float = 3.0) -> float:
        """Wall deadline (monotonic) for a step planned to take `duration_s` clock seconds: twice that
        plus 2 s of clock time, plus `margin_wall_s` of wall time for the links (and a loaded host)."""
        return time.monotonic() + self.clock.real_seconds(2.0 * float(duration_s) + 2.0) + margin_wall_s

    # -- wall time -----------------------------------------------------------------------

    def wall_now(self) -> float:
        """Wall seconds (monotonic): for poll periods."""
        return time.monotonic()

    def wall_deadline(self, timeout_s: float) -> float:
        """A wall deadline `timeout_s` wall seconds from now (monotonic)."""
        return time.monotonic() + timeout_s

    def wall_before(self, deadline: float) -> bool:
        """Still before the wall deadline."""
        return time.monotonic() < deadline

    def wall_past(self, deadline: float) -> bool:
        """The wall deadline has passed."""
        return time.monotonic() > deadline

    def wall_left(self, deadline: float) -> float:
        """Wall seconds to the deadline, never negative."""
        return max(0.0, deadline - time.monotonic())

    def sleep_wall(self, duration_s: float) -> None:
        time.sleep(duration_s)

    def wait_event_wall(self, event: threading.Event, timeout_s: float | None) -> bool:
        return event.wait(timeout_s)

    def join_wall(self, thread: threading.Thread, timeout_s: float | None) -> None:
        thread.join(timeout_s)

    def wait_barrier_until(self, barrier: threading.Barrier, deadline: float) -> None:
        """Wait at `barrier` until the wall deadline (a broken barrier is not an error here)."""
        try:
            barrier.wait(max(0.0, deadline - time.monotonic()))
        except threading.BrokenBarrierError:
            pass

    # -- measured (host) time --------------------------------------------------------------

    def perf_s(self) -> float:
        """time.perf_counter(): to measure a host cost (planning, a send)."""
        return time.perf_counter()

    def cpu_s(self) -> float:
        """time.process_time(): this process's CPU seconds."""
        return time.process_time()

    def wall_time(self) -> float:
        """time.time(): the epoch timestamp put in events."""
        return time.time()

    # -- primitives ------------------------------------------------------------------------

    def event(self) -> threading.Event:
        return threading.Event()

    def rlock(self) -> Any:
        return threading.RLock()

    def thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> threading.Thread:
        """A daemon thread, not started."""
        return threading.Thread(target=target, args=args, name=name, daemon=True)

    def start_thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> threading.Thread:
        """A daemon thread, started."""
        thread = self.thread(target, name=name, args=args)
        thread.start()
        return thread
