"""Every wait, deadline and time reading of the executor, in one place — all on the lab's clock.

The executor decides in clock time only (`lab.clock`: host time on hardware and in `make run`,
a VirtualClock in the tests and benches, drivers/virtual_clock.py): its sleeps, step deadlines,
joins and events are the clock's, so on a virtual clock a job runs the same on a quiet or a busy
host. Wall time is read here for reports only (`perf_s`, `cpu_s`, `wall_time`): the cost of a
planning call, the follower's CPU share, an event's epoch stamp — never for a decision.

The executor's modules do not call `time.*` or `threading`'s blocking primitives themselves: they
ask `Waits`, whose primitives (`event`, `rlock`, `condition`, `thread`, `barrier`) are the clock's,
so that every participant blocks through the clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from drivers.clock import ClockBarrier

__all__ = ["Waits"]


class Waits:
    def __init__(self, clock: Any) -> None:
        self.clock = clock

    # -- clock time ----------------------------------------------------------------------

    def now_s(self) -> float:
        """Clock seconds now."""
        return self.clock.now_s()

    def sleep_s(self, duration_s: float) -> None:
        """Let `duration_s` clock seconds pass (0 or less: let the others due now run first)."""
        self.clock.sleep_s(duration_s)

    def sleep_until(self, t_s: float, check: Callable[[], None], *, poll_s: float = 0.001) -> None:
        """Until clock time `t_s`: `check()` (it raises to stop waiting) every `poll_s` clock seconds."""
        while True:
            check()
            remaining = t_s - self.clock.now_s()
            if remaining <= 0:
                return
            self.clock.sleep_s(min(poll_s, remaining))

    def sleep_cancellable(self, duration_s: float, cancelled: Callable[[], bool],
                          on_cancel: Callable[[], BaseException], *, tick_s: float) -> None:
        """Let `duration_s` clock seconds pass, looking at `cancelled()` every `tick_s`; raises `on_cancel()`."""
        end = self.clock.now_s() + float(duration_s)
        while True:
            remaining = end - self.clock.now_s()
            if remaining <= 0:
                return
            if cancelled():
                raise on_cancel()
            self.clock.sleep_s(min(tick_s, remaining))

    def wait_event(self, event: Any, timeout_s: float | None) -> bool:
        """Wait on one of this clock's events for `timeout_s` clock seconds (None: for ever); True if set."""
        return event.wait(None if timeout_s is None else max(0.0, timeout_s))

    def deadline(self, timeout_s: float) -> float:
        """The clock time `timeout_s` from now."""
        return self.clock.now_s() + timeout_s

    def step_deadline(self, duration_s: float, *, margin_s: float = 3.0) -> float:
        """Deadline (clock time) for a step planned to take `duration_s`: twice that plus 2 s, plus
        `margin_s` for the links (a device that answers slower than its timeout is a fault anyway)."""
        return self.clock.now_s() + 2.0 * float(duration_s) + 2.0 + margin_s

    def before(self, deadline: float) -> bool:
        return self.clock.now_s() < deadline

    def past(self, deadline: float) -> bool:
        return self.clock.now_s() > deadline

    def left(self, deadline: float) -> float:
        """Clock seconds to the deadline, never negative."""
        return max(0.0, deadline - self.clock.now_s())

    def join(self, thread: Any, timeout_s: float | None) -> None:
        thread.join(timeout_s)

    def wait_barrier_until(self, barrier: ClockBarrier, deadline: float) -> None:
        """Wait at `barrier` until the clock deadline (a broken barrier is not an error here)."""
        try:
            barrier.wait(self.left(deadline))
        except threading.BrokenBarrierError:
            pass

    # -- measured (host) time, for reports only --------------------------------------------

    def perf_s(self) -> float:
        """Host seconds, to measure a cost for a report (planning, the follower's CPU share)."""
        return time.perf_counter()  # wall time: a measured cost, reported, never decides

    def cpu_s(self) -> float:
        """This process's CPU seconds (for the follower's CPU share)."""
        return time.process_time()

    def wall_time(self) -> float:
        """The epoch timestamp put in events (when it happened, for a person)."""
        return time.time()  # wall time: an event's timestamp for the record

    # -- primitives (the clock's, so a wait in them is a clock wait) -------------------------

    def event(self) -> Any:
        return self.clock.event()

    def lock(self) -> Any:
        return self.clock.lock()

    def rlock(self) -> Any:
        return self.clock.rlock()

    def condition(self, lock: Any = None) -> Any:
        return self.clock.condition(lock)

    def barrier(self, parties: int, *, action: Callable[[], Any] | None = None) -> ClockBarrier:
        return ClockBarrier(self.clock, parties, action=action)

    def thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> _LazyThread:
        """A thread of the clock, not started (`start()` starts it)."""
        return _LazyThread(self.clock, target, name, args)

    def start_thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> Any:
        """A thread of the clock, started."""
        return self.clock.start_thread(target, name=name, args=args)


class _LazyThread:
    """A clock thread made now and started later (the plan runner registers a step before it starts it)."""

    def __init__(self, clock: Any, target: Callable[..., Any], name: str, args: tuple) -> None:
        self._clock, self._target, self.name, self._args = clock, target, name, args
        self._thread: Any = None

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError(f"thread {self.name!r} started twice")
        self._thread = self._clock.start_thread(self._target, name=self.name, args=self._args)

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def is_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def is_current(self) -> bool:
        return self._thread is not None and self._thread.is_current()
