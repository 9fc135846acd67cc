"""POST /api/v1/sim/cow picks the scene a cow is drawn in (lab or parlour); GET says which it is."""

from __future__ import annotations

import time

import numpy as np

from tests.server.api.conftest import call


def _next_frame(console, after: int, timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame_id = console.frame_id()
        if frame_id > after:
            return frame_id
        time.sleep(0.05)
    raise AssertionError(f"no camera frame after {after} in {timeout_s} s")


def test_a_cow_in_the_parlour_scene_and_back_in_the_lab(console):
    before = console.frame_id()
    answer = call(console, "POST", "/api/v1/sim/cow", body={"seed": 3, "scene": "parlour"})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["seed"] == 3 and body["scene"] == "parlour" and len(body["tips_mm"]) == 4
    assert 115.0 <= body["hock_width_mm"] <= 256.0
    world = console.services.lab.world
    assert world.scene_kind == "parlour"
    np.testing.assert_allclose(body["tips_mm"], world.true_tips_robot(), atol=15.0)  # she sways meanwhile

    now = call(console, "GET", "/api/v1/sim/cow", "viewer").json()
    assert now["seed"] == 3 and now["scene"] == "parlour"
    assert call(console, "GET", "/api/v1/sim/truth", "viewer").json()["scene"] == "parlour"

    # the cameras draw her: the projections of a frame rendered since are her tips
    frame_id = _next_frame(console, before)
    projections = call(console, "GET", f"/api/v1/sim/projections?frame_id={frame_id}", "viewer").json()
    assert np.all(np.isfinite(np.array(projections["left"])))

    lab = call(console, "POST", "/api/v1/sim/cow", body={"seed": 3}).json()
    assert lab["scene"] == "lab"  # the configured default (config/world.toml: scene = "lab")
    assert call(console, "GET", "/api/v1/sim/cow", "viewer").json()["scene"] == "lab"
    explicit = call(console, "POST", "/api/v1/sim/cow", body={"seed": 4, "scene": "lab"}).json()
    assert explicit["scene"] == "lab" and explicit["seed"] == 4


def test_a_bad_scene_is_422_naming_it(console):
    for scene in ("barn", 3, ""):
        response = call(console, "POST", "/api/v1/sim/cow", body={"seed": 3, "scene": scene})
        assert response.status_code == 422, response.text
        assert response.json()["message"].startswith("scene"), response.json()


def test_the_scene_is_for_operators_and_the_state_for_viewers(console):
    assert call(console, "POST", "/api/v1/sim/cow", "viewer", {"seed": 3, "scene": "parlour"}).status_code == 403
    assert call(console, "GET", "/api/v1/sim/cow", None).status_code == 401
    assert call(console, "GET", "/api/v1/sim/cow", "viewer").status_code == 200
