"""Every WS /ws message, and every executor event in them, is one of the tagged union's members
defined once in server/schemas.py (issue 18, "One definition of every message")."""

from __future__ import annotations

import pytest

from server.schemas import (EXECUTOR_EVENT, WS_MESSAGE, WS_MESSAGES, HelloMessage, JobMessage, OtherExecutorEvent,
                            PongMessage, StateMessage, ws_message)
from tests.server.api.conftest import call
from tests.waiting import wait_for


def _true_selection(console) -> dict:
    projections = call(console, "GET", "/api/v1/sim/projections", "viewer").json()
    return {"frame_id": projections["frame_id"], "left": projections["left"], "right": projections["right"]}


def test_an_unknown_message_type_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"^type: 'gossip' is not a WS /ws message"):
        ws_message("gossip", {}, 0.0)
    assert set(WS_MESSAGES) >= {"hello", "state", "job", "selection", "fault", "estop", "reset", "pong"}


def test_an_executor_event_of_a_newer_kind_passes_through_whole():
    event = EXECUTOR_EVENT.validate_python({"type": "brand_new", "seq": 3, "job_id": "j", "state": "applying",
                                            "t_s": 1.5, "wall_time": 1e9, "extra_field": [1, 2]})
    assert isinstance(event, OtherExecutorEvent) and event.model_dump()["extra_field"] == [1, 2]


def test_every_message_of_a_job_run_is_defined(console):
    from server.executor import return_cups_to_stand

    return_cups_to_stand(console.services.lab)
    with console.client.websocket_connect("/api/v1/ws", headers=console.headers("viewer")) as ws:
        hello = WS_MESSAGE.validate_python(ws.receive_json())
        assert isinstance(hello, HelloMessage) and hello.data.role == "viewer"
        ws.send_json({"type": "ping", "data": {"n": 1}})
        seen_state = seen_pong = False
        while not (seen_state and seen_pong):
            message = WS_MESSAGE.validate_python(ws.receive_json())
            seen_state |= isinstance(message, StateMessage)
            seen_pong |= isinstance(message, PongMessage) and message.data == {"n": 1}

    assert call(console, "POST", "/api/v1/cameras/freeze", body={"frozen": True}).status_code == 200
    assert call(console, "POST", "/api/v1/cameras/freeze", body={"frozen": False}).status_code == 200
    truth = call(console, "GET", "/api/v1/sim/truth", "viewer").json()["tips_mm"]
    assert call(console, "PUT", "/api/v1/cows/WS-1/pattern", body={"tips_mm": truth}).status_code == 200
    assert call(console, "POST", "/api/v1/cows/WS-1/arrive").status_code == 200
    assert call(console, "POST", "/api/v1/teats/auto_apply", body={"enabled": False}).status_code == 200
    assert call(console, "POST", "/api/v1/selection", body=_true_selection(console)).status_code == 200
    started = call(console, "POST", "/api/v1/apply")
    assert started.status_code == 202, started.text
    job_id = started.json()["job_id"]
    wait_for(lambda: call(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json()["state"] in ("done", "aborted",
                                                                                                    "fault"),
             180.0, f"job {job_id} to end", poll_s=0.2)
    # the job's final state is set just before its job_finished event is sent (server/executor/lifecycle.py)
    wait_for(lambda: any(m["type"] == "job" and m["data"].get("type") == "job_finished"
                         and m["data"].get("job_id") == job_id for m in console.services.bus.recent(500)),
             30.0, f"job {job_id}'s job_finished on the bus")
    assert call(console, "POST", "/api/v1/estop", "viewer").status_code == 200
    assert call(console, "POST", "/api/v1/reset").status_code == 200

    recent = console.services.bus.recent(500)
    kinds, executor_kinds = set(), set()
    for raw in recent:
        message = WS_MESSAGE.validate_python(raw)  # raises naming the field of any message that is not defined
        kinds.add(message.type)
        if isinstance(message, JobMessage):
            assert not isinstance(message.data, OtherExecutorEvent), raw  # every kind this executor sends is known
            executor_kinds.add(message.data.type)
    assert {"frozen", "cow", "auto_apply", "selection", "job", "estop", "reset", "control"} <= kinds, kinds
    assert {"job_started", "state", "step_started", "step_done", "teats", "job_finished"} <= executor_kinds
