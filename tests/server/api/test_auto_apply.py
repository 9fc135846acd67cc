"""Automatic apply on the real console (issue 17 item 3; server/routers/auto_apply.py): off by default
and refused; only an operator switches it (recorded with who did); a threshold above the detection's
scores refuses naming the teats, one below them selects the detected pixels and starts a job whose
request record says it was automatic, with the detection's scores."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.server.api.conftest import Console
from tests.server.api.test_api import _wait_job, request
from tests.waiting import wait_for

AUTO = "/api/v1/teats/auto_apply"
DETECT_AND_APPLY = "/api/v1/teats/detect_and_apply"


def records(console: Console, kind: str) -> list[tuple[str | None, dict, str | None]]:
    """(actor, data, job_id) of this session's records of `kind`, oldest first."""
    rows = console.services.db.connection().execute(
        "SELECT actor, data_json, job_id FROM session_records WHERE session_id = ? AND kind = ? ORDER BY id",
        (console.services.recorder.session_id, kind)).fetchall()
    return [(row[0], json.loads(row[1]), row[2]) for row in rows]


def switch(console: Console, role: str | None, body: dict):
    return request(console, "POST", AUTO, role, body)


def test_off_by_default_and_detect_and_apply_is_refused(console):
    setting = request(console, "GET", AUTO, "viewer")
    assert setting.status_code == 200, setting.text
    assert setting.json()["enabled"] is False and setting.json()["changed_by"] is None
    refused = request(console, "POST", DETECT_AND_APPLY, "operator")
    assert refused.status_code == 409, refused.text
    assert "auto-apply is off" in refused.json()["message"]
    assert console.services.selection is None  # nothing was selected


@pytest.mark.parametrize("role,status", [(None, 401), ("viewer", 403)])
def test_only_an_operator_can_switch_it_or_call_it(console, role, status):
    assert switch(console, role, {"enabled": True, "min_score": 0.5}).status_code == status
    assert request(console, "POST", DETECT_AND_APPLY, role).status_code == status
    assert request(console, "GET", AUTO, "viewer").json()["enabled"] is False
    assert records(console, "auto_apply") == []


@pytest.mark.parametrize("body", [{"enabled": True, "min_score": 0}, {"enabled": True, "min_score": 1.5},
                                  {"enabled": "maybe"}, {"enabled": True, "extra": 1}, {}])
def test_a_bad_switch_is_422(console, body):
    answer = switch(console, "operator", body)
    assert answer.status_code == 422, answer.text
    assert request(console, "GET", AUTO, "viewer").json()["enabled"] is False


def test_a_threshold_above_the_scores_refuses_naming_the_teats_and_selects_nothing(console):
    answer = switch(console, "operator", {"enabled": True, "min_score": 1.0})
    assert answer.status_code == 200, answer.text
    assert answer.json()["enabled"] is True and answer.json()["min_score"] == 1.0
    assert answer.json()["changed_by"] == "test-operator"
    actor, data, _ = records(console, "auto_apply")[-1]
    assert actor == "test-operator" and data["enabled"] is True and data["was"]["enabled"] is False
    refused = request(console, "POST", DETECT_AND_APPLY, "operator")
    assert refused.status_code == 422, refused.text
    body = refused.json()
    scores = body["detection"]["scores"]
    print(f"detection scores {scores}")
    low = [i + 1 for i, score in enumerate(scores) if score < 1.0]
    assert low, f"every teat scored 1.0: {scores}"
    for teat in low:
        assert f"teat {teat} score" in body["message"], body["message"]
    assert "< min_score 1.000" in body["message"]
    assert console.services.selection is None
    assert not [r for r in records(console, "job")]


def test_switched_on_below_the_scores_it_selects_the_detection_and_starts_a_job_recorded_automatic(console):
    from server.executor import return_cups_to_stand

    return_cups_to_stand(console.services.lab)
    assert switch(console, "operator", {"enabled": True, "min_score": 0.3}).status_code == 200
    assert request(console, "GET", AUTO, "viewer").json()["min_score"] == 0.3
    started = request(console, "POST", DETECT_AND_APPLY, "operator")
    assert started.status_code == 202, started.text
    body = started.json()
    assert body["automatic"] is True and body["job_id"]
    detection = body["detection"]
    assert len(detection["scores"]) == 4 and min(detection["scores"]) >= 0.3
    # the selection is the detected pixels, as they were detected
    selection = console.services.selection
    assert selection["selection_id"] == body["selection_id"] and selection["frame_id"] == detection["frame_id"]
    for side in ("left", "right"):
        assert selection["pixels"][side]["raw"] == [np.round(t[side], 4).tolist() for t in detection["teats"]]
    # one job at a time: a second call while it runs is refused before anything is selected
    again = request(console, "POST", DETECT_AND_APPLY, "operator")
    assert again.status_code == 409, again.text
    assert console.services.selection["selection_id"] == body["selection_id"]
    requested = [data for _, data, job_id in records(console, "job")
                 if job_id == str(body["job_id"]) and data.get("event") == "requested"]
    assert len(requested) == 1, requested
    assert requested[0]["automatic"] is True
    assert requested[0]["selection_id"] == body["selection_id"]
    assert requested[0]["detection"]["scores"] == detection["scores"]
    assert requested[0]["detection"]["min_score"] == 0.3
    job = _wait_job(console, body["job_id"])
    assert job["state"] == "done", {k: job.get(k) for k in ("state", "reason", "outcome")}


def test_switched_off_again_it_is_refused(console):
    wait_for(lambda: not console.services.executor.state().get("busy"), 60.0, "the job to end")
    assert switch(console, "operator", {"enabled": False}).status_code == 200
    setting = request(console, "GET", AUTO, "viewer").json()
    assert setting["enabled"] is False and setting["min_score"] == 0.3  # the threshold kept
    assert request(console, "POST", DETECT_AND_APPLY, "operator").status_code == 409
    assert [data["enabled"] for _, data, _ in records(console, "auto_apply")] == [True, True, False]
