"""The executor builds its events through their definitions in server/schemas.py (issue 18, "One
definition of every message"): a kind, a field or a type the schema does not have fails where it is
emitted. And what that costs per event (the executor emits at >= 10 Hz while a job runs)."""

from __future__ import annotations

import time

import pytest

from drivers.clock import ManualClock
from server.executor.events import EventEmitter, InvalidExecutorEvent
from server.executor.waits import Waits
from server.schemas import EXECUTOR_EVENT, OtherExecutorEvent, StepStarted

CUPS = [{"cup": i, "state": "on_stand", "teat": i, "engaged": False} for i in range(1, 5)]


def _emitter() -> tuple[EventEmitter, list[dict]]:
    told: list[dict] = []
    return EventEmitter(Waits(ManualClock()), lambda: "idle", on_event=told.append), told


def test_an_event_is_its_models_dump_with_only_the_fields_given():
    emitter, told = _emitter()
    emitter.emit("step_started", None, step="approach", phase="approaching", planned_start_s=0.5, started_s=0.52)
    emitter.emit("reset", None, cleared=None)
    step, reset = told
    assert step == {"type": "step_started", "seq": 1, "job_id": None, "state": "idle", "t_s": 0.0,
                    "wall_time": step["wall_time"], "step": "approach", "phase": "approaching",
                    "planned_start_s": 0.5, "started_s": 0.52}
    assert isinstance(EXECUTOR_EVENT.validate_python(step), StepStarted)
    assert reset["seq"] == 2 and reset["cleared"] is None
    assert not isinstance(EXECUTOR_EVENT.validate_python(reset), OtherExecutorEvent)


def test_a_field_the_schema_does_not_have_fails_naming_it_and_the_model():
    emitter, told = _emitter()
    with pytest.raises(InvalidExecutorEvent, match=r"^abort event: colour not defined in server/schemas.py AbortEvent"):
        emitter.emit("abort", None, reason="operator abort", colour="red")
    assert told == []


def test_a_wrong_type_or_a_missing_field_fails_naming_the_field():
    emitter, _ = _emitter()
    with pytest.raises(InvalidExecutorEvent, match=r"reattach event does not match .*ReattachEvent.*attempt"):
        emitter.emit("reattach", None, attempt="second", missed_cups=[2], aim_offsets_mm=[[0.0, 0.0]])
    with pytest.raises(InvalidExecutorEvent, match=r"cups event does not match .*CupsEvent.*cup_counts"):
        emitter.emit("cups", None, cups=CUPS)


def test_a_kind_the_schema_does_not_define_fails():
    emitter, _ = _emitter()
    with pytest.raises(InvalidExecutorEvent, match=r"^type: 'gossip' is not an executor event"):
        emitter.emit("gossip", None)


def test_nothing_is_built_without_a_listener():
    emitter = EventEmitter(Waits(ManualClock()), lambda: "idle")
    emitter.emit("gossip", None)  # no on_event: nothing to tell, nothing checked


def test_building_an_event_costs_well_under_a_millisecond():
    emitter, told = _emitter()
    per_kind = {}
    for kind, fields in (("step_started", dict(step="approach", phase="approaching", planned_start_s=0.5,
                                               started_s=0.52)),
                         ("cups", dict(cups=CUPS, cup_counts={"on_stand": 4}))):
        emitter.emit(kind, None, **fields)  # warm
        n = 500
        started = time.perf_counter()
        for _ in range(n):
            emitter.emit(kind, None, **fields)
        per_kind[kind] = (time.perf_counter() - started) / n
    print({k: f"{v * 1e6:.1f} us" for k, v in per_kind.items()})
    # 10 events a second at 1 ms would be 1 % of a core: the bound is far above what it costs here (~tens of µs)
    assert all(v < 1e-3 for v in per_kind.values()), per_kind
    assert len(told) == 2 * 501
