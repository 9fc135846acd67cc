"""POST /api/v1/teats/detect on the real console (a simulated lab with its drivers on ptys to the
twins, rendered cameras, real SQLite): the detected pixels go into POST /api/v1/selection as they
are and give the selection clicking the true projections gives; a frame not buffered is 422; the
operator role is required."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.server.api.conftest import Console
from tests.server.api.test_api import request, true_selection


def frozen_frame(console: Console, newer_than: int | None = None) -> int:
    """Freeze the feeds on a pair grabbed after `newer_than` (so after a change of the scene)."""
    request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})
    deadline = time.monotonic() + 60.0
    while newer_than is not None and console.frame_id() <= newer_than + 1:
        assert time.monotonic() < deadline, "no new frame in 60 s"
        time.sleep(0.05)
    frozen = request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": True})
    assert frozen.status_code == 200, frozen.text
    return frozen.json()["frame_id"]


@pytest.fixture
def frame(console):
    yield frozen_frame(console)
    request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})


def detect(console: Console, body: dict | None, role: str | None = "operator"):
    return request(console, "POST", "/api/v1/teats/detect", role, body)


def selection_from(detection: dict) -> dict:
    return {"frame_id": detection["frame_id"], "left": [t["left"] for t in detection["teats"]],
            "right": [t["right"] for t in detection["teats"]], "snap": False}


def check_same_selection(console: Console, frame_id: int) -> dict:
    found = detect(console, {"frame_id": frame_id})
    assert found.status_code == 200, found.text
    detection = found.json()
    assert detection["frame_id"] == frame_id
    assert [t["id"] for t in detection["teats"]] == [1, 2, 3, 4]
    assert [t["source"] for t in detection["teats"]] == ["stereo"] * 4, detection
    assert detection["candidates"]["left"] >= 4 and detection["candidates"]["right"] >= 4
    assert detection["elapsed_ms"] > 0
    truth = true_selection(console, frame_id)
    for side in ("left", "right"):
        for teat, true_px in zip(detection["teats"], truth[side]):
            assert np.hypot(*(np.array(teat[side]) - true_px)) < 1.0, (side, teat, true_px)
    for teat in detection["teats"]:
        assert 0.5 < teat["score"] <= 1.0 and len(teat["sigma_mm"]) == 3
    detected = request(console, "POST", "/api/v1/selection", "operator", selection_from(detection))
    assert detected.status_code == 200, detected.text
    clicked = request(console, "POST", "/api/v1/selection", "operator", truth)
    assert clicked.status_code == 200, clicked.text
    detected, clicked = detected.json(), clicked.json()
    # the selection took the pixels as they were sent and computed what the detection reported
    assert detected["pixels"]["left"]["used"] == [np.round(t["left"], 4).tolist() for t in detection["teats"]]
    for teat, selected in zip(detection["teats"], detected["teats"]):
        assert np.allclose(teat["robot_mm"], selected["robot_mm"], atol=2e-3), (teat, selected)
        assert np.allclose(teat["sigma_mm"], selected["sigma_mm"], atol=2e-4), (teat, selected)
    # ... and the same selection as the eight true clicks
    for a, b in zip(detected["teats"], clicked["teats"]):
        assert np.linalg.norm(np.subtract(a["robot_mm"], b["robot_mm"])) < 0.5, (a, b)
    assert detected["misidentification"]["status"] == clicked["misidentification"]["status"]
    assert detected["usable"] == clicked["usable"]
    assert detected["placement"]["reachable"] == clicked["placement"]["reachable"]
    assert np.linalg.norm(np.subtract(detected["placement"]["centroid_mm"], clicked["placement"]["centroid_mm"])) < 0.5
    assert abs(detected["placement"]["phi_deg"] - clicked["placement"]["phi_deg"]) < 0.5
    return detection


def test_detected_pixels_make_the_selection_the_true_clicks_make_on_the_rig(console, frame):
    check_same_selection(console, frame)


@pytest.mark.parametrize("cow", [4, 23])
def test_detected_pixels_make_the_selection_the_true_clicks_make_on_a_herd_cow(console, cow):
    before = console.frame_id()
    answer = request(console, "POST", "/api/v1/sim/cow", "operator", {"seed": cow})
    assert answer.status_code == 200, answer.text
    try:
        check_same_selection(console, frozen_frame(console, newer_than=before))
    finally:
        request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})


def test_with_her_stored_pattern_in_the_stall_the_labels_are_hers(console):
    before = console.frame_id()
    assert request(console, "POST", "/api/v1/sim/cow", "operator", {"seed": 9}).status_code == 200
    try:
        frame_id = frozen_frame(console, newer_than=before)
        tips = console.client.get("/api/v1/sim/truth", headers=console.headers("viewer")).json()["tips_mm"]
        stored = request(console, "PUT", "/api/v1/cows/DETECT-9/pattern", "operator", {"tips_mm": tips})
        assert stored.status_code == 200, stored.text
        assert request(console, "POST", "/api/v1/cows/DETECT-9/arrive", "operator").status_code == 200
        detection = check_same_selection(console, frame_id)
        assert detection["cow"] == "DETECT-9"
    finally:
        request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})


def test_the_newest_pair_when_no_frame_is_named(console):
    for body in ({}, None):
        answer = detect(console, body)
        assert answer.status_code == 200, answer.text
        assert answer.json()["frame_id"] >= 0 and len(answer.json()["teats"]) == 4


def test_a_frame_not_buffered_is_422_naming_frame_id(console):
    answer = detect(console, {"frame_id": 10**9})
    assert answer.status_code == 422, answer.text
    assert "frame_id" in answer.text and "not in the recent-frames buffer" in answer.text


@pytest.mark.parametrize("body", [{"frame_id": -1}, {"frame_id": "one"}, {"frame": 3}])
def test_a_bad_body_is_422(console, body):
    assert detect(console, body).status_code == 422


@pytest.mark.parametrize("role,status", [(None, 401), ("viewer", 403)])
def test_the_operator_role_is_required(console, role, status):
    answer = detect(console, {}, role=role)
    assert answer.status_code == status, answer.text


# --- the parlour scene: rounded teats with no hole (the tip inside the end's outline) ---------------

PARLOUR_FOUND_PX = 10.0   # server/bench/bench_detect.py's: ~3 mm at the teats' depth
PARLOUR_TIP_MM = 6.0


def parlour_frame(console: Console, cow: int) -> int:
    """Cow `cow` drawn in the parlour, arrived under a tag of her own (no stored pattern), a frame of her frozen."""
    arrived = request(console, "POST", f"/api/v1/cows/PARLOUR-{cow}/arrive", "operator")
    assert arrived.status_code == 200, arrived.text
    before = console.frame_id()
    answer = request(console, "POST", "/api/v1/sim/cow", "operator", {"seed": cow, "scene": "parlour"})
    assert answer.status_code == 200, answer.text
    assert answer.json()["scene"] == "parlour"
    return frozen_frame(console, newer_than=before)


@pytest.mark.parametrize("cow", [3, 21])
def test_parlour_detected_pixels_make_the_selection_the_true_clicks_make(console, cow):
    """scene "parlour": the four teats, each reported at its own true tip's projection within 10 px;
    the selection of those pixels computes what the detection reported, and what clicking the true
    projections gives within a few mm (the same placement, reachability and usability)."""
    try:
        frame_id = parlour_frame(console, cow)
        found = detect(console, {"frame_id": frame_id, "scene": "parlour"})
        assert found.status_code == 200, found.text
        detection = found.json()
        assert detection["scene"] == "parlour" and detection["frame_id"] == frame_id
        assert [t["source"] for t in detection["teats"]] == ["stereo"] * 4, detection
        truth = true_selection(console, frame_id)
        for side in ("left", "right"):
            for teat, true_px in zip(detection["teats"], truth[side]):
                assert np.hypot(*(np.array(teat[side]) - true_px)) < PARLOUR_FOUND_PX, (side, teat, true_px)
        detected = request(console, "POST", "/api/v1/selection", "operator", selection_from(detection))
        assert detected.status_code == 200, detected.text
        clicked = request(console, "POST", "/api/v1/selection", "operator", truth)
        assert clicked.status_code == 200, clicked.text
        detected, clicked = detected.json(), clicked.json()
        for teat, selected in zip(detection["teats"], detected["teats"]):
            assert np.allclose(teat["robot_mm"], selected["robot_mm"], atol=2e-3), (teat, selected)
        errors = [np.linalg.norm(np.subtract(a["robot_mm"], b["robot_mm"]))
                  for a, b in zip(detected["teats"], clicked["teats"])]
        assert max(errors) < PARLOUR_TIP_MM and float(np.median(errors)) < 2.0, errors
        assert detected["usable"] == clicked["usable"]
        assert detected["placement"]["reachable"] == clicked["placement"]["reachable"]
        assert np.linalg.norm(np.subtract(detected["placement"]["centroid_mm"], clicked["placement"]["centroid_mm"])) < 3.0
        assert abs(detected["placement"]["phi_deg"] - clicked["placement"]["phi_deg"]) < 2.0
    finally:
        request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})


def test_the_scene_comes_from_the_request_else_the_console_setting_never_the_world(console):
    """The world draws her in the parlour; a request naming no scene looks as the console's
    detect_scene setting says (the lab's by default: no holed tips here), "auto" finds her teats."""
    settings = console.services.settings
    try:
        frame_id = parlour_frame(console, 21)
        assert settings.detect_scene == "lab"
        default = detect(console, {"frame_id": frame_id}).json()
        assert default["scene"] == "lab"
        # the lab finder looks for holes: it does not find her four teats (it may take a dark fleck
        # or two of her skin for a hole: that is the wrong scene asked for, not a world's leak)
        assert sum(t["source"] == "stereo" for t in default["teats"]) < 4, default["teats"]
        auto = detect(console, {"frame_id": frame_id, "scene": "auto"}).json()
        assert auto["scene"] == "parlour" and [t["source"] for t in auto["teats"]] == ["stereo"] * 4
        settings.detect_scene = "parlour"
        assert detect(console, {"frame_id": frame_id}).json()["scene"] == "parlour"
    finally:
        settings.detect_scene = "lab"
        request(console, "POST", "/api/v1/cameras/freeze", "operator", {"frozen": False})


@pytest.mark.parametrize("scene", ["barn", "", 3])
def test_an_unknown_scene_is_422(console, scene):
    answer = detect(console, {"scene": scene})
    assert answer.status_code == 422 and "scene" in answer.text, answer.text


def test_the_detect_scene_setting_is_checked(tmp_path):
    from pydantic import ValidationError  # noqa: PLC0415

    from server.settings import Settings  # noqa: PLC0415

    assert Settings(data_dir=tmp_path).detect_scene == "lab"
    assert Settings(data_dir=tmp_path, detect_scene="parlour").detect_scene == "parlour"
    with pytest.raises(ValidationError, match="detect_scene"):
        Settings(data_dir=tmp_path, detect_scene="auto")
