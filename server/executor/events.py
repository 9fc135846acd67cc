"""What the executor tells the outside: events, the job's state changes, and each plan as it starts.

Events (`on_event(dict)`, called from the executor's threads one at a time): every event has
`type`, `seq`, `job_id`, `state`, `t_s` (clock), `wall_time`; types: job_started, state, step_started,
step_done, cups, teats, placement_error, reattach, abort, fault, estop, reset, job_finished.
Each is built through its model in server/schemas.py (`_EXECUTOR_EVENTS`, the members of the
`ExecutorEvent` union), so a kind or a field the schema does not define, or a value of the wrong
type, raises `InvalidExecutorEvent` where it is emitted (in the executor's own tests) instead of
reaching the console's boundary. What `on_event` is handed is the model's dump: plain containers,
only the fields given. It costs ~55 µs a step event and ~110 µs a cups event on this 2-core machine
(validation a third of it, the dump the rest; tests/server/executor/test_event_schema.py): at the
executor's >= 10 events a second, about 0.1 % of a core.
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

from pydantic import ValidationError

from core.planning.plan import Plan
from server.executor.run_state import JobRun
from server.executor.waits import Waits
from server.schemas import _EXECUTOR_EVENTS

__all__ = ["EventEmitter", "InvalidExecutorEvent", "build_event"]

log = logging.getLogger(__name__)


class InvalidExecutorEvent(ValueError):
    """An event the executor emits does not match its definition in server/schemas.py (a bug here or there)."""


# each model's own fields (the base's included), looked up once: an event's keys are checked against them
_FIELDS = {kind: frozenset(model.model_fields) for kind, model in _EXECUTOR_EVENTS.items()}


def build_event(event: dict[str, Any]) -> dict[str, Any]:
    """`event` through its model (by its `type`): validated, unknown kinds and fields refused (the models let
    extra fields through for what a newer executor says; this executor says only what they define)."""
    kind = event["type"]
    model = _EXECUTOR_EVENTS.get(kind)
    if model is None:
        raise InvalidExecutorEvent(f"type: {kind!r} is not an executor event; define it in server/schemas.py "
                                   f"(the kinds are {', '.join(_EXECUTOR_EVENTS)})")
    unknown = event.keys() - _FIELDS[kind]
    if unknown:
        raise InvalidExecutorEvent(f"{kind} event: {', '.join(sorted(unknown))} not defined in server/schemas.py "
                                   f"{model.__name__}: add the field there, or do not send it")
    try:
        return model.model_validate(event).model_dump()
    except ValidationError as error:
        fields = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']} (got {e.get('input')!r:.80})"
                           for e in error.errors())
        raise InvalidExecutorEvent(f"{kind} event does not match server/schemas.py {model.__name__}: {fields}") from None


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
        # idle_state() takes the executor's lock: read before this one (start_job emits holding that lock)
        state = run.job.state if run is not None else self.idle_state()
        with self._lock:  # numbered and told under one lock: `on_event` sees them in `seq` order, whichever thread
            event = build_event({"type": kind, "seq": next(self._seq),
                                 "job_id": run.job.job_id if run is not None else None, "state": state,
                                 "t_s": round(self.waits.now_s(), 4), "wall_time": self.waits.wall_time(), **fields})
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
