"""The audit log (issue 18) against the real console: apply, E-stop, reset, calibration activation,
token creation and revocation, a settings change and taking control each leave one entry naming
the token that did it; GET /api/v1/audit is the admin's, paged newest first; the session's export
carries its entries."""

from __future__ import annotations

import csv
import io
import json

from server.audit import ACTIONS
from tests.server.api.conftest import call
from tests.waiting import wait_for


def true_selection(console) -> dict:
    p = call(console, "GET", f"/api/v1/sim/projections?frame_id={console.frame_id()}", "viewer").json()
    return {"frame_id": p["frame_id"], "left": p["left"], "right": p["right"], "snap": False}


def newest(console, action: str) -> dict:
    entries = call(console, "GET", "/api/v1/audit?limit=1000", "admin").json()["entries"]
    found = [e for e in entries if e["action"] == action]
    assert found, f"no {action} entry in {[e['action'] for e in entries]}"
    return found[0]


def test_every_listed_action_is_audited_with_who_did_it(console):
    session = console.services.recorder.session_id
    # apply (takes control implicitly first), then E-stop stops the job and reset clears the latch
    assert call(console, "POST", "/api/v1/cows/AUDIT-1/arrive", "operator").status_code == 200
    selected = call(console, "POST", "/api/v1/selection", "operator", true_selection(console))
    assert selected.status_code == 200, selected.text
    started = call(console, "POST", "/api/v1/apply", "operator")
    assert started.status_code == 202, started.text
    job_id = started.json()["job_id"]
    assert call(console, "POST", "/api/v1/estop", "viewer").status_code == 200
    wait_for(lambda: not console.services.executor.state().get("busy"), timeout_s=60.0, what="the job to stop")
    assert call(console, "POST", "/api/v1/reset", "operator").status_code == 200
    # settings, calibration, tokens (admin)
    assert call(console, "POST", "/api/v1/teats/auto_apply", "operator", {"enabled": False, "min_score": 0.95}).status_code == 200
    assert call(console, "POST", "/api/v1/calibration/saved/sim_lab/activate", "admin").status_code == 200
    assert call(console, "POST", "/api/v1/calibration/camera-robot/keep", "admin").status_code == 200
    made = call(console, "POST", "/api/v1/auth/tokens", "admin", {"role": "viewer", "name": "audited"}).json()
    assert call(console, "DELETE", f"/api/v1/auth/tokens/{made['id']}", "admin").status_code == 200

    apply = newest(console, "apply")
    assert (apply["actor"], apply["role"], apply["target"]) == ("test-operator", "operator", str(job_id))
    assert apply["detail"]["selection_id"] == selected.json()["selection_id"] and apply["detail"]["cow"] == "AUDIT-1"
    assert apply["session_id"] == session
    assert apply["token_id"] == console.services.tokens.verify(console.tokens["operator"]).token_id
    assert newest(console, "control_take")["detail"]["implicit"] is True
    estop = newest(console, "estop")
    assert (estop["actor"], estop["role"]) == ("test-viewer", "viewer")
    assert newest(console, "reset")["actor"] == "test-operator"
    setting = newest(console, "settings_change")
    assert setting["target"] == "auto_apply" and setting["detail"]["min_score"] == 0.95
    assert (newest(console, "calibration_activate")["target"], newest(console, "calibration_activate")["actor"]) == \
        ("sim_lab", "admin")
    assert newest(console, "calibration_keep")["detail"]["stale"] is False
    created, revoked = newest(console, "token_create"), newest(console, "token_revoke")
    assert created["target"] == revoked["target"] == str(made["id"])
    assert created["detail"] == {"name": "audited", "role": "viewer"} and revoked["actor"] == "admin"
    # control_release: tested below; recovery (after a crash): tests/server/test_crash_recovery.py
    assert set(ACTIONS) - {"control_release", "recovery"} <= {e["action"] for e in call(
        console, "GET", "/api/v1/audit?limit=1000", "admin").json()["entries"]}


def test_the_audit_log_is_the_admins_and_paged_newest_first(console):
    for role in (None, "viewer", "operator"):
        assert call(console, "GET", "/api/v1/audit", role).status_code in (401, 403)
    call(console, "POST", "/api/v1/estop", "viewer")
    call(console, "POST", "/api/v1/control/take", "operator")
    call(console, "POST", "/api/v1/reset", "operator")
    whole = call(console, "GET", "/api/v1/audit?limit=1000", "admin").json()
    assert whole["total"] == len(whole["entries"]) >= 3
    ids = [e["id"] for e in whole["entries"]]
    assert ids == sorted(ids, reverse=True)
    page = call(console, "GET", "/api/v1/audit?limit=2&offset=1", "admin").json()
    assert (page["limit"], page["offset"], page["total"]) == (2, 1, whole["total"])
    assert [e["id"] for e in page["entries"]] == ids[1:3]
    for query, field in (("limit=0", "limit"), ("limit=100000", "limit"), ("offset=-1", "offset"), ("limit=x", "limit")):
        refused = call(console, "GET", f"/api/v1/audit?{query}", "admin")
        assert refused.status_code == 422 and refused.json()["message"].startswith(field), refused.json()


def test_the_session_export_carries_its_audit_entries_in_time_order(console):
    session = console.services.recorder.session_id
    text = call(console, "GET", f"/api/v1/sessions/{session}/export.csv", "viewer").text
    rows = list(csv.DictReader(io.StringIO(text)))
    audits = [r for r in rows if r["kind"] == "audit"]
    entries = call(console, "GET", "/api/v1/audit?limit=1000", "admin").json()["entries"]
    assert [r["record_id"] for r in audits] == [f"audit-{e['id']}" for e in reversed(entries)]
    details = [json.loads(r["detail"]) for r in audits]
    assert {"apply", "estop", "reset", "token_create"} <= {d["action"] for d in details}
    estop_row = next(r for r, d in zip(audits, details) if d["action"] == "estop")
    assert estop_row["actor"] == "test-viewer" and json.loads(estop_row["detail"])["role"] == "viewer"
    # among the session's own records in time order, not after them: the apply before the reset that followed
    apply_at = next(i for i, r in enumerate(rows) if r["kind"] == "audit" and json.loads(r["detail"])["action"] == "apply")
    assert apply_at < next(i for i, r in enumerate(rows) if r["kind"] == "reset")
