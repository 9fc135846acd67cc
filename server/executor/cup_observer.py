"""Watching the cups while a job runs: every observation brings the cup source up to now, and every
change of any cup becomes a "cups" event and the running job's record (cups.py is the source).

`lock` is held by each observation and, by DeviceActions, around each output switch: the
simulated world reads the pads' state for all the path samples of one update, so a pad must not
switch while an update is sampling.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from server.executor.cups import count_states
from server.executor.events import EventEmitter
from server.executor.run_state import JobRun
from server.executor.waits import Waits

__all__ = ["CupObserver", "cups_changed"]

log = logging.getLogger(__name__)


def cups_changed(before: list[dict[str, Any]] | None, after: list[dict[str, Any]]) -> bool:
    if before is None:
        return True
    return [(c["state"], c["teat"], c["engaged"]) for c in before] != [(c["state"], c["teat"], c["engaged"]) for c in after]


class CupObserver:
    """cups: the cup source (cups.py); current_run() -> the running JobRun or None."""

    def __init__(self, cups: Any, waits: Waits, events: EventEmitter, current_run: Callable[[], JobRun | None]) -> None:
        self.cups = cups
        self.waits = waits
        self.events = events
        self.current_run = current_run
        self.lock = waits.rlock()
        self.last: list[dict[str, Any]] | None = None   # the last observation (the state page shows it)
        self._observed_s = -math.inf  # clock time of the last observation (the world brought up to it)

    def observe(self) -> list[dict[str, Any]]:
        with self.lock:
            self._observed_s = self.waits.now_s()
            try:
                cups = self.cups.observe()
            except Exception as error:  # noqa: BLE001 - accounting must not crash a move
                log.warning("cup observation failed: %s", error)
                return self.last or []
            changed = cups_changed(self.last, cups)
            self.last = cups
        if changed:
            run = self.current_run()
            if run is not None and not run.job.finished:
                run.job.cups = cups
            self.events.emit("cups", run, cups=cups, cup_counts=count_states(cups))
        return cups

    def observe_quietly(self) -> None:
        self.observe()

    def observe_if_older(self, max_age_s: float) -> None:
        """Bring the cups (the simulated world) up to now unless that was done within `max_age_s` of
        clock time — the arm-following threads call it before each send: the first one updates the
        world, the others find it fresh and skip (each update costs ms of CPU and holds the lock)."""
        if self.waits.now_s() - self._observed_s <= max_age_s:
            return
        self.observe()
