"""GET /api/v1/setup, the bring-up checklist (issue 19 item 3), on the default simulation console:
everything there → every step done and the operator page offered; a stale transform → the
camera→robot step says so with the procedure's link and "ready" waits, as Apply refuses. The
hardware-mode cases (no calibration, a device missing) are in tests/server/test_missing_devices.py."""

from __future__ import annotations

from server.readiness import apply_blockers
from tests.server.api.conftest import call

STEPS = ["devices", "homed", "stereo", "transform", "ready"]


def _setup(console, role: str = "viewer") -> dict:
    answer = call(console, "GET", "/api/v1/setup", role)
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_every_step_done_on_the_default_console(console):
    body = _setup(console)
    assert [step["id"] for step in body["steps"]] == STEPS
    assert body["ready"] is True and body["apply_blockers"] == []
    states = {step["id"]: step["state"] for step in body["steps"]}
    assert set(states.values()) == {"done"}, body["steps"]
    steps = {step["id"]: step for step in body["steps"]}
    assert "every device answers" in steps["devices"]["why"] and steps["devices"]["actions"] == []
    assert "homed" in steps["homed"]["why"]
    assert "sim_lab" in steps["stereo"]["why"] and "baseline" in steps["stereo"]["why"]
    assert "T_robot_camera is current" in steps["transform"]["why"]
    assert steps["ready"]["actions"] == [{"kind": "link", "label": "Operator page", "href": "index.html"}]
    # what Apply says, in the same words: nothing
    assert apply_blockers(console.services) == []


def test_signed_in_roles_only(console):
    assert call(console, "GET", "/api/v1/setup", None).status_code == 401
    for role in ("viewer", "operator", "admin"):
        assert call(console, "GET", "/api/v1/setup", role).status_code == 200


def test_a_stale_transform_is_the_step_to_do_and_ready_agrees_with_apply(console):
    try:
        assert call(console, "POST", "/api/v1/calibration/saved/sim_lab/activate", "admin").status_code == 200
        body = _setup(console)
        steps = {step["id"]: step for step in body["steps"]}
        assert steps["stereo"]["state"] == "done"
        assert steps["transform"]["state"] == "todo", steps["transform"]
        assert "stale" in steps["transform"]["why"]
        assert {"kind": "link", "label": "Camera → robot procedure",
                "href": "calibration.html#refit-panel"} in steps["transform"]["actions"]
        assert body["ready"] is False and steps["ready"]["state"] == "waiting"
        assert [b["code"] for b in body["apply_blockers"]] == ["stale_transform"]
        refused = call(console, "POST", "/api/v1/apply", "operator", {})
        assert refused.status_code == 422 and "stale" in refused.json()["message"]
        assert steps["ready"]["why"] == f"Apply is refused: {body['apply_blockers'][0]['message']}"
    finally:
        assert call(console, "POST", "/api/v1/calibration/camera-robot/keep", "admin").status_code == 200
    assert _setup(console)["ready"] is True
