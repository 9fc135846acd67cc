"""Access (issue 18) against the real console: one operator in control at a time (GET /control,
take, release; selection, apply, reset and detect-and-apply refused for the others, E-stop never),
listing and revoking tokens (refused at once, an open WebSocket closed), and the sign-in limit per
client (429 with Retry-After)."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.rate_limit import FailureLimit
from tests.server.api.conftest import call
from tests.waiting import wait_for


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def as_token(console, token: str, method: str, path: str, body=None):
    console.client.cookies.clear()  # only the header signs in
    return console.client.request(method, path, headers=bearer(token), json=body)


def true_selection(console) -> dict:
    fid = console.frame_id()
    p = call(console, "GET", f"/api/v1/sim/projections?frame_id={fid}", "viewer").json()
    return {"frame_id": p["frame_id"], "left": p["left"], "right": p["right"], "snap": False}


def holder_name(console) -> str | None:
    holder = call(console, "GET", "/api/v1/control", "viewer").json()["holder"]
    return None if holder is None else holder["name"]


def audit_actions(console) -> list[tuple[str, str | None, dict]]:
    entries = call(console, "GET", "/api/v1/audit?limit=1000", "admin").json()["entries"]
    return [(e["action"], e["actor"], e["detail"]) for e in reversed(entries)]


@pytest.fixture(scope="module")
def second_operator(console) -> str:
    token, _ = console.services.tokens.create("operator", "second-operator")
    return token


def test_the_first_selection_takes_control_and_the_state_says_who(console):
    assert holder_name(console) is None  # a fresh console: no one holds control
    answer = call(console, "GET", "/api/v1/control", "viewer").json()
    assert answer["you"]["name"] == "test-viewer" and answer["yours"] is False
    assert call(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    control = call(console, "GET", "/api/v1/control", "operator").json()
    assert control["holder"]["name"] == "test-operator" and control["holder"]["taken_by"] == "selection"
    assert control["yours"] is True
    wait_for(lambda: ((call(console, "GET", "/api/v1/state", "viewer").json().get("control") or {}).get("holder")
                      or {}).get("name") == "test-operator", timeout_s=30.0, what="the holder in GET /state")
    taken = [a for a in audit_actions(console) if a[0] == "control_take"]
    assert taken[-1][1] == "test-operator" and taken[-1][2] == {"implicit": True, "action": "selection"}


def test_another_operator_is_refused_naming_the_holder_but_may_stop(console, second_operator):
    call(console, "POST", "/api/v1/control/take", "operator")  # whatever ran before, the first operator holds it
    for method, path, body in (("POST", "/api/v1/selection", true_selection(console)),
                               ("POST", "/api/v1/apply", None),
                               ("POST", "/api/v1/reset", None),
                               ("POST", "/api/v1/teats/detect_and_apply", None)):
        refused = as_token(console, second_operator, method, path, body)
        assert refused.status_code == 409, (path, refused.text)
        message = refused.json()["message"]
        assert "test-operator" in message and "POST /api/v1/control/take" in message, message
        assert refused.json()["control"]["holder"]["name"] == "test-operator"
    assert holder_name(console) == "test-operator"  # refusals change nothing
    stopped = as_token(console, second_operator, "POST", "/api/v1/estop")
    assert stopped.status_code == 200 and stopped.json()["latched"] is True  # E-stop is open to everyone
    assert call(console, "POST", "/api/v1/reset", "viewer").status_code == 403
    assert call(console, "POST", "/api/v1/reset", "operator").status_code == 200  # the holder resets


def test_taking_control_explicitly_is_recorded_and_moves_the_refusals(console, second_operator):
    call(console, "POST", "/api/v1/control/take", "operator")
    assert call(console, "POST", "/api/v1/control/take", "viewer").status_code == 403
    taken = as_token(console, second_operator, "POST", "/api/v1/control/take")
    assert taken.status_code == 200, taken.text
    body = taken.json()
    assert body["yours"] is True and body["holder"]["name"] == "second-operator" and body["holder"]["taken_by"] == "take"
    assert body["previous"]["name"] == "test-operator"
    action, actor, detail = [a for a in audit_actions(console) if a[0] == "control_take"][-1]
    assert actor == "second-operator" and detail["implicit"] is False and detail["from"]["name"] == "test-operator"
    refused = call(console, "POST", "/api/v1/selection", "operator", true_selection(console))
    assert refused.status_code == 409 and "second-operator" in refused.json()["message"]
    # the holder's own selection goes through
    assert as_token(console, second_operator, "POST", "/api/v1/selection", true_selection(console)).status_code == 200
    again = as_token(console, second_operator, "POST", "/api/v1/control/take").json()
    assert again["previous"] is None  # already its own: nothing changed


def test_only_the_holder_releases_and_then_the_next_operator_takes_it(console, second_operator):
    as_token(console, second_operator, "POST", "/api/v1/control/take")
    refused = call(console, "POST", "/api/v1/control/release", "operator")
    assert refused.status_code == 409 and "second-operator" in refused.json()["message"]
    released = as_token(console, second_operator, "POST", "/api/v1/control/release")
    assert released.status_code == 200 and released.json()["holder"] is None
    assert released.json()["previous"]["name"] == "second-operator"
    assert ("control_release", "second-operator", {"reason": "released"}) in audit_actions(console)
    assert call(console, "POST", "/api/v1/control/release", "operator").json()["holder"] is None  # nothing held: 200
    assert call(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    assert holder_name(console) == "test-operator"


def test_admin_lists_tokens_without_their_secrets(console):
    listed = call(console, "GET", "/api/v1/auth/tokens", "admin")
    assert listed.status_code == 200
    tokens = listed.json()["tokens"]
    names = {t["name"] for t in tokens}
    assert {"admin", "test-viewer", "test-operator"} <= names
    for token in tokens:
        assert set(token) == {"id", "name", "role", "created_at", "revoked_at", "active"}
    assert not any(secret in listed.text for secret in console.tokens.values())
    for role in ("viewer", "operator"):
        assert call(console, "GET", "/api/v1/auth/tokens", role).status_code == 403
        assert call(console, "DELETE", "/api/v1/auth/tokens/1", role).status_code == 403


def test_revoking_unknown_invalid_or_your_own_token_is_refused(console):
    unknown = call(console, "DELETE", "/api/v1/auth/tokens/999999", "admin")
    assert unknown.status_code == 404 and unknown.json()["message"].startswith("token_id")
    invalid = call(console, "DELETE", "/api/v1/auth/tokens/0", "admin")
    assert invalid.status_code == 422 and invalid.json()["message"].startswith("token_id")
    own = console.services.tokens.verify(console.tokens["admin"]).token_id
    refused = call(console, "DELETE", f"/api/v1/auth/tokens/{own}", "admin")
    assert refused.status_code == 409 and "signed in with" in refused.json()["message"]
    assert call(console, "GET", "/api/v1/auth/me", "admin").status_code == 200


def test_a_revoked_token_is_refused_at_once_and_its_websockets_close(console):
    made = call(console, "POST", "/api/v1/auth/tokens", "admin", {"role": "operator", "name": "to-revoke"}).json()
    token, token_id = made["token"], made["id"]
    assert as_token(console, token, "GET", "/api/v1/auth/me").status_code == 200  # verified once: cached
    assert as_token(console, token, "POST", "/api/v1/control/take").status_code == 200  # it holds control
    with console.client.websocket_connect("/api/v1/ws", headers=bearer(token)) as events, \
            console.client.websocket_connect("/api/v1/cameras/left/ws", headers=bearer(token)) as frames:
        assert events.receive_json()["type"] == "hello"
        assert frames.receive_bytes()
        revoked = call(console, "DELETE", f"/api/v1/auth/tokens/{token_id}", "admin")
        assert revoked.status_code == 200, revoked.text
        body = revoked.json()
        assert body["revoked_now"] is True and body["lost_control"] is True
        assert body["token"]["active"] is False and body["token"]["revoked_at"]
        assert as_token(console, token, "GET", "/api/v1/auth/me").status_code == 401  # at once, cache or not
        for socket, receive in ((events, events.receive_json), (frames, frames.receive_bytes)):
            deadline = time.monotonic() + 30.0
            with pytest.raises(WebSocketDisconnect) as closed:
                while time.monotonic() < deadline:  # the socket keeps sending until the server closes it
                    receive()
            assert closed.value.code == 4401
    assert holder_name(console) is None  # a revoked token loses control
    actions = audit_actions(console)
    assert ("token_revoke", "admin", {"name": "to-revoke", "role": "operator", "lost_control": True}) in actions
    assert ("control_release", "admin", {"reason": f"token {token_id} revoked"}) in actions
    again = call(console, "DELETE", f"/api/v1/auth/tokens/{token_id}", "admin").json()
    assert again["revoked_now"] is False and again["lost_control"] is False
    with pytest.raises(WebSocketDisconnect) as refused:
        with console.client.websocket_connect("/api/v1/ws", headers=bearer(token)) as ws:
            ws.receive_json()
    assert refused.value.code == 4401


def test_failed_signins_are_limited_per_client_with_retry_after(console, monkeypatch):
    now = [1000.0]
    limit = FailureLimit(10, 60.0, now=lambda: now[0])
    monkeypatch.setattr(console.services, "signin_limit", limit)
    # another client address on the same running app (not entered: the console's lifespan runs once)
    guesser = TestClient(console.client.app, client=("192.0.2.7", 40000))
    for attempt in range(10):
        wrong = guesser.post("/api/v1/auth/signin", json={"token": f"ms_guess-{attempt}"})
        assert wrong.status_code == 401, (attempt, wrong.text)
    limited = guesser.post("/api/v1/auth/signin", json={"token": "ms_guess-10"})
    assert limited.status_code == 429 and limited.headers["retry-after"] == "60"
    assert "too many failed sign-ins" in limited.json()["message"]
    right = guesser.post("/api/v1/auth/signin", json={"token": console.tokens["viewer"]})
    assert right.status_code == 429  # a right token too, from that client, until the window has passed
    console.client.cookies.clear()
    other = console.client.post("/api/v1/auth/signin", json={"token": console.tokens["viewer"]})
    assert other.status_code == 200  # another client is not limited
    console.client.cookies.clear()
    now[0] += 45.0
    assert guesser.post("/api/v1/auth/signin", json={"token": "x"}).headers["retry-after"] == "15"
    now[0] += 15.0
    assert guesser.post("/api/v1/auth/signin", json={"token": console.tokens["viewer"]}).status_code == 200
