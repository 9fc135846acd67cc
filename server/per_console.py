"""One long-lived helper per console, made on first use and kept as an attribute of the Services
object: the calibration workflow (server/calibration_service.py, `Services.calibration`) and the
experiment runs (server/experiment_runs.py, `Services.experiment_runs`), each of which keeps its own
background runs and their bookkeeping, so there must be exactly one of each per console.

`one_per_console` makes the helper at most once even when two requests ask for it at the same time
(double-checked under a lock of that attribute's own, so making one helper never waits on — or
deadlocks with — making another).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["one_per_console"]

T = TypeVar("T")

_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_LOCK = threading.Lock()


def one_per_console(services: Any, attribute: str, make: Callable[[Any], T]) -> T:
    """`services.<attribute>`, made by `make(services)` and stored there if it is missing (or None)."""
    found = getattr(services, attribute, None)
    if found is None:
        with _LOCKS_LOCK:
            lock = _LOCKS.setdefault(attribute, threading.Lock())
        with lock:
            found = getattr(services, attribute, None)
            if found is None:
                found = make(services)
                setattr(services, attribute, found)
    return found
