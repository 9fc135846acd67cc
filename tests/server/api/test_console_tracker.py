"""Selections of the cow in the stall feed the console's Kalman tracker; the state carries it."""

import numpy as np
import pytest

from server.teat_tracking import ConsoleTracker
from tests.server.api.test_api import request, true_selection, truth_tips
from tests.waiting import wait_for


def test_selections_feed_the_tracker_and_a_new_cow_restarts_it(console):
    assert request(console, "POST", "/api/v1/cows/TRACK-1/arrive", "operator").status_code == 200
    tracked = []
    for _ in range(3):
        selection = true_selection(console)
        body = request(console, "POST", "/api/v1/selection", "operator", selection).json()
        tracked.append(body["tracked"])
        wait_for(lambda: console.frame_id() > selection["frame_id"], 30.0,
                 f"a frame after {selection['frame_id']}")  # each selection on its own frame
    assert [t["updates"] for t in tracked] == [1, 2, 3] and tracked[-1]["cow"] == "TRACK-1"
    np.testing.assert_allclose(np.array(tracked[-1]["tips_mm"]), np.array(truth_tips(console)), atol=2.0)
    assert all(s > 0 for row in tracked[-1]["sigma_mm"] for s in row)
    # GET /state answers the monitor's latest snapshot (composed each tick, nudged by the selection): wait for it
    state = wait_for(lambda: (lambda s: s if (s.get("tracker") or {}).get("updates") == 3 else None)(
        request(console, "GET", "/api/v1/state", "viewer").json()), 30.0, "a state whose tracker has 3 updates")
    assert state["tracker"]["cow"] == "TRACK-1"
    assert request(console, "POST", "/api/v1/cows/TRACK-2/arrive", "operator").status_code == 200
    body = request(console, "POST", "/api/v1/selection", "operator", true_selection(console)).json()
    assert body["tracked"]["updates"] == 1 and body["tracked"]["cow"] == "TRACK-2"


def test_a_jump_far_from_the_prediction_starts_again():
    tracker = ConsoleTracker()
    tips = np.array([[1595.0, 102.0, 674.0], [1725.0, 142.0, 677.0], [1595.0, 12.0, 674.0], [1725.0, -28.0, 677.0]])
    cov = np.broadcast_to(np.eye(3), (4, 3, 3))
    tracker.update(tips, cov, 0.0)
    assert tracker.update(tips + 0.3, cov, 0.5)["updates"] == 2
    moved = tracker.update(tips + [60.0, 0.0, 0.0], cov, 1.0)
    assert moved["updates"] == 1 and moved["restarted"] == "measurement far from the prediction"
    with pytest.raises(ValueError):
        tracker.update(np.full((4, 3), np.nan), cov, 2.0)
