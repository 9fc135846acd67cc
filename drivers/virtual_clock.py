"""A discrete-event clock: time moves only when every participant waits, straight to the next wake-up.

Participants are the threads that model the system — the executor's job and step threads, the
drivers' reader threads, a bench's own thread. They are started with `clock.start_thread(...)` or
join with `with clock.participate():`. Exactly one participant runs at a time: it holds the
clock's token until it waits on the clock (`sleep_s`, an `event()`'s wait, a contended `lock()`),
which hands the token to the next runnable participant in a fixed order (first woken, first run;
ties by the order the waits began). When none is runnable, time jumps to the earliest deadline.
So a run depends on the seed and the code, never on how busy the host is or how fast it is.

The rules that keep it so (and keep it from freezing):
- a participant blocks only through the clock: its events, locks and threads (`join`), never on a
  bare `threading.Event`, `queue.get` or `thread.join`. A plain lock is fine when it is never held
  across a clock wait (twins' locks, a dict's lock); one held across a wait must be `clock.lock()`.
- a thread that is not a participant (an HTTP handler, a test's main thread) may call everything:
  its waits are woken like any other, it just is not waited for, so what it does lands at whatever
  clock time it happens to run. Whatever must happen at a known clock time runs in a participant.
- `sleep_s(0)` yields the token to the other participants runnable at the same instant.

`stalled_report()` says who holds the token and what the others wait on, for a run that froze
because a participant blocked outside the clock.
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from drivers.clock import Clock

INF = math.inf


class _Waiter:
    """One blocked wait: of a participant (which then needs the token back) or of another thread."""

    __slots__ = ("name", "participant", "active", "woken", "generation", "what", "cond")

    def __init__(self, name: str, lock: Any, *, participant: bool) -> None:
        self.name = name
        self.cond = threading.Condition(lock)  # its own, on the clock's lock: a hand-over wakes one thread
        self.participant = participant
        self.active = False
        self.woken = False
        self.generation = 0
        self.what = ""


class _Channel:
    """Something waiters wait on (an event, a lock, a port's input); `_wake_all` wakes them."""

    def __init__(self, clock: VirtualClock) -> None:
        self._clock = clock
        self._waiters: list[_Waiter] = []

    def _wake_all(self) -> None:  # clock lock held
        for waiter in self._waiters:
            self._clock._wake(waiter)


class VirtualEvent(_Channel):
    """threading.Event on the virtual clock."""

    def __init__(self, clock: VirtualClock) -> None:
        super().__init__(clock)
        self._flag = False

    def set(self) -> None:
        with self._clock._cv:
            if not self._flag:
                self._flag = True
                self._wake_all()

    def set_at(self, t_s: float) -> None:
        """Set the event at clock time `t_s` (now, if that has passed): a waiter wakes then and not
        before, with no thread of its own spent on waiting for it."""
        with self._clock._cv:
            if t_s <= self._clock._now:
                if not self._flag:
                    self._flag = True
                    self._wake_all()
            else:
                self._clock._schedule_set(self, float(t_s))

    def _fire(self) -> None:  # clock lock held: a set_at come due
        if not self._flag:
            self._flag = True
            self._wake_all()

    def clear(self) -> None:
        with self._clock._cv:
            self._flag = False

    def is_set(self) -> bool:
        return self._flag

    def wait(self, timeout_s: float | None = None) -> bool:
        clock = self._clock
        with clock._cv:
            deadline = INF if timeout_s is None else clock._now + max(0.0, float(timeout_s))
            return clock._block(self, lambda: self._flag, deadline, "event")


class _TimedSet:
    """A pending `VirtualEvent.set_at`, kept in the clock's heap of deadlines like a sleeper."""

    __slots__ = ("event", "active", "woken", "generation", "participant", "name")

    def __init__(self, event: VirtualEvent) -> None:
        self.event = event
        self.active, self.woken, self.generation, self.participant = True, False, 0, False
        self.name = "set_at"


class VirtualLock(_Channel):
    """threading.Lock / RLock on the virtual clock: a contended acquire waits as a clock wait."""

    def __init__(self, clock: VirtualClock, *, reentrant: bool) -> None:
        super().__init__(clock)
        self._reentrant = reentrant
        self._owner: int | None = None
        self._count = 0

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        clock, me = self._clock, threading.get_ident()
        with clock._cv:
            if self._owner == me and self._reentrant:
                self._count += 1
                return True
            if self._owner is not None:
                if not blocking:
                    return False
                deadline = INF if timeout is None or timeout < 0 else clock._now + float(timeout)
                if not clock._block(self, lambda: self._owner is None, deadline, "lock"):
                    return False
            self._owner, self._count = me, 1
            return True

    def release(self) -> None:
        with self._clock._cv:
            if self._owner != threading.get_ident():
                raise RuntimeError("release of a lock this thread does not hold")
            self._count -= 1
            if self._count == 0:
                self._owner = None
                self._wake_all()

    def locked(self) -> bool:
        return self._owner is not None

    def _release_all(self) -> int:
        """Let go however deep it is held (for a condition's wait); the depth, to restore."""
        with self._clock._cv:
            if self._owner != threading.get_ident():
                raise RuntimeError("wait on a condition whose lock this thread does not hold")
            depth, self._owner, self._count = self._count, None, 0
            self._wake_all()
            return depth

    def _reacquire(self, depth: int) -> None:
        self.acquire()
        self._count = depth

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, *exc_info: object) -> None:
        self.release()


class VirtualCondition(_Channel):
    """threading.Condition on the virtual clock, over a VirtualLock (an rlock when none is given)."""

    def __init__(self, clock: VirtualClock, lock: VirtualLock | None = None) -> None:
        super().__init__(clock)
        if lock is not None and not isinstance(lock, VirtualLock):
            raise TypeError("a VirtualCondition needs the virtual clock's own lock (clock.lock() or clock.rlock())")
        self._lock = lock if lock is not None else VirtualLock(clock, reentrant=True)
        self._generation = 0

    def acquire(self, *args: Any) -> bool:
        return self._lock.acquire(*args)

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> bool:
        return self._lock.acquire()

    def __exit__(self, *exc_info: object) -> None:
        self._lock.release()

    def wait(self, timeout_s: float | None = None) -> bool:
        clock = self._clock
        generation = self._generation
        depth = self._lock._release_all()
        try:
            with clock._cv:
                deadline = INF if timeout_s is None else clock._now + max(0.0, float(timeout_s))
                return clock._block(self, lambda: self._generation != generation, deadline, "condition")
        finally:
            self._lock._reacquire(depth)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float | None = None) -> bool:
        deadline = None if timeout_s is None else self._clock.now_s() + timeout_s
        while not predicate():
            remaining = None if deadline is None else deadline - self._clock.now_s()
            if remaining is not None and remaining <= 0:
                return predicate()
            self.wait(remaining)
        return True

    def notify_all(self) -> None:
        with self._clock._cv:
            self._generation += 1
            self._wake_all()

    notify = notify_all  # waking every waiter is allowed (they re-check), and simpler


class VirtualThread:
    """A participant thread: counted by the clock from `start` until its target returns."""

    def __init__(self, clock: VirtualClock, target: Callable[..., Any], name: str, args: tuple) -> None:
        self._clock = clock
        self.name = name
        self._done = VirtualEvent(clock)
        self._me = _Waiter(name, clock._lock, participant=True)
        self._thread = threading.Thread(target=self._body, args=(target, args), name=name, daemon=True)

    def start(self) -> None:
        self._clock._enlist(self._me)
        self._thread.start()

    def _body(self, target: Callable[..., Any], args: tuple) -> None:
        clock = self._clock
        clock._local.me = self._me
        with clock._cv:
            clock._await_token(self._me)
        try:
            target(*args)
        finally:
            self._done.set()
            clock._leave(self._me)

    def join(self, timeout_s: float | None = None) -> None:
        self._done.wait(timeout_s)

    def is_alive(self) -> bool:
        return not self._done.is_set()

    def is_current(self) -> bool:
        return self._thread is threading.current_thread()


class VirtualClock(Clock):
    """Discrete-event clock time for simulation: see the module docstring for the rules."""

    is_virtual = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)  # `with self._cv` holds the clock's lock
        self._now = float(start_s)
        self._order = itertools.count()
        self._sleepers: list[tuple[float, int, int, _Waiter]] = []
        self._runnable: deque[_Waiter] = deque()
        self._holder: _Waiter | None = None
        self._participants: list[_Waiter] = []
        self._local = threading.local()
        self.handoffs = 0      # token hand-overs so far (a measure of the simulation's own cost)
        self.advances = 0      # jumps of time so far

    # -- the Clock interface -----------------------------------------------------------------

    def now_s(self) -> float:
        return self._now

    def sleep_s(self, duration_s: float) -> None:
        with self._cv:
            if duration_s > 0:
                self._block(None, lambda: False, self._now + float(duration_s), "sleep")
            else:
                self._yield()

    def sleep_until(self, t_s: float) -> None:
        self.sleep_s(t_s - self._now)

    def real_seconds(self, sim_seconds: float) -> float:
        return 0.0

    def link_clock(self) -> VirtualClock:
        return self  # twins on a virtual clock answer in-process, in clock time

    def event(self) -> VirtualEvent:
        return VirtualEvent(self)

    def lock(self) -> VirtualLock:
        return VirtualLock(self, reentrant=False)

    def rlock(self) -> VirtualLock:
        return VirtualLock(self, reentrant=True)

    def condition(self, lock: VirtualLock | None = None) -> VirtualCondition:
        return VirtualCondition(self, lock)

    def start_thread(self, target: Callable[..., Any], *, name: str, args: tuple = ()) -> VirtualThread:
        thread = VirtualThread(self, target, name, args)
        thread.start()
        return thread

    @contextmanager
    def participate(self, name: str | None = None) -> Iterator[None]:
        """Make the calling thread a participant for the block (a bench's or a test's main thread)."""
        if getattr(self._local, "me", None) is not None:
            yield
            return
        me = _Waiter(name or threading.current_thread().name, self._lock, participant=True)
        self._enlist(me)
        self._local.me = me
        with self._cv:
            self._await_token(me)
        try:
            yield
        finally:
            self._local.me = None
            self._leave(me)

    def is_participant(self) -> bool:
        return getattr(self._local, "me", None) is not None

    # -- scheduling (all with self._cv held) ---------------------------------------------------

    def _enlist(self, me: _Waiter) -> None:
        with self._cv:
            self._participants.append(me)
            me.active, me.woken = True, True  # runnable from the start, in enlisting order
            self._runnable.append(me)
            if self._holder is None:
                self._dispatch()

    def _leave(self, me: _Waiter) -> None:
        with self._cv:
            self._participants.remove(me)
            me.active = False
            if self._holder is me:
                self._holder = None
                self._dispatch()

    def _await_token(self, me: _Waiter) -> None:
        while self._holder is not me:
            me.cond.wait()
        me.active, me.woken = False, False

    def _block(self, channel: _Channel | None, ready: Callable[[], bool], deadline: float, what: str) -> bool:
        """Wait until `ready()` (re-checked whenever `channel` wakes us) or clock time ≥ `deadline`."""
        if ready():
            return True
        if self._now >= deadline:
            return False
        me: _Waiter | None = getattr(self._local, "me", None)
        waiter = me if me is not None else _Waiter(threading.current_thread().name, self._lock, participant=False)
        waiter.generation += 1
        waiter.active, waiter.woken, waiter.what = True, False, what
        if channel is not None:
            channel._waiters.append(waiter)
        if deadline < INF:
            heapq.heappush(self._sleepers, (deadline, next(self._order), waiter.generation, waiter))
        try:
            while True:
                if me is not None:
                    self._holder = None
                    self._dispatch()
                    self._await_token(me)
                    waiter.active = True
                else:
                    while not waiter.woken:
                        if self._holder is None:
                            self._dispatch()
                        if not waiter.woken:
                            waiter.cond.wait()
                if ready():
                    return True
                if self._now >= deadline:
                    return False
                waiter.woken = False  # woken, but another got there first (a lock): wait again
        finally:
            waiter.active = False
            waiter.what = ""
            if channel is not None:
                channel._waiters.remove(waiter)

    def _yield(self) -> None:
        me: _Waiter | None = getattr(self._local, "me", None)
        if me is None or not self._runnable:
            return
        me.active, me.woken = True, True
        self._runnable.append(me)
        self._holder = None
        self._dispatch()
        self._await_token(me)

    def _schedule_set(self, event: VirtualEvent, t_s: float) -> None:
        heapq.heappush(self._sleepers, (t_s, next(self._order), 0, _TimedSet(event)))

    def _wake(self, waiter: _Waiter | _TimedSet) -> None:
        if not waiter.active or waiter.woken:
            return
        if isinstance(waiter, _TimedSet):
            waiter.active = False
            waiter.event._fire()
            return
        waiter.woken = True
        if waiter.participant:
            self._runnable.append(waiter)
            if self._holder is None:
                self._dispatch()
        else:
            waiter.cond.notify()

    def _dispatch(self) -> None:
        """With no holder: give the token to the first runnable participant, advancing time if none is."""
        while self._holder is None:
            if self._runnable:
                self._holder = self._runnable.popleft()
                self.handoffs += 1
                self._holder.cond.notify()
                return
            if not self._advance():
                return

    def _advance(self) -> bool:
        """Jump to the earliest pending deadline and wake everyone due then; False when none is pending."""
        sleepers = self._sleepers
        while sleepers and not self._due(sleepers[0]):
            heapq.heappop(sleepers)
        if not sleepers:
            return False
        self._now = max(self._now, sleepers[0][0])
        self.advances += 1
        while sleepers and sleepers[0][0] <= self._now:
            entry = heapq.heappop(sleepers)
            if self._due(entry):
                self._wake(entry[3])
        return True

    @staticmethod
    def _due(entry: tuple[float, int, int, _Waiter]) -> bool:
        _, _, generation, waiter = entry
        return waiter.active and not waiter.woken and waiter.generation == generation

    # -- diagnosis -----------------------------------------------------------------------------

    def stalled_report(self) -> str:
        """Who holds the token, who is runnable, who waits on what: for a run that stopped moving."""
        with self._cv:
            lines = [f"virtual clock at {self._now:.6f} s, {len(self._participants)} participant(s), "
                     f"{self.handoffs} handoffs, {self.advances} advances",
                     f"holder: {self._holder.name if self._holder else None}",
                     f"runnable: {[w.name for w in self._runnable]}"]
            lines += [f"  {w.name}: {'waiting on ' + w.what if w.what else 'running or blocked outside the clock'}"
                      for w in self._participants]
        frames = sys._current_frames()  # noqa: SLF001 - diagnosis only
        for thread in threading.enumerate():
            if thread.ident in frames and any(w.name == thread.name for w in self._participants):
                lines.append(f"--- {thread.name}\n" + "".join(traceback.format_stack(frames[thread.ident])[-6:]))
        return "\n".join(lines)


def wall_seconds_since(started_perf_s: float) -> float:
    """Wall time for reports (never for a decision)."""
    return time.perf_counter() - started_perf_s


__all__ = ["VirtualClock", "VirtualCondition", "VirtualEvent", "VirtualLock", "VirtualThread"]
