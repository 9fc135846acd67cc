"""Teat detection on the operator page, in a real browser against the real console (issue 17 item 2):
Detect freezes and draws the four proposals with their labels and scores, Enter confirms them and the
selection is exactly what was proposed, clicking a teat's marker then somewhere else moves just that
point (the selection follows), and Apply starts the job. Then the page option: detection on live
frames and again on a new cow's arrival, until confirmed, and remembered by the browser.
"""

from __future__ import annotations

from decimal import ROUND_HALF_UP, Decimal

import numpy as np
import pytest
from playwright.sync_api import expect

from tests.browser.live_selection import cow_on_a_live_page
from tests.browser.test_operator_flow import fit, pixel_to_client, zoom_at
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

SEED, TAG = 7, "DETECT-7"
NEXT_SEED, NEXT_TAG = 11, "DETECT-11"
FINAL = ("done", "aborted", "fault", "estopped")
SCREENSHOT = "/tmp/mothership-detect-confirm.png"


@pytest.fixture(scope="module")
def operator(browser, console):
    context, page = cow_on_a_live_page(browser, console, TAG, SEED)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    for cam in ("left", "right"):  # her pairs on both feeds
        page.wait_for_function("(cam) => document.querySelector(`#feed-${cam} img.frame`).naturalWidth > 0", arg=cam,
                               timeout=30000)
    wait_for(lambda: console.api("GET", "/cameras")["latest_frame_id"] is not None, 30.0, "a pair grabbed")
    try:
        yield page
    finally:
        context.close()
    assert not errors, f"page errors: {errors}"


def score_text(score: float) -> str:
    """The page's label for a score: Number.toFixed(2) (exact value, halves up)."""
    return str(Decimal(score).quantize(Decimal("0.01"), ROUND_HALF_UP))


def round4(pixels) -> list:
    return [None if p is None else np.round(p, 4).tolist() for p in pixels]


def selection_after(page, selection_id) -> dict:
    """The page's selection once it is newer than `selection_id` (None: any)."""
    page.wait_for_function(
        "(id) => { const s = window.mothership.selection; "
        "return s && s.teats && (id === null || s.selection_id > id); }",
        arg=selection_id, timeout=20000)
    return page.evaluate("window.mothership.selection")


def test_detect_confirm_correct_one_teat_and_apply(operator, console):
    page = operator
    page.click("#detect")  # live feeds: it freezes first, as a click does
    page.wait_for_function("window.mothership.frozen && window.mothership.detection", timeout=30000)
    detection = page.evaluate("window.mothership.detection")
    frame_id = page.evaluate("window.mothership.frameId")
    assert detection["frameId"] == frame_id and detection["confirmed"] is False
    truth = console.api("GET", f"/sim/projections?frame_id={frame_id}")
    for cam in ("left", "right"):
        for teat, true_px in zip(detection["teats"], truth[cam]):
            assert teat[cam] is not None and np.hypot(*np.subtract(teat[cam], true_px)) < 1.0, (cam, teat, true_px)
        # four proposals drawn, each labelled with its number and score
        expect(page.locator(f"#feed-{cam} svg g.proposal")).to_have_count(4)
        for teat in detection["teats"]:
            label = page.locator(f"#feed-{cam} svg g.proposal.t{teat['id']} text")
            expect(label).to_have_text(f"{teat['id']} · {score_text(teat['score'])}")
    assert console.api("GET", "/teats")["selection_id"] is None  # nothing is selected before Enter

    page.keyboard.press("Enter")
    selection = selection_after(page, None)
    assert selection["frame_id"] == frame_id and selection["snap"] is False
    for cam in ("left", "right"):
        assert selection["pixels"][cam]["raw"] == round4([t[cam] for t in detection["teats"]]), cam
    for proposed, selected in zip(detection["teats"], sorted(selection["teats"], key=lambda t: t["id"])):
        assert np.allclose(proposed["robot_mm"], selected["robot_mm"], atol=2e-3), (proposed, selected)
    assert console.api("GET", "/teats")["selection_id"] == selection["selection_id"]
    expect(page.locator("#feed-left svg g.proposal")).to_have_count(0)  # now the eight points
    expect(page.locator("#feed-left svg g.marker")).to_have_count(4)
    first_score = score_text(detection["teats"][0]["score"])
    expect(page.locator("#feed-left svg g.marker.t1 text")).to_have_text(f"1 · {first_score}")

    # Correct teat 2 in the right image: click its marker, then where it should be (4 px away).
    u, v = detection["teats"][1]["right"]
    zoom_at(page, "right", *pixel_to_client(page, "right", u, v), 4.0)
    page.mouse.click(*pixel_to_client(page, "right", u, v))
    page.wait_for_function("window.mothership.correcting && window.mothership.correcting.cam === 'right' "
                           "&& window.mothership.correcting.index === 1")
    expect(page.locator("#feed-right svg circle.correcting.t2")).to_have_count(1)
    x, y = (round(c) for c in pixel_to_client(page, "right", u + 4.0, v - 3.0))  # a mouse event has whole CSS px
    expected = page.evaluate("([x, y]) => window.mothership.clientToPixel('right', x, y)", [x, y])
    page.mouse.click(x, y)
    corrected = selection_after(page, selection["selection_id"])
    moved = corrected["pixels"]["right"]["raw"]
    assert np.allclose(moved[1], expected, atol=1e-3), (moved[1], expected)
    assert 4.0 < np.hypot(*np.subtract(moved[1], (u, v))) < 6.0
    assert moved[0] == selection["pixels"]["right"]["raw"][0] and moved[2:] == selection["pixels"]["right"]["raw"][2:]
    assert corrected["pixels"]["left"]["raw"] == selection["pixels"]["left"]["raw"]  # the left image's is kept
    expect(page.locator("#feed-right svg g.marker.t2 text")).to_have_text("2")  # no longer the detection's
    expect(page.locator("#feed-right svg circle.correcting")).to_have_count(0)
    fit(page)

    # As after eight clicks: the live tracker takes over, Apply starts the job.
    page.wait_for_function("document.getElementById('tracking-status').textContent.startsWith('tracking: 4 of 4')",
                           timeout=60000)
    page.wait_for_function("!document.getElementById('apply').disabled", timeout=30000)
    page.screenshot(path=SCREENSHOT)
    page.click("#apply")
    page.wait_for_function("window.mothership.jobId !== null", timeout=15000)
    job_id = page.evaluate("window.mothership.jobId")
    job = console.api("GET", f"/jobs/{job_id}")
    assert job["job_id"] == job_id and job["state"] not in ("aborted", "fault"), job
    print(f"detection of frame {frame_id}: scores {[t['score'] for t in detection['teats']]}; job {job_id} "
          f"{job['state']}; screenshot {SCREENSHOT}")
    # Stop it (what is under test is that it started) and clear the latch for the next test.
    console.api("POST", "/estop")
    wait_for(lambda: console.api("GET", f"/jobs/{job_id}")["state"] in FINAL, 60.0, "the E-stopped job to end",
             poll_s=0.1)
    wait_for(lambda: not (console.api("GET", "/state").get("job") or {}).get("running"), 30.0,
             "the executor to be idle", poll_s=0.1)
    console.api("POST", "/reset")
    wait_for(lambda: console.api("GET", "/state")["estop"]["latched"] is False, 10.0, "/state to show the latch clear",
             poll_s=0.1)  # /state answers from the monitor's latest sample


def test_the_option_detects_on_live_frames_and_on_a_new_cow_until_confirmed(operator, console):
    page = operator
    assert page.evaluate("localStorage.getItem('mothership.autoDetect')") in (None, "off")
    assert not page.locator("#auto-detect").is_checked()  # off by default
    page.check("#auto-detect")
    # A new cow arrives: the previous cow's frozen points go and detection runs on the live frames.
    arrived_after = console.api("GET", "/cameras")["latest_frame_id"]
    console.api("POST", "/sim/cow", {"seed": NEXT_SEED})
    console.api("POST", f"/cows/{NEXT_TAG}/arrive")
    page.wait_for_function(
        "(after) => { const m = window.mothership; return !m.frozen && m.detection && m.detection.frameId > after "
        "&& !m.picks.left.some(Boolean); }", arg=arrived_after, timeout=30000)
    # ... again on newer frames (at most 2 Hz), until confirmed
    first = page.evaluate("window.mothership.detection.frameId")
    page.wait_for_function("(id) => window.mothership.detection && window.mothership.detection.frameId > id",
                           arg=first, timeout=30000)
    expect(page.locator("#feed-left svg g.proposal")).to_have_count(4)
    page.keyboard.press("Enter")  # freezes on the pair the proposals came from
    page.wait_for_function("window.mothership.detection && window.mothership.detection.confirmed", timeout=15000)
    detection = page.evaluate("window.mothership.detection")
    page.wait_for_function("(id) => { const s = window.mothership.selection; return s && s.frame_id === id; }",
                           arg=detection["frameId"], timeout=20000)
    selection = page.evaluate("window.mothership.selection")
    assert page.evaluate("window.mothership.frozen")
    assert page.evaluate("window.mothership.frameId") == detection["frameId"]
    assert console.api("GET", "/cameras")["frozen_frame_id"] == detection["frameId"]
    assert selection["cow"] == NEXT_TAG
    for cam in ("left", "right"):
        assert selection["pixels"][cam]["raw"] == round4([t[cam] for t in detection["teats"]]), cam
    # confirmed: no more detections; the option is remembered by this browser
    assert page.evaluate("window.mothership.detecting") is False
    assert page.evaluate("localStorage.getItem('mothership.autoDetect')") == "on"
    page.reload()
    page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    assert page.locator("#auto-detect").is_checked()
    page.uncheck("#auto-detect")
    assert page.evaluate("localStorage.getItem('mothership.autoDetect')") == "off"
