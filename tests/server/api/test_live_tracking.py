"""The console's live teat tracking (issue 15): after a selection the tips are measured again in every
new pair, shown in /state, and Apply follows them. A real console (twins on ptys, rendered cameras);
the world's truth (`/api/v1/sim/*`) only scores."""

from __future__ import annotations

import numpy as np

from server.executor import return_cups_to_stand
from tests.server.api.conftest import call
from tests.waiting import wait_for

CONSOLE_SETTINGS = {"camera_min_period_s": 0.2, "viser_port": 0}  # a real 3D view


def _tracking(console) -> dict:
    return call(console, "GET", "/api/v1/state", "viewer").json()["tracking"]


def _tracking_of(console, selection: dict, what: str) -> dict:
    """The /state tracking of this selection's cow with all four tips measured in a pair newer than it."""
    return wait_for(lambda: (t := _tracking(console)) and t.get("cow") == selection["cow"] and t.get("following")
                    and t.get("time_s", -1.0) > selection["timestamp_s"] and all(t.get("measured", [])) and t,
                    timeout_s=60.0, what=what, poll_s=0.1)


def _select_true_tips(console, seed: int, tag: str, scene: str = "lab") -> dict:
    assert call(console, "POST", "/api/v1/sim/cow", body={"seed": seed, "scene": scene}).status_code == 200
    assert call(console, "POST", f"/api/v1/cows/{tag}/arrive").status_code == 200
    before = console.frame_id()  # rendered, perhaps, before she came in: click on a pair of her
    frame_id = wait_for(lambda: console.frame_id() > before + 1 and console.frame_id(), timeout_s=30.0,
                        what="a pair rendered after the cow came in", poll_s=0.05)
    truth = call(console, "GET", f"/api/v1/sim/projections?frame_id={frame_id}", "viewer").json()
    rng = np.random.default_rng(seed)  # a careful operator: 0.5 px from the true holes
    body = {"frame_id": truth["frame_id"], "snap": False,
            "left": (np.array(truth["left"]) + rng.normal(0.0, 0.5, (4, 2))).tolist(),
            "right": (np.array(truth["right"]) + rng.normal(0.0, 0.5, (4, 2))).tolist()}
    selected = call(console, "POST", "/api/v1/selection", body=body)
    assert selected.status_code == 200, selected.text
    return selected.json()


def test_after_a_selection_every_new_pair_is_measured_on_the_holes(console):
    selection = _select_true_tips(console, 3, "TRACK-3")
    first = _tracking_of(console, selection, "a tracked pair with all four tips measured")
    later = wait_for(lambda: (t := _tracking(console)) and t.get("pairs", 0) >= 3 and t.get("rate_hz")
                     and t.get("time_s", -1.0) > first["time_s"] and t,
                     timeout_s=30.0, what="three tracked pairs, a rate, and a pair newer than the first", poll_s=0.1)
    assert first["following"] and first["cow"] == "TRACK-3" and first["stopped"] is None
    truth = call(console, "GET", f"/api/v1/sim/projections?frame_id={first['frame_id']}", "viewer").json()
    error_px = np.concatenate([np.linalg.norm(np.array(first["pixels"][side]) - np.array(truth[side]), axis=1)
                               for side in ("left", "right")])
    # On the holes themselves, not on the 0.5 px clicks: ~0.03 px, except where the render put a glint
    # over part of a hole's rim, which pulls that centroid by up to ~0.7 px (measured on 64 holes:
    # median 0.024 px, p95 0.52 px).
    assert np.all(error_px < 1.0) and np.sum(error_px < 0.1) >= 4, error_px
    assert np.all(np.array(first["sigma_mm"]) < 1.0) and first["age_s"] == [0.0] * 4
    assert later["rate_hz"] > 0 and later["latency_ms"] > 0 and later["time_s"] > first["time_s"]
    assert first["time_s"] > selection["timestamp_s"]  # newer pairs than the clicked one


def test_in_the_parlour_every_new_pair_is_measured_on_the_rounded_ends(console):
    """The console's detect_scene "parlour" and a cow drawn in the parlour (teats with no hole): the
    tracker started by the selection measures each teat's rounded end, within a few pixels of the
    true tip (the detector's parlour tips are within 10 px; the hole's 1 px does not apply)."""
    settings = console.services.settings
    try:
        settings.detect_scene = "parlour"
        selection = _select_true_tips(console, 21, "TRACK-PARLOUR", scene="parlour")
        first = _tracking_of(console, selection, "a tracked parlour pair with all four tips measured")
        truth = call(console, "GET", f"/api/v1/sim/projections?frame_id={first['frame_id']}", "viewer").json()
    finally:   # the lab's scene and a lab cow again, for the tests after this one
        settings.detect_scene = "lab"
        assert call(console, "POST", "/api/v1/sim/cow", body={"seed": 3, "scene": "lab"}).status_code == 200
    assert first["scene"] == "parlour" and first["views"] == ["stereo"] * 4, first["lost_reasons"]
    error_px = np.concatenate([np.linalg.norm(np.array(first["pixels"][side]) - np.array(truth[side]), axis=1)
                               for side in ("left", "right")])
    assert np.all(error_px < 6.0), error_px
    # an end's tip is less sure than a hole's: its σ is wider than the lab's 1 mm bound, not unbounded
    assert np.all(np.array(first["sigma_mm"]) < 3.0)


def test_the_3d_view_draws_the_tracked_tips(console):
    """Each processed pair's estimate goes to the viser scene: a centre at each tracked tip."""
    from server.scene3d import MM  # noqa: PLC0415

    scene = console.services.scene3d
    assert scene is not None and scene.is_running
    _tracking_of(console, _select_true_tips(console, 5, "TRACK-3D"), "all four tips tracked")

    def drawn_as_tracked():
        tracked = console.services.live.as_json()
        centres = np.array([np.asarray(c.position) / MM for _, c in scene._estimates])
        return tracked.get("tips_mm") is not None and np.allclose(centres, tracked["tips_mm"], atol=1e-6)
    wait_for(drawn_as_tracked, timeout_s=30.0, what="the 3D view's teat centres at the tracked tips", poll_s=0.01)
    assert all(c.visible for _, c in scene._estimates)


def test_a_new_cow_stops_the_tracking_until_her_teats_are_selected(console):
    _tracking_of(console, _select_true_tips(console, 4, "TRACK-4"), "tracking")
    assert call(console, "POST", "/api/v1/cows/TRACK-5/arrive").status_code == 200
    stopped = wait_for(lambda: (t := _tracking(console)) and not t["following"] and t, timeout_s=10.0,
                       what="the state to say the tracking stopped", poll_s=0.1)  # /state is sampled
    assert "TRACK-5 arrived" in stopped["stopped"]


def test_apply_on_a_swaying_cow_follows_the_tracked_teats_and_accounts_for_every_cup(console):
    """The executor reads the console's tracker and the arms follow it. Whether all four cups go on is
    a figure, not asserted here (the effector hides the tips from the cameras from the positioning on;
    the issue's closing notes give the console's attach figures)."""
    return_cups_to_stand(console.services.lab)
    _tracking_of(console, _select_true_tips(console, 6, "TRACK-6"), "all four tips tracked")
    started = call(console, "POST", "/api/v1/apply")
    assert started.status_code == 202, started.text
    assert started.json()["teats_tracked"] is True
    job_id = started.json()["job_id"]
    job = wait_for(lambda: (j := call(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json()).get("state")
                   in ("done", "aborted", "fault") and j, timeout_s=180.0, what="the job's end", poll_s=0.2)
    # most cups missing together abort the job (the udder moved while the cups hid the tips): an outcome,
    # like cups left off a done job, that this test accounts for rather than asserts away
    assert job["state"] == "done" or "missed together" in (job.get("reason") or ""), (job["state"], job.get("reason"))
    outcome, cups = job["outcome"], job["cups"]
    assert outcome["cups_on"] == sum(c["state"] == "attached" for c in cups) and outcome["cups"] == 4
    assert [m["cup"] for m in outcome["missed"]] == [c["cup"] for c in cups if c["state"] != "attached"]
    assert all(m["reason"] for m in outcome["missed"])
    assert (job["reason"] is None) == outcome["complete"]  # a cup left off is never a bare "done"
    assert outcome["cups_on"] + len(outcome["missed"]) == 4
    watch = job["planned"]["teat_watch"]
    assert watch["ready"] and watch["reads"] >= 3, str(watch)  # the executor read the console's tracker
    assert job["planned"]["arm_follow_updates"] >= 1  # and the arms followed what it saw
