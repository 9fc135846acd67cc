"""The project's one clock: everything that models or waits on device time asks it, never the host.

`Clock` is the interface — `now_s()`, `sleep_s()`, `sleep_until()`, `deadline()`, and the
blocking primitives a control loop needs (`event()`, `lock()`, `rlock()`, `start_thread()`),
each with its timeouts in clock seconds. Two kinds:

- `RealTimeClock(speed)`: clock time = speed × host monotonic time. Hardware and `make run` use
  it (speed 1); a sped-up simulation console uses speed > 1. Its primitives are threading's, with
  timeouts scaled to wall seconds.
- `VirtualClock()` (drivers/virtual_clock.py): discrete-event time for tests and benches. Time
  moves only when every participant thread is waiting, straight to the earliest wake-up, so the
  same seed gives the same run on a quiet or a busy host, as fast as the CPU allows.

`ManualClock` is stepped by a test (`advance_s`); its waits advance it.

Code written against `Clock` behaves the same on all three: a wait is `clock.event().wait(timeout_s)`
or `clock.sleep_s(s)`, a deadline is `clock.deadline(timeout_s)`, a worker is
`clock.start_thread(fn, name=...)`. Wall time may still be measured for reporting
(`time.perf_counter()`), never to decide.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol


class ClockEvent(Protocol):
    """threading.Event's interface, with `wait`'s timeout in clock seconds."""

    def set(self) -> None: ...

    def clear(self) -> None: ...

    def is_set(self) -> bool: ...

    def wait(self, timeout_s: float | None = None) -> bool: ...


class ClockThread(Protocol):
    name: str

    def is_current(self) -> bool: ...

    def join(self, timeout_s: float | None = None) -> None: ...

    def is_alive(self) -> bool: ...


@dataclass(frozen=True)
class Deadline:
    """A point in clock time: `remaining_s()` counts down to it, `expired()` once passed."""

    clock: Clock
    at_s: float

    def remaining_s(self) -> float:
        return self.at_s - self.clock.now_s()

    def expired(self) -> bool:
        return self.clock.now_s() >= self.at_s


class Clock:
    """The interface, with defaults built on `now_s` and `sleep_s` (good enough for ManualClock)."""

    is_virtual = False

    def now_s(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep_s(self, duration_s: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep_until(self, t_s: float) -> None:
        self.sleep_s(t_s - self.now_s())

    def deadline(self, timeout_s: float) -> Deadline:
        return Deadline(self, self.now_s() + float(timeout_s))

    def real_seconds(self, sim_seconds: float) -> float:
        """How many wall seconds a span of clock seconds takes, for a wall-clock API (a socket timeout)."""
        return sim_seconds

    def link_clock(self) -> Clock:
        """The clock a serial link's timing runs on when the devices' time is this clock.

        Host time, except on a VirtualClock (its twins answer in-process, in its time): the bytes
        over a pty or a cable take host time however fast a simulation's clock runs, and a timeout on
        a stepped ManualClock would fire at once or never."""
        return HOST_CLOCK

    def event(self) -> ClockEvent:
        return _PolledEvent(self)

    def lock(self) -> Any:
        return threading.Lock()

    def rlock(self) -> Any:
        return threading.RLock()

    def condition(self, lock: Any = None) -> Any:
        """threading.Condition's interface over `lock` (an rlock() when None), timeouts in clock seconds."""
        return _ScaledCondition(self, lock)

    def start_thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> ClockThread:
        thread = _WallThread(target=target, name=name, args=args, daemon=True, clock=self)
        thread.start()
        return thread

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float, *, poll_s: float = 0.001) -> bool:
        """Poll `predicate` every `poll_s` clock seconds; True once it holds, False at the timeout."""
        deadline = self.deadline(timeout_s)
        while True:
            if predicate():
                return True
            remaining = deadline.remaining_s()
            if remaining <= 0:
                return False
            self.sleep_s(min(poll_s, remaining))


class ClockBarrier:
    """threading.Barrier's wait/abort on a clock's condition (timeouts in clock seconds)."""

    def __init__(self, clock: Clock, parties: int, *, action: Callable[[], Any] | None = None) -> None:
        if parties < 1:
            raise ValueError(f"parties: must be >= 1, got {parties}")
        self._clock = clock
        self._action = action  # run once by the last to arrive, before anyone is let go
        self._cond = clock.condition(clock.rlock())
        self.parties = parties
        self._arrived = 0
        self._broken = False

    def wait(self, timeout_s: float | None = None) -> None:
        with self._cond:
            if self._broken:
                raise threading.BrokenBarrierError
            self._arrived += 1
            if self._arrived >= self.parties:
                try:
                    if self._action is not None:
                        self._action()
                except BaseException:
                    self._broken = True
                    self._cond.notify_all()
                    raise
                self._cond.notify_all()
                return
            deadline = None if timeout_s is None else self._clock.now_s() + timeout_s
            while self._arrived < self.parties and not self._broken:
                remaining = None if deadline is None else deadline - self._clock.now_s()
                if remaining is not None and remaining <= 0:
                    self._broken = True
                    self._cond.notify_all()
                    break
                self._cond.wait(remaining)
            if self._broken:
                raise threading.BrokenBarrierError

    def abort(self) -> None:
        with self._cond:
            self._broken = True
            self._cond.notify_all()


# The name the simulation used before there was one clock for everything.
SimClock = Clock


class RealTimeClock(Clock):
    """Clock time = `speed` × host monotonic time since creation."""

    def __init__(self, speed: float = 1.0) -> None:
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed: must be a finite number > 0, got {speed!r}")
        self.speed = float(speed)
        self._origin = time.monotonic()

    def now_s(self) -> float:
        return (time.monotonic() - self._origin) * self.speed

    def sleep_s(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s / self.speed)

    def real_seconds(self, sim_seconds: float) -> float:
        return sim_seconds / self.speed

    def event(self) -> ClockEvent:
        return _ScaledEvent(self.speed)


class ManualClock(Clock):
    """Time moves only when a test calls `advance_s`; `sleep_s` advances it at once."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._lock = threading.Lock()

    def now_s(self) -> float:
        with self._lock:
            return self._now

    def advance_s(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"duration_s: time cannot go backwards ({duration_s})")
        with self._lock:
            self._now += duration_s

    def sleep_s(self, duration_s: float) -> None:
        self.advance_s(max(0.0, duration_s))

    def real_seconds(self, sim_seconds: float) -> float:
        return 0.0


class _ScaledEvent(threading.Event):
    """A threading.Event whose wait takes clock seconds of a RealTimeClock at `speed`."""

    def __init__(self, speed: float) -> None:
        super().__init__()
        self._speed = speed

    def wait(self, timeout_s: float | None = None) -> bool:  # type: ignore[override]
        return super().wait(None if timeout_s is None else max(0.0, timeout_s) / self._speed)


class _ScaledCondition(threading.Condition):
    """A threading.Condition whose wait takes clock seconds."""

    def __init__(self, clock: Clock, lock: Any = None) -> None:
        super().__init__(lock)
        self._clock = clock

    def wait(self, timeout_s: float | None = None) -> bool:  # type: ignore[override]
        return super().wait(None if timeout_s is None else self._clock.real_seconds(max(0.0, timeout_s)))


class _PolledEvent:
    """An event for clocks without their own primitive: waits by polling the clock (ManualClock)."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._flag = threading.Event()

    def set(self) -> None:
        self._flag.set()

    def clear(self) -> None:
        self._flag.clear()

    def is_set(self) -> bool:
        return self._flag.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        if timeout_s is None:
            return self._flag.wait()
        return self._clock.wait_until(self._flag.is_set, timeout_s)


class _WallThread(threading.Thread):
    """threading.Thread whose join takes clock seconds."""

    def is_current(self) -> bool:
        return self is threading.current_thread()

    def __init__(self, *, clock: Clock, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._clock = clock

    def join(self, timeout_s: float | None = None) -> None:  # type: ignore[override]
        super().join(None if timeout_s is None else self._clock.real_seconds(max(0.0, timeout_s)))


# The host's own time, for a driver built without a clock (hardware, a byte-level test).
HOST_CLOCK = RealTimeClock(1.0)


def make_clock(kind: str = "real", *, speed: float = 1.0) -> Clock:
    """`kind` = "real" (RealTimeClock at `speed`) or "virtual" (VirtualClock): the config's `[sim] clock`."""
    if kind == "real":
        return RealTimeClock(speed)
    if kind == "virtual":
        from drivers.virtual_clock import VirtualClock

        return VirtualClock()
    raise ValueError(f"clock: expected 'real' or 'virtual', got {kind!r}")


__all__ = ["Clock", "ClockBarrier", "ClockEvent", "ClockThread", "Deadline", "HOST_CLOCK", "ManualClock", "RealTimeClock", "SimClock",
           "make_clock"]
