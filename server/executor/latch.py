"""The E-stop latch: one object says whether anything may move, and who stopped it.

One latch per console, shared by everyone who stops or asks: the executor (an E-stop, a fault it
cannot recover from), its `SendGate` (nothing is sent while it is latched), and the API's
`Services` (the E-stop button, the state page). It is latched by the first source and stays so,
whoever else presses, until `clear()` (the executor's `reset()`, once the cause is gone).

The stop path must never wait behind anything — a planner holding the executor's lock, a send on
the wire — so `latch()` takes no lock: the first source goes into a one-slot dict with
`setdefault`, which is atomic (one bytecode under the GIL; a per-object lock in free-threaded
Python that no caller can hold), and the event is set after it. `wait()` is for threads that
sleep until a stop.
"""

from __future__ import annotations

import threading
import time
from typing import Any

__all__ = ["EstopLatch"]

_SLOT = 0


class _Latched:
    """Who latched it, and when (wall time: for the operator's record, never for a decision)."""

    __slots__ = ("source", "at_wall_s")

    def __init__(self, source: str) -> None:
        self.source = source
        self.at_wall_s = time.time()  # wall time: for the operator's record


class EstopLatch:
    """latch(source) -> True if this call latched it; source / is_latched / at_wall_s; clear(); wait()."""

    def __init__(self, *, event: Any = None) -> None:
        """`event`: the clock's event to signal waiters with (a threading.Event when None)."""
        self._slot: dict[int, _Latched] = {}
        self._event = event if event is not None else threading.Event()

    def latch(self, source: str) -> bool:
        """Latch with `source` unless already latched (the first source is kept). Never blocks."""
        mine = _Latched(str(source))
        won = self._slot.setdefault(_SLOT, mine) is mine
        self._event.set()
        return won

    @property
    def source(self) -> str | None:
        """Who latched it (e.g. "api", "estop input", "fault: ..."), None when clear."""
        held = self._slot.get(_SLOT)
        return None if held is None else held.source

    @property
    def is_latched(self) -> bool:
        return _SLOT in self._slot

    @property
    def at_wall_s(self) -> float | None:
        """time.time() when it was latched (None when clear)."""
        held = self._slot.get(_SLOT)
        return None if held is None else held.at_wall_s

    @property
    def is_fault(self) -> bool:
        """Latched by a fault the executor could not recover from (its source starts with "fault")."""
        source = self.source
        return source is not None and source.startswith("fault")

    def clear(self) -> str | None:
        """Unlatch; returns the source that had latched it (None if it was clear)."""
        held = self._slot.pop(_SLOT, None)
        self._event.clear()
        if _SLOT in self._slot:  # latched again between the pop and the clear: waiters must still see it
            self._event.set()
        return None if held is None else held.source

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until latched (True) or `timeout_s` passed (False; the event's clock seconds)."""
        return self._event.wait(timeout_s)

    def __repr__(self) -> str:
        return f"EstopLatch({self.source!r})" if self.is_latched else "EstopLatch(clear)"
