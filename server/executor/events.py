"""What the executor tells the outside: events, the job's state changes, and each plan as it starts.

Events (`on_event(dict)`, called from the executor's threads one at a time): every event has
`type`, `seq`, `job_id`, `state`, `t_s` (clock), `wall_time`; types: job_started, state, step_started,
step_done, cups, teats, placement_error, reattach, abort, fault, estop, reset, job_finished.
`on_plan(plan, kind)` is told each plan as it starts to run ("retrieval", "application", "park"):
the 3D view draws its path. Both callbacks may be replaced at any time (the facade's attributes
write through to here); an exception either raises is logged (events) or ignored (plans), never
passed to the job.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Callable
from typing import Any

from core.planning.plan import Plan
from server.executor.run_state import JobRun
from server.executor.waits import Waits

__all__ = ["EventEmitter"]

log = logging.getLogger(__name__)


class EventEmitter:
    """idle_state() -> str: the executor's state for an event with no job (e.g. "estopped")."""

    def __init__(self, waits: Waits, idle_state: Callable[[], str], *,
                 on_event: Callable[[dict], Any] | None = None,
                 on_plan: Callable[[Plan, str], Any] | None = None) -> None:
        self.waits = waits
        self.idle_state = idle_state
        self.on_event = on_event
        self.on_plan = on_plan
        self._seq = itertools.count(1)
        self._lock = threading.Lock()

    def emit(self, kind: str, run: JobRun | None, **fields: Any) -> None:
        on_event = self.on_event
        if on_event is None:
            return
        event = {"type": kind, "seq": next(self._seq), "job_id": run.job.job_id if run is not None else None,
                 "state": run.job.state if run is not None else self.idle_state(),
                 "t_s": round(self.waits.now_s(), 4), "wall_time": self.waits.wall_time(), **fields}
        with self._lock:
            try:
                on_event(event)
            except Exception:  # noqa: BLE001
                log.exception("on_event raised for %s", kind)

    def set_state(self, run: JobRun, state: str) -> None:
        """The job enters `state`: recorded on the job (with its clock time) and sent as a "state" event."""
        if run.job.state == state:
            return
        run.phase = state
        run.job.state = state
        run.job.states.append((state, self.waits.now_s()))
        self.emit("state", run)

    def plan_started(self, plan: Plan, kind: str) -> None:
        on_plan = self.on_plan
        if on_plan is None:
            return
        try:
            on_plan(plan, kind)
        except Exception:  # noqa: BLE001 - drawing a plan must never stop the job
            pass
