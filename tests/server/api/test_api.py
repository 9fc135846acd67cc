"""REST API v1 against a real simulated lab: the role × endpoint matrix, every endpoint's answer,
bad input (422 naming the field), the WebSocket and the MJPEG stream (issue 6)."""

from __future__ import annotations

import csv
import io
import json
import struct
import time

import cv2
import numpy as np
import pytest

from tests.server.api.conftest import Console
from tests.waiting import wait_for

ROLES = (None, "viewer", "operator", "admin")
RANK = {None: -1, "viewer": 0, "operator": 1, "admin": 2}


def true_selection(console: Console, frame_id: int | None = None) -> dict:
    fid = console.frame_id() if frame_id is None else frame_id
    p = console.client.get(f"/api/v1/sim/projections?frame_id={fid}", headers=console.headers("viewer")).json()
    return {"frame_id": p["frame_id"], "left": p["left"], "right": p["right"], "snap": False}


def truth_tips(console: Console) -> list:
    return console.client.get("/api/v1/sim/truth", headers=console.headers("viewer")).json()["tips_mm"]


# (method, path, body or callable(console) -> body, minimum role)
ENDPOINTS = [
    ("GET", "/api/v1/auth/me", None, "viewer"),
    ("POST", "/api/v1/auth/tokens", {"role": "viewer", "name": "made-by-test"}, "admin"),
    ("GET", "/api/v1/cameras", None, "viewer"),
    ("GET", "/api/v1/cameras/left/frame.jpg", None, "viewer"),
    ("GET", "/api/v1/cameras/right/frame.png", None, "viewer"),
    ("GET", "/api/v1/cameras/left/stream?max_frames=1", None, "viewer"),
    ("POST", "/api/v1/cameras/freeze", {"frozen": False}, "operator"),
    ("POST", "/api/v1/selection", true_selection, "operator"),
    ("GET", "/api/v1/teats", None, "viewer"),
    ("GET", "/api/v1/epipolar?cam=left&u=600&v=400", None, "viewer"),
    ("GET", "/api/v1/jobs", None, "viewer"),
    ("GET", "/api/v1/jobs/nosuchjob", None, "viewer"),
    ("POST", "/api/v1/estop", None, "viewer"),
    ("POST", "/api/v1/reset", None, "operator"),
    ("GET", "/api/v1/state", None, "viewer"),
    ("GET", "/api/v1/events", None, "viewer"),
    ("GET", "/api/v1/cows/MATRIX1", None, "viewer"),
    ("PUT", "/api/v1/cows/MATRIX1/pattern", lambda c: {"tips_mm": truth_tips(c)}, "operator"),
    ("POST", "/api/v1/cows/MATRIX1/arrive", None, "operator"),
    ("GET", "/api/v1/sim/truth", None, "viewer"),
    ("PUT", "/api/v1/sim/teats", lambda c: {"tips_mm": truth_tips(c)}, "operator"),
    ("GET", "/api/v1/sim/projections", None, "viewer"),
    ("GET", "/api/v1/sessions", None, "viewer"),
    ("GET", "/api/v1/sessions/1/export.csv", None, "viewer"),
]


def request(console: Console, method: str, path: str, role: str | None, body=None, **kwargs):
    console.client.cookies.clear()  # only the header signs in
    if callable(body):
        body = body(console)
    return console.client.request(method, path, headers=console.headers(role), json=body, **kwargs)


@pytest.mark.parametrize("role", ROLES, ids=lambda r: r or "anonymous")
@pytest.mark.parametrize("method,path,body,minimum", ENDPOINTS, ids=[f"{m} {p}" for m, p, _, _ in ENDPOINTS])
def test_role_endpoint_matrix(console, method, path, body, minimum, role):
    response = request(console, method, path, role, body)
    if role is None:
        assert response.status_code == 401, response.text
        assert response.headers.get("www-authenticate") == "Bearer"
    elif RANK[role] < RANK[minimum]:
        assert response.status_code == 403, response.text
        assert minimum in response.json()["message"]
    else:
        assert response.status_code not in (401, 403), response.text
        assert response.status_code < 500, response.text
    if path == "/api/v1/estop" and response.status_code == 200:
        # the operator's token: it holds control of the robot (its selection took it); an admin's reset is refused
        reset = console.client.post("/api/v1/reset", headers=console.headers("operator"))
        assert reset.status_code == 200, reset.text


@pytest.mark.parametrize("role", ROLES, ids=lambda r: r or "anonymous")
@pytest.mark.parametrize("method,path,minimum", [("POST", "/api/v1/apply", "operator"),
                                                 ("POST", "/api/v1/sim/cow", "operator"),
                                                 ("POST", "/api/v1/sim/cups/reset", "operator")])
def test_role_matrix_for_refused_bodies(console, method, path, minimum, role):
    """Access is decided before the body is looked at: an empty/invalid body still gets 401/403."""
    response = request(console, method, path, role, {"seed": -1} if "cow" in path else {"selection_id": -5})
    if role is None:
        assert response.status_code == 401
    elif RANK[role] < RANK[minimum]:
        assert response.status_code == 403
    else:
        assert response.status_code in (200, 409, 422), response.text


def test_health_needs_no_token(console):
    console.client.cookies.clear()
    body = console.client.get("/api/v1/health").json()
    assert body["status"] == "ok" and body["mode"] == "sim" and body["version"]


def test_signin_sets_an_httponly_strict_cookie_that_signs_in(console):
    client = console.client
    client.cookies.clear()
    assert client.post("/api/v1/auth/signin", json={"token": "ms_not-a-token"}).status_code == 401
    response = client.post("/api/v1/auth/signin", json={"token": console.tokens["operator"]})
    assert response.status_code == 200 and response.json()["role"] == "operator"
    cookie = response.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert client.get("/api/v1/auth/me").json() == {"name": "test-operator", "role": "operator"}
    client.post("/api/v1/auth/signout")
    client.cookies.clear()
    assert client.get("/api/v1/auth/me").status_code == 401


def test_admin_token_file_is_private(console):
    path = console.data_dir / "admin-token"
    assert path.stat().st_mode & 0o777 == 0o600
    assert console.services.tokens.verify(path.read_text().strip()).role == "admin"


def test_token_created_over_the_api_works(console):
    made = request(console, "POST", "/api/v1/auth/tokens", "admin", {"role": "operator", "name": "api"}).json()
    assert console.services.tokens.verify(made["token"]).role == "operator"
    stored = console.services.db.connection().execute("SELECT token_hash FROM access_tokens").fetchall()
    assert all(made["token"] not in row[0] for row in stored)  # only hashes are kept


def test_frames_are_the_buffered_pair(console):
    pair = console.services.hub.latest()
    for cam in ("left", "right"):
        png = request(console, "GET", f"/api/v1/cameras/{cam}/frame.png?frame_id={pair.frame_id}", "viewer")
        assert png.headers["x-frame-id"] == str(pair.frame_id)
        image = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(image, pair.frame(cam).image)  # PNG is lossless
        jpg = request(console, "GET", f"/api/v1/cameras/{cam}/frame.jpg?frame_id={pair.frame_id}", "viewer")
        decoded = cv2.imdecode(np.frombuffer(jpg.content, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert decoded.shape == (1024, 1360)
        assert np.abs(decoded.astype(int) - pair.frame(cam).image.astype(int)).mean() < 4
    listing = request(console, "GET", "/api/v1/cameras", "viewer").json()
    assert [c["name"] for c in listing["cameras"]] == ["left", "right"]
    assert listing["cameras"][0]["width_px"] == 1360 and pair.frame_id in listing["buffered_frame_ids"]


def test_freeze_pins_one_pair_for_both_feeds(console):
    hub = console.services.hub
    frozen = request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": True}).json()
    try:
        fid = frozen["frame_id"]
        assert frozen["frozen"] is True and isinstance(fid, int)
        # the grabber demonstrably moves on (a later pair is buffered); the feeds must not
        wait_for(lambda: hub.buffered_ids()[-1] != fid, 60.0, f"the grabber to buffer a pair after frozen {fid}")
        for cam in ("left", "right"):
            assert request(console, "GET", f"/api/v1/cameras/{cam}/frame.jpg", "viewer").headers["x-frame-id"] == str(fid)
        with console.client.stream("GET", "/api/v1/cameras/right/stream?max_frames=1",
                                   headers=console.headers("viewer")) as stream:
            assert f"X-Frame-Id: {fid}".encode() in b"".join(stream.iter_bytes())
        state = request(console, "GET", "/api/v1/cameras", "viewer").json()
        assert state["frozen"] and state["frozen_frame_id"] == fid
    finally:
        assert request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False}).json() == \
            {"frozen": False, "frame_id": None}


def test_selection_of_the_true_tips_is_within_a_millimetre_and_recorded(console):
    tips = np.array(truth_tips(console))
    body = true_selection(console)
    answer = request(console, "POST", "/api/v1/selection", "operator", body)
    assert answer.status_code == 200, answer.text
    result = answer.json()
    assert [t["id"] for t in result["teats"]] == [1, 2, 3, 4]
    for teat, tip in zip(result["teats"], tips):
        assert set(teat) >= {"id", "camera_mm", "robot_mm", "sigma_mm", "residual_px"}
        assert np.linalg.norm(np.array(teat["robot_mm"]) - tip) < 1.0
        assert all(s > 0 for s in teat["sigma_mm"])
    assert result["placement"]["reachable"] is True and len(result["placement"]["arms"]) == 4
    assert result["misidentification"]["status"] in ("unchecked", "ok")
    assert result["pixels"]["left"]["raw"] == body["left"]
    assert request(console, "GET", "/api/v1/teats", "viewer").json()["selection_id"] == result["selection_id"]
    row = console.services.db.connection().execute(
        "SELECT kind, frame_id, data_json FROM session_records WHERE id = ?", (result["selection_id"],)).fetchone()
    assert row["kind"] == "selection" and row["frame_id"] == body["frame_id"]
    assert json.loads(row["data_json"])["teats"][0]["robot_mm"] == result["teats"][0]["robot_mm"]
    # the response says where its time went: the app's, then each step's (server/timing.py)
    from server.bench.console_probe import server_phases_ms  # noqa: PLC0415

    phases = server_phases_ms({"server-timing": answer.headers["server-timing"]})
    assert answer.headers["server-timing"].startswith("app;dur=")
    assert {"app", "thread", "select", "estimate", "record", "track", "follow", "encode"} <= set(phases), phases
    assert phases["app"] >= phases["thread"] >= phases["select"] >= phases["estimate"] > 0


def test_snap_refines_a_click_near_the_hole(console):
    body = true_selection(console)
    exact = np.array(body["left"])
    body["left"] = (exact + [2.0, -1.5]).tolist()
    body["snap"] = True
    result = request(console, "POST", "/api/v1/selection", "operator", body).json()
    used = np.array(result["pixels"]["left"]["used"])
    assert np.all(np.linalg.norm(used - exact, axis=1) < 1.0)
    from core.vision.snap_to_tip import snap_to_hole  # the worker snaps in windows: same as the whole image

    image = console.services.hub.get(body["frame_id"]).left.image
    whole = [snap_to_hole(image, p, search_radius_px=console.services.settings.snap_radius_px).pixel
             for p in body["left"]]
    np.testing.assert_allclose(used, np.round(whole, 4), atol=1e-4)
    assert all(s["found"] for s in result["pixels"]["left"]["snap"])


def test_cow_pattern_feeds_the_misidentification_check(console):
    tips = truth_tips(console)
    stored = request(console, "PUT", "/api/v1/cows/BESSIE-7/pattern", "operator", {"tips_mm": tips}).json()
    points = np.array(stored["pattern"]["points_mm"])
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-6)  # her cluster frame, not the robot's
    assert stored["pattern"]["revision"] == 1 and stored["in_stall"] is False
    arrived = request(console, "POST", "/api/v1/cows/BESSIE-7/arrive", "operator").json()
    assert arrived["in_stall"] is True
    result = request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).json()
    assert result["cow"] == "BESSIE-7" and result["misidentification"]["status"] != "unchecked"
    swapped = true_selection(console)
    swapped["left"][0], swapped["left"][1] = swapped["left"][1], swapped["left"][0]
    swapped["right"][0], swapped["right"][1] = swapped["right"][1], swapped["right"][0]
    swapped_result = request(console, "POST", "/api/v1/selection", "operator", swapped).json()
    verdict = swapped_result["misidentification"]
    assert verdict["relabelled"] or verdict["status"] != "ok", verdict
    if verdict["status"] != "rejected":  # relabelled: the placement used the teats in the right order
        np.testing.assert_allclose(swapped_result["tips_robot_mm"], result["tips_robot_mm"], atol=1.0)
    assert request(console, "GET", "/api/v1/cows/NOBODY", "viewer").status_code == 404
    assert request(console, "GET", "/api/v1/cows/BESSIE-7", "viewer").json()["tag"] == "BESSIE-7"


def test_a_repaired_teat_answers_its_final_estimate_and_its_measurement(console):
    """Teat 2 picked on the background in the right image, the cow's stored pattern repairs it: the
    answer's teat carries the repaired estimate (what the placement uses), the wrong measurement
    apart, and says so — in the answer, GET /teats, the record, the event and the CSV (issue 18)."""
    tips = np.array(truth_tips(console))
    request(console, "PUT", "/api/v1/cows/REPAIR-1/pattern", "operator", {"tips_mm": tips.tolist()})
    request(console, "POST", "/api/v1/cows/REPAIR-1/arrive", "operator")
    body = true_selection(console)
    body["right"][1] = [body["right"][1][0] + 60.0, body["right"][1][1] - 25.0]
    answer = request(console, "POST", "/api/v1/selection", "operator", body)
    assert answer.status_code == 200, answer.text
    result = answer.json()
    verdict = result["misidentification"]
    assert verdict["status"] == "repaired" and verdict["repaired_teat"] == 2, verdict
    teats = result["teats"]
    assert [t["source"] for t in teats] == ["stereo", "repaired", "stereo", "stereo"]
    np.testing.assert_allclose([t["robot_mm"] for t in teats], result["tips_robot_mm"], atol=1e-3)
    repaired = teats[1]
    assert np.linalg.norm(np.array(repaired["robot_mm"]) - tips[1]) < 5.0
    assert np.linalg.norm(np.array(repaired["measured_robot_mm"]) - tips[1]) > 10.0  # the wrong pick, kept
    for teat in (teats[0], teats[2], teats[3]):
        assert teat["measured_robot_mm"] == teat["robot_mm"]
    assert request(console, "GET", "/api/v1/teats", "viewer").json()["teats"] == teats
    row = console.services.db.connection().execute(
        "SELECT data_json FROM session_records WHERE id = ?", (result["selection_id"],)).fetchone()
    assert json.loads(row["data_json"])["teats"][1] == repaired
    published = [e for e in console.services.bus.recent(50) if e["type"] == "selection"][-1]["data"]
    assert published["selection_id"] == result["selection_id"] and published["teats"][1] == repaired
    session = request(console, "GET", "/api/v1/sessions", "viewer").json()["current"]
    text = request(console, "GET", f"/api/v1/sessions/{session}/export.csv", "viewer").text
    rows = [r for r in csv.DictReader(io.StringIO(text)) if r["record_id"] == str(result["selection_id"])]
    assert rows[1]["source"] == "repaired"
    assert float(rows[1]["x_robot_mm"]) == pytest.approx(repaired["robot_mm"][0])
    assert float(rows[1]["x_measured_robot_mm"]) == pytest.approx(repaired["measured_robot_mm"][0])


def test_epipolar_curve_passes_through_the_true_match(console):
    body = true_selection(console)
    u, v = body["left"][2]
    curve = request(console, "GET", f"/api/v1/epipolar?cam=left&u={u}&v={v}", "viewer").json()
    points = np.array(curve["points"])
    assert curve["other"] == "right" and len(points) > 10
    assert np.min(np.linalg.norm(points - body["right"][2], axis=1)) < 5.0  # samples are ~5 px apart


def test_sim_truth_teats_cow_and_projections(console):
    truth = request(console, "GET", "/api/v1/sim/truth", "viewer").json()
    assert len(truth["tips_mm"]) == 4 and len(truth["cups"]) == 4
    assert set(truth["cameras"]) == {"left", "right"} and truth["cameras"]["left"]["width_px"] == 1360
    moved = (np.array(truth["tips_mm"]) + [10.0, 0.0, 5.0]).tolist()
    answer = request(console, "PUT", "/api/v1/sim/teats", "operator", {"tips_mm": moved}).json()
    np.testing.assert_allclose(answer["tips_mm"], moved, atol=1e-3)
    cow = request(console, "POST", "/api/v1/sim/cow", "operator", {"seed": 5}).json()
    assert cow["seed"] == 5 and not np.allclose(cow["tips_mm"], moved)
    request(console, "PUT", "/api/v1/sim/teats", "operator", {"tips_mm": truth["tips_mm"]})
    projections = request(console, "GET", "/api/v1/sim/projections", "viewer").json()
    assert np.array(projections["left"]).shape == (4, 2)


def test_sim_endpoints_are_404_in_hardware_mode(console, monkeypatch):
    from server.services import Services

    monkeypatch.setattr(Services, "is_sim", property(lambda self: False))
    for method, path in (("GET", "/api/v1/sim/truth"), ("PUT", "/api/v1/sim/teats"), ("POST", "/api/v1/sim/cow"),
                         ("GET", "/api/v1/sim/projections")):
        assert request(console, method, path, "admin", {"tips_mm": [], "seed": 1}).status_code == 404


def test_state_has_the_devices(console):
    state = request(console, "GET", "/api/v1/state", "viewer").json()
    assert {"robot", "effector", "cups", "vacuum", "job", "faults", "estop"} <= set(state)
    assert len(state["robot"]["T_robot_flange"]) == 4
    assert len(state["effector"]["linear_mm"]) == 4 and len(state["effector"]["servo_rad"]) == 4
    assert "vacuum_pad_1" in state["vacuum"]


def test_estop_latches_for_a_viewer_and_reset_clears(console):
    stopped = request(console, "POST", "/api/v1/estop", "viewer")
    assert stopped.status_code == 200 and stopped.json()["latched"] is True
    assert console.services.estop_state()["latched"] is True
    kinds = [r[0] for r in console.services.db.connection().execute(
        "SELECT kind FROM session_records WHERE session_id = ?", (console.services.recorder.session_id,))]
    assert "estop" in kinds
    assert request(console, "POST", "/api/v1/reset", "viewer").status_code == 403
    assert request(console, "POST", "/api/v1/reset", "operator").status_code == 200
    assert console.services.estop_state()["latched"] is False


def test_export_csv_has_a_row_per_teat(console):
    result = request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).json()
    session = request(console, "GET", "/api/v1/sessions", "viewer").json()["current"]
    text = request(console, "GET", f"/api/v1/sessions/{session}/export.csv", "viewer").text
    rows = [r for r in csv.DictReader(io.StringIO(text)) if r["record_id"] == str(result["selection_id"])]
    assert [r["teat"] for r in rows] == ["1", "2", "3", "4"]
    assert float(rows[0]["x_robot_mm"]) == pytest.approx(result["teats"][0]["robot_mm"][0])
    assert request(console, "GET", "/api/v1/sessions/999999/export.csv", "viewer").status_code == 404


def test_mjpeg_stream_gives_whole_jpeg_frames(console):
    with console.client.stream("GET", "/api/v1/cameras/left/stream?max_frames=2",
                               headers=console.headers("viewer")) as stream:
        assert stream.headers["content-type"].startswith("multipart/x-mixed-replace")
        data = b"".join(stream.iter_bytes())
    parts = [p for p in data.split(b"--mothershipframe\r\n") if p]
    assert len(parts) == 2
    ids = []
    for part in parts:
        head, _, jpeg = part.partition(b"\r\n\r\n")
        ids.append(int(head.split(b"X-Frame-Id: ")[1].split(b"\r\n")[0]))
        image = cv2.imdecode(np.frombuffer(jpeg.removesuffix(b"\r\n"), np.uint8), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (1024, 1360)
    assert ids[1] > ids[0]


def test_websocket_events(console):
    from starlette.websockets import WebSocketDisconnect

    console.client.cookies.clear()
    with pytest.raises(WebSocketDisconnect) as refused:
        with console.client.websocket_connect("/api/v1/ws") as ws:
            ws.receive_json()
    assert refused.value.code == 4401
    with console.client.websocket_connect(f"/api/v1/ws?token={console.tokens['viewer']}") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["data"]["role"] == "viewer"
        request(console, "POST", "/api/v1/selection", "operator", true_selection(console))
        request(console, "POST", "/api/v1/estop", "viewer")
        seen = set()
        for _ in range(200):
            message = ws.receive_json()
            assert set(message) >= {"type", "data"}
            seen.add(message["type"])
            if {"selection", "estop"} <= seen:
                break
        assert {"selection", "estop"} <= seen
        ws.send_text(json.dumps({"type": "ping", "data": 7}))
        for _ in range(200):
            message = ws.receive_json()
            if message["type"] == "pong":
                assert message["data"] == 7
                break
        else:
            pytest.fail("no pong")
    request(console, "POST", "/api/v1/reset", "operator")


def test_camera_websocket_sends_id_and_jpeg(console):
    with console.client.websocket_connect("/api/v1/cameras/right/ws", headers=console.headers("viewer")) as ws:
        data = ws.receive_bytes()
    (frame_id,) = struct.unpack(">Q", data[:8])
    assert frame_id >= 1 and data[8:10] == b"\xff\xd8"  # a JPEG starts with SOI


# ---- bad input: 422 with a message naming the field; nothing reaches a device --------------------

def _bad_selection(console, change):
    body = true_selection(console)
    change(body)
    return body


BAD_SELECTIONS = {
    "three points": (lambda b: b.update(left=b["left"][:3]), "left"),
    "five points": (lambda b: b.update(right=b["right"] + [[1.0, 1.0]]), "right"),
    "a point of three numbers": (lambda b: b["left"].__setitem__(1, [1.0, 2.0, 3.0]), "left"),
    "a string pixel": (lambda b: b["left"].__setitem__(1, ["a", 2.0]), "left"),
    "outside the image": (lambda b: b["left"].__setitem__(2, [1360.5, 10.0]), "left[2]"),
    "negative pixel": (lambda b: b["right"].__setitem__(0, [-0.5, 10.0]), "right[0]"),
    "frame no longer buffered": (lambda b: b.update(frame_id=10**9), "frame_id"),
    "negative sigma": (lambda b: b.update(sigma_px=-1.0), "sigma_px"),
    "not positive definite": (lambda b: b.update(covariance_px2=[[1.0, 0.0], [0.0, -1.0]]), "covariance_px2"),
    "not symmetric": (lambda b: b.update(covariance_px2=[[1.0, 0.5], [0.0, 1.0]]), "covariance_px2"),
    "unknown field": (lambda b: b.update(camera="middle"), "camera"),
    "missing frame id": (lambda b: b.pop("frame_id"), "frame_id"),
}


@pytest.mark.parametrize("case", list(BAD_SELECTIONS))
def test_bad_selection_is_422_naming_the_field(console, case):
    change, field = BAD_SELECTIONS[case]
    response = request(console, "POST", "/api/v1/selection", "operator", _bad_selection(console, change))
    assert response.status_code == 422, response.text
    assert response.json()["message"].startswith(field), response.json()


def test_nan_in_json_is_422_naming_the_field(console):
    body = true_selection(console)
    text = json.dumps(body).replace(str(body["left"][3][0]), "NaN", 1)
    assert "NaN" in text
    console.client.cookies.clear()
    response = console.client.post("/api/v1/selection", content=text,
                                   headers={**console.headers("operator"), "content-type": "application/json"})
    assert response.status_code == 422 and response.json()["message"].startswith("left")
    tips = np.array(truth_tips(console)).tolist()
    text = json.dumps({"tips_mm": tips}).replace(str(tips[2][1]), "Infinity", 1)
    for path in ("/api/v1/sim/teats", "/api/v1/cows/C9/pattern"):
        response = console.client.put(path, content=text,
                                      headers={**console.headers("operator"), "content-type": "application/json"})
        assert response.status_code == 422 and response.json()["message"].startswith("tips_mm")


@pytest.mark.parametrize("method,path,body,field", [
    ("GET", "/api/v1/cameras/middle/frame.jpg", None, "cam"),
    ("GET", "/api/v1/cameras/middle/frame.png", None, "cam"),
    ("GET", "/api/v1/cameras/middle/stream", None, "cam"),
    ("GET", "/api/v1/cameras/left/frame.jpg?frame_id=999999999", None, "frame_id"),
    ("GET", "/api/v1/cameras/left/frame.png?frame_id=-3", None, "frame_id"),
    ("GET", "/api/v1/sim/projections?frame_id=999999999", None, "frame_id"),
    ("POST", "/api/v1/cameras/freeze", {"frozen": "maybe"}, "frozen"),
    ("GET", "/api/v1/epipolar?cam=middle&u=1&v=1", None, "cam"),
    ("GET", "/api/v1/epipolar?cam=left&u=nan&v=1", None, "u"),
    ("GET", "/api/v1/epipolar?cam=left&u=5000&v=1", None, "u"),
    ("PUT", "/api/v1/cows/C9/pattern", {"tips_mm": [[0, 0, 0]] * 3}, "tips_mm"),
    ("PUT", "/api/v1/cows/C9/pattern", {"tips_mm": [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]}, "tips_mm"),
    ("PUT", "/api/v1/cows/bad!tag/pattern", {"tips_mm": [[0, 0, 0], [90, 0, 0], [0, 90, 0], [90, 90, 0]]}, "tag"),
    ("POST", "/api/v1/cows/bad!tag/arrive", None, "tag"),
    ("PUT", "/api/v1/sim/teats", {"tips_mm": [[1, 2]] * 4}, "tips_mm"),
    ("PUT", "/api/v1/sim/teats", {"tips_mm": [[1600, 0, 600]] * 3 + [[1e7, 0, 600]]}, "tips_mm[3]"),
    ("POST", "/api/v1/sim/cow", {"seed": -1}, "seed"),
    ("POST", "/api/v1/sim/cow", {"seed": "x"}, "seed"),
    ("POST", "/api/v1/auth/tokens", {"role": "superuser"}, "role"),
])
def test_bad_input_is_422_naming_the_field(console, method, path, body, field):
    response = request(console, method, path, "admin", body)
    assert response.status_code == 422, response.text
    assert response.json()["message"].startswith(field), response.json()


def test_no_bad_input_moved_anything_or_broke_the_server(console):
    before = np.array(console.services.lab.robot.pose())
    for body in ({"frame_id": 1, "left": [[float("1e308")] * 2] * 4, "right": [[0, 0]] * 4},
                 {"frame_id": -1}, [], "text", {"left": None}):
        assert request(console, "POST", "/api/v1/selection", "operator", body).status_code == 422
    assert request(console, "POST", "/api/v1/selection", "operator", content=b"{not json").status_code == 422
    huge = b'{"frame_id": 1, "left": [' + b"[1.0, 2.0], " * 100_000 + b'[1, 2]], "right": []}'
    assert request(console, "POST", "/api/v1/selection", "operator", content=huge).status_code == 413

    def chunks():
        for _ in range(100):
            yield b" " * 10_000

    assert request(console, "PUT", "/api/v1/sim/teats", "operator", content=chunks()).status_code == 413
    assert request(console, "GET", "/api/v1/health", None).json()["status"] == "ok"
    np.testing.assert_allclose(console.services.lab.robot.pose(), before, atol=1e-6)


# ---- a real job on the twins ------------------------------------------------------------------

def _wait_job(console, job_id, timeout_s=180.0, until=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = request(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json()
        if until is not None and until(job):
            return job
        if job.get("finished") or job.get("state") in ("done", "aborted", "fault", "failed", "succeeded"):
            return job
        time.sleep(0.2)
    pytest.fail(f"job {job_id} did not end in {timeout_s} s: {job}")


def test_apply_runs_a_job_with_live_state_and_estop_stops_the_next(console):
    from server.executor import return_cups_to_stand

    return_cups_to_stand(console.services.lab)
    assert request(console, "POST", "/api/v1/cows/DAISY-3/arrive", "operator").status_code == 200
    assert request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    settings = console.services.settings
    at_rest = request(console, "GET", "/api/v1/state", "viewer").json()["monitor"]
    # at rest the devices are read at state_hz and the state sent at idle_state_hz; a job raises both
    assert (at_rest["sample_hz"], at_rest["publish_hz"]) == (settings.state_hz, settings.idle_state_hz)
    with console.client.websocket_connect("/api/v1/ws", headers=console.headers("viewer")) as ws:
        ws.receive_json()
        started = request(console, "POST", "/api/v1/apply", "operator")
        assert started.status_code == 202, started.text
        job_id = started.json()["job_id"]
        assert request(console, "POST", "/api/v1/apply", "operator").status_code == 409  # one job at a time
        running_states, job_events = [], []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            message = ws.receive_json()
            if message["type"] == "state" and (message["data"].get("job") or {}).get("running"):
                running_states.append((message["t"], message["data"]["monitor"]["published"]))
                rates = message["data"]["monitor"]
                assert (rates["sample_hz"], rates["publish_hz"]) == (settings.job_state_hz, settings.job_state_hz)
            elif message["type"] == "job":
                job_events.append(message["data"].get("type"))
        # Which rates the monitor runs at is what this test checks (job_state_hz in every message above); the
        # rate a viewer sees is a figure, the soak bench's, on a real serve. Timed here, inside a pytest worker
        # that hosts many consoles in turn, it measured that process: CI saw 2.7 s between two publishes (the
        # monitor's own count +1) where the same test alone under two CPU hogs never stalled compose.
        assert len(running_states) >= 2, running_states
        assert running_states[-1][1] > running_states[0][1], running_states
        assert job_events  # job steps are pushed
    job = _wait_job(console, job_id)
    assert job["state"] == "done", {k: job.get(k) for k in ("state", "reason", "result", "fault", "error", "steps")}
    listed = request(console, "GET", "/api/v1/jobs", "viewer").json()["jobs"]
    assert job_id in [j["job_id"] for j in listed]
    assert job["cow_tag"] == "DAISY-3"  # the history says whose cups these were
    kinds = {r[0] for r in console.services.db.connection().execute(
        "SELECT kind FROM session_records WHERE job_id = ?", (job_id,))}
    assert "job" in kinds

    return_cups_to_stand(console.services.lab)
    assert request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    second = request(console, "POST", "/api/v1/apply", "operator").json()["job_id"]
    _wait_job(console, second, 30.0, until=lambda j: j.get("state") not in ("idle", None))
    assert request(console, "POST", "/api/v1/estop", "viewer").status_code == 200
    stopped = _wait_job(console, second, 30.0)
    assert stopped["state"] == "aborted", stopped
    assert request(console, "POST", "/api/v1/apply", "operator").status_code == 409  # latched
    assert request(console, "POST", "/api/v1/reset", "operator").status_code == 200


def test_without_an_executor_jobs_are_503_and_estop_still_stops_the_drivers(console, monkeypatch):
    monkeypatch.setattr(console.services, "executor", None)
    assert request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).status_code == 200
    assert request(console, "POST", "/api/v1/apply", "operator").status_code == 503
    assert request(console, "GET", "/api/v1/jobs", "viewer").status_code == 503
    stopped = request(console, "POST", "/api/v1/estop", "viewer").json()
    assert stopped["latched"] and {"robot", "linear", "servo_1", "servo_4"} <= set(stopped["stopped"]), stopped
    assert request(console, "POST", "/api/v1/reset", "operator").status_code == 200
    assert console.services.estop_state()["latched"] is False


@pytest.mark.parametrize("method", ["midpoint", "dlt", "optimal"])
def test_every_triangulation_method_finds_the_true_tips(console, monkeypatch, method):
    monkeypatch.setattr(console.services.settings, "selection_method", method)
    result = request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).json()
    assert result["method"] == method
    np.testing.assert_allclose([t["robot_mm"] for t in result["teats"]], truth_tips(console), atol=1.0)


def test_a_bug_behind_an_endpoint_is_a_500_fault_not_a_crash(console, monkeypatch):
    from fastapi.testclient import TestClient

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(console.services, "epipolar", broken)
    # Not entered as a context manager: no second lifespan, the running app's services answer.
    client = TestClient(console.client.app, raise_server_exceptions=False)
    answer = client.get("/api/v1/epipolar?cam=left&u=1&v=1", headers=console.headers("viewer"))
    assert answer.status_code == 500 and "ZeroDivisionError" in answer.json()["message"]
    assert any(f["source"] == "server" and "a bug" in f["message"] for f in console.services.faults)
    assert request(console, "GET", "/api/v1/health", None).json()["status"] == "ok"
