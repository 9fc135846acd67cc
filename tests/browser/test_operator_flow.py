"""The operator's whole round in a real browser against the real console (issue 6, "Browser tests").

One console and one signed-in operator page per module; the tests run in file order and build on
each other as an operator's session does: sign in → live feeds → zoom → click the true tips →
results within 5 mm → Apply → four cups attached → E-stop a second job → the 3D view → dashboards.
"""

from __future__ import annotations

import math
import time
import urllib.error

import numpy as np
import pytest

from tests.browser.conftest import sign_in
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

SCREENSHOT = "/tmp/mothership-operator.png"
JOB_TIMEOUT_S = 75.0


@pytest.fixture(scope="module")
def operator(browser, console):
    context, page = sign_in(browser, console, console.admin_token)
    page.on("pageerror", lambda error: print(f"page error: {error}"))
    page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    try:
        yield page
    finally:
        context.close()


def feed_signature(page, cam: str):
    """A hash of what the feed's <img> shows now (the MJPEG frame drawn into a canvas)."""
    return page.evaluate(
        """(cam) => {
          const img = document.querySelector(`#feed-${cam} img.frame`);
          if (!img.complete || !img.naturalWidth) return null;
          const c = document.createElement("canvas"); c.width = 340; c.height = 256;
          const g = c.getContext("2d"); g.drawImage(img, 0, 0, 340, 256);
          const d = g.getImageData(0, 0, 340, 256).data; let h = 0;
          for (let i = 0; i < d.length; i += 3) h = (Math.imul(h, 31) + d[i]) >>> 0;
          return h;
        }""", cam)


def view_of(page, cam: str) -> dict:
    return page.evaluate("(cam) => Object.assign({}, window.mothership.view[cam])", cam)


def expected_pixel(page, cam: str, client_x: float, client_y: float) -> tuple[float, float]:
    """The full-resolution pixel under a client point, from the view transform (s, tx, ty) and the
    viewport's geometry — computed here, independently of the page's own mapping code."""
    geometry = page.evaluate(
        """(cam) => { const vp = document.querySelector(`#feed-${cam} .viewport`); const r = vp.getBoundingClientRect();
                     return {left: r.left + vp.clientLeft, top: r.top + vp.clientTop,
                             w: r.width - 2 * vp.clientLeft, h: r.height - 2 * vp.clientTop,
                             size: window.mothership.size[cam], view: window.mothership.view[cam]}; }""", cam)
    s, tx, ty = geometry["view"]["s"], geometry["view"]["tx"], geometry["view"]["ty"]
    W, H = geometry["size"]
    u = (client_x - geometry["left"] - tx) / (geometry["w"] * s) * W - 0.5
    v = (client_y - geometry["top"] - ty) / (geometry["h"] * s) * H - 0.5
    return u, v


def pixel_to_client(page, cam: str, u: float, v: float) -> tuple[float, float]:
    x, y = page.evaluate("([cam, u, v]) => window.mothership.pixelToClient(cam, u, v)", [cam, u, v])
    return x, y


def zoom_at(page, cam: str, x: float, y: float, target_scale: float) -> None:
    page.mouse.move(x, y)
    for _ in range(12):
        if view_of(page, cam)["s"] >= target_scale:
            return
        before = view_of(page, cam)["s"]
        page.mouse.wheel(0, -1000)
        page.wait_for_function("([cam, s]) => window.mothership.view[cam].s > s", arg=[cam, before], timeout=3000)
    assert view_of(page, cam)["s"] >= target_scale


def fit(page) -> None:
    page.keyboard.press("0")
    page.wait_for_function("window.mothership.view.left.s === 1 && window.mothership.view.right.s === 1")


def distance_to_polyline(point, polyline) -> float:
    p = np.asarray(point, dtype=float)
    line = np.asarray(polyline, dtype=float)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


# --- the round -----------------------------------------------------------------------------------


def test_sign_in_gives_an_httponly_strict_cookie(browser, console):
    context, page = sign_in(browser, console, console.admin_token)
    try:
        cookies = {c["name"]: c for c in context.cookies()}
        assert cookies, "signing in set no cookie"
        cookie = next(iter(cookies.values()))
        assert cookie["httpOnly"] is True
        assert cookie["sameSite"] == "Strict"
        assert console.admin_token not in page.evaluate("document.cookie"), "the token is readable from JavaScript"
        page.wait_for_function("document.getElementById('role').textContent === 'role: admin'")
    finally:
        context.close()


def test_a_wrong_token_is_refused_on_the_sign_in_page(browser, console):
    context = browser.new_context(bypass_csp=True)  # wait_for_function's eval (tests/browser/conftest.py sign_in)
    try:
        page = context.new_page()
        page.goto(f"{console.base_url}/signin.html")
        page.fill("#token", "not-a-token")
        page.click("#signin-button")
        page.wait_for_function("document.getElementById('signin-status').textContent.includes('not valid')")
        assert context.cookies() == []
    finally:
        context.close()


def test_both_feeds_update_live(operator, console):
    page = operator
    # None when no pair is grabbed yet: the cameras start on demand (camera_idle_after_s), and this page's
    # streams may not have asked yet
    first_ids = console.api("GET", "/cameras")["latest_frame_id"]
    first_ids = -1 if first_ids is None else first_ids
    signatures = {}
    for cam in ("left", "right"):
        page.wait_for_function("(cam) => { const i = document.querySelector(`#feed-${cam} img.frame`); "
                               "return i.naturalWidth === 1360; }", arg=cam, timeout=20000)
        signatures[cam] = feed_signature(page, cam)
    deadline = time.monotonic() + 10
    changed = set()
    while time.monotonic() < deadline and changed != {"left", "right"}:
        time.sleep(0.2)
        changed |= {cam for cam in ("left", "right") if feed_signature(page, cam) not in (None, signatures[cam])}
    assert changed == {"left", "right"}, f"feeds that did not change in 10 s: {sorted({'left', 'right'} - changed)}"
    assert console.api("GET", "/cameras")["latest_frame_id"] > first_ids
    assert page.locator("#freeze-status").inner_text() == "LIVE"


def test_wheel_zoom_keeps_the_point_under_the_cursor_and_clicks_map_to_full_res_pixels(operator):
    page = operator
    box = page.locator("#feed-left .viewport").bounding_box()
    x, y = round(box["x"] + 0.3 * box["width"]), round(box["y"] + 0.6 * box["height"])
    before = expected_pixel(page, "left", x, y)
    zoom_at(page, "left", x, y, 6.0)
    view = view_of(page, "left")
    assert view["s"] >= 6.0
    transform = page.evaluate("getComputedStyle(document.querySelector('#feed-left .stage')).transform")
    assert transform not in ("none", "matrix(1, 0, 0, 1, 0, 0)")
    after = expected_pixel(page, "left", x, y)
    assert math.dist(before, after) < 0.05, "zooming moved the image under the cursor"
    # Click somewhere else in the zoomed view: the page must record the pixel the transform says.
    cx, cy = x + 37, y - 23
    page.keyboard.press("4")
    page.mouse.click(cx, cy)
    page.wait_for_function("window.mothership.picks.left[3] !== null")
    pick = page.evaluate("window.mothership.picks.left[3]")
    u, v = expected_pixel(page, "left", cx, cy)
    assert abs(pick[0] - u) < 0.01 and abs(pick[1] - v) < 0.01, (pick, (u, v))
    # One CSS pixel is 1/(s * base scale) image pixels: sub-pixel picking.
    base_scale = page.evaluate("document.querySelector('#feed-left .viewport').clientWidth / 1360")
    assert 1.0 / (view["s"] * base_scale) < 0.5
    # The click froze both feeds on one frame pair.
    assert page.evaluate("window.mothership.frozen") is True
    assert "FROZEN" in page.locator("#freeze-status").inner_text()
    page.keyboard.press("c")
    page.wait_for_function("window.mothership.picks.left.every((p) => p === null)")
    fit(page)


def test_clicking_the_true_tips_gives_robot_positions_within_5_mm(operator, console):
    page = operator
    if not page.evaluate("window.mothership.frozen"):
        page.keyboard.press("f")
        page.wait_for_function("window.mothership.frozen === true")
    frame_id = page.evaluate("window.mothership.frameId")
    for cam in ("left", "right"):
        page.wait_for_function("(cam) => { const i = document.querySelector(`#feed-${cam} img.frame`); "
                               "return i.complete && i.naturalWidth > 0 && i.src.includes('frame.png'); }", arg=cam)
    projections = console.api("GET", f"/sim/projections?frame_id={frame_id}")
    truth = np.asarray(console.api("GET", "/sim/truth")["tips_mm"], dtype=float)
    assert projections["frame_id"] == frame_id

    for teat in (1, 2, 3, 4):
        page.keyboard.press(str(teat))
        for cam in ("left", "right"):
            u, v = projections[cam][teat - 1]
            fit(page)
            x, y = pixel_to_client(page, cam, u, v)
            zoom_at(page, cam, x, y, 12.0)
            x, y = pixel_to_client(page, cam, u, v)
            page.mouse.click(x, y)
            page.wait_for_function("([cam, i]) => window.mothership.picks[cam][i] !== null", arg=[cam, teat - 1])
            pick = page.evaluate("([cam, i]) => window.mothership.picks[cam][i]", [cam, teat - 1])
            assert math.dist(pick, (u, v)) < 0.25, f"teat {teat} {cam}: picked {pick}, true pixel {(u, v)}"
        if teat == 1:
            # The epipolar line of the left pick is drawn in the right image, through the true tip.
            page.wait_for_function("window.mothership.epipolar.right[0] && window.mothership.epipolar.right[0].length > 1")
            line = page.evaluate("window.mothership.epipolar.right[0]")
            assert distance_to_polyline(projections["right"][0], line) < 3.0
            assert page.locator("#feed-right svg polyline.epipolar.t1").count() == 1
    fit(page)
    page.wait_for_function("window.mothership.selection && window.mothership.selection.teats", timeout=15000)
    selection = page.evaluate("window.mothership.selection")
    assert selection["frame_id"] == frame_id
    measured = np.asarray([t["robot_mm"] for t in sorted(selection["teats"], key=lambda t: t["id"])], dtype=float)
    errors = np.linalg.norm(measured - truth, axis=1)
    assert np.all(errors < 5.0), f"robot-frame errors {np.round(errors, 2)} mm"
    # What the operator reads: four rows with the same numbers, markers on both images.
    rows = page.locator("#results tbody tr")
    assert rows.count() == 4
    first = rows.nth(0).locator("td").nth(1).inner_text()
    assert [float(x) for x in first.split(",")] == pytest.approx(measured[0], abs=0.051)
    for cam in ("left", "right"):
        assert page.locator(f"#feed-{cam} svg g.marker").count() == 4
    page.screenshot(path=SCREENSHOT)
    print(f"robot-frame errors (mm): {np.round(errors, 3)}; screenshot {SCREENSHOT}")


def test_the_live_tracker_rings_each_tip_on_both_feeds(operator, console):
    """After the selection the console measures the tips in every new pair; the page draws a ring on
    each tracked tip (solid: measured in that pair) and says how many it saw, at what rate."""
    page = operator
    page.wait_for_function("document.getElementById('tracking-status').textContent.startsWith('tracking: 4 of 4')",
                           timeout=60000)
    for cam in ("left", "right"):
        page.wait_for_function("(cam) => document.querySelectorAll(`#feed-${cam} svg circle.tracked.seen`).length === 4",
                               arg=cam, timeout=10000)
    tracking = page.evaluate("window.mothership.tracking")
    assert tracking["following"] and all(tracking["measured"])
    truth = console.api("GET", f"/sim/projections?frame_id={tracking['frame_id']}")
    for cam in ("left", "right"):
        error_px = np.linalg.norm(np.asarray(tracking["pixels"][cam]) - np.asarray(truth[cam]), axis=1)
        assert np.all(error_px < 1.0), (cam, error_px)  # on the holes (a glint can pull one by ~0.7 px)
        ring = page.locator(f"#feed-{cam} svg circle.tracked[data-teat='1']")
        assert float(ring.get_attribute("cx")) == pytest.approx(tracking["pixels"][cam][0][0], abs=0.5)  # a newer pair may be drawn


def test_snap_to_tip_refines_the_same_clicks(operator, console):
    page = operator
    truth = np.asarray(console.api("GET", "/sim/truth")["tips_mm"], dtype=float)
    page.keyboard.press("s")
    page.wait_for_function("window.mothership.selection && window.mothership.selection.snap === true", timeout=15000)
    selection = page.evaluate("window.mothership.selection")
    assert page.locator("#snap").is_checked()
    found = {cam: [bool(s["found"]) for s in selection["pixels"][cam]["snap"]] for cam in ("left", "right")}
    for cam in ("left", "right"):
        # Each snapped pixel is drawn as a dot beside the click's marker.
        assert page.locator(f"#feed-{cam} svg circle.snapped").count() == sum(found[cam])
    measured = np.asarray([t["robot_mm"] for t in sorted(selection["teats"], key=lambda t: t["id"])], dtype=float)
    errors = np.linalg.norm(measured - truth, axis=1)
    print(f"snapped: found {found}; robot-frame errors (mm): {np.round(errors, 3)}")
    assert np.all(errors < 5.0)


def test_the_cow_in_the_stall_feeds_the_misidentification_check(operator, console):
    page = operator
    truth = console.api("GET", "/sim/truth")["tips_mm"]
    console.api("PUT", "/cows/4711/pattern", {"tips_mm": truth})
    page.fill("#cow-tag", "4711")
    page.click("#cow-arrive")
    page.wait_for_function("document.getElementById('cow-status').textContent.includes('4711 is in the stall')")
    assert "stored teat pattern" in page.locator("#cow-status").inner_text()
    # The same eight clicks are sent again; now the verdict comes from her pattern.
    page.wait_for_function("window.mothership.selection && window.mothership.selection.cow === '4711'", timeout=15000)
    verdict = page.evaluate("window.mothership.selection.misidentification")
    assert verdict["status"] == "ok", verdict
    assert page.locator("#misid").inner_text().startswith("Misidentification: ok")
    assert "good" in page.locator("#misid").get_attribute("class")


def wait_newer_state_messages(page, console, count: int = 2, timeout_s: float = 15.0) -> None:
    """Wait until `count` state messages composed after now (server t_s) have reached the page: what the
    server published before them (late job events, answers) has been delivered by then."""
    t_s = console.api("GET", "/state")["t_s"]
    for _ in range(count):
        page.wait_for_function("(t) => { const s = window.mothership.lastState; return s && s.t_s > t; }",
                               arg=t_s, timeout=timeout_s * 1000)
        t_s = page.evaluate("window.mothership.lastState.t_s")


def state_sampled_after(console, t_monotonic: float, what: str, timeout_s: float = 10.0) -> dict:
    """The first GET /state whose device sample was taken after `t_monotonic` (the console runs in this
    process: its monotonic clock is ours; compose time >= our time before asking, less the sample's age)."""
    def sampled():
        asked = time.monotonic()
        state = console.api("GET", "/state")
        return state if asked - state["devices_age_s"] > t_monotonic else None
    return wait_for(sampled, timeout_s, what)


def wait_job(page, states: tuple[str, ...], timeout_s: float) -> dict:
    page.wait_for_function(
        "(states) => { const j = window.mothership.job; return j && states.includes(String(j.state || j.status)); }",
        arg=list(states), timeout=timeout_s * 1000)
    return page.evaluate("window.mothership.job")


def test_apply_runs_the_job_to_four_cups_attached(operator, console):
    page = operator
    # enabled once the selection is usable and the lab's bring-up (homing at start) has ended
    page.wait_for_function("!document.getElementById('apply').disabled", timeout=40000)
    started = time.monotonic()
    page.click("#apply")
    try:
        page.wait_for_function("window.mothership.jobId !== null", timeout=15000)
    except Exception as error:  # say why the job did not start (the page's own apply status)
        raise AssertionError(f"no job started: apply status {page.locator('#apply-status').inner_text()!r}; "
                             f"state {console.api('GET', '/state')}") from error
    shown = wait_job(page, ("done", "aborted", "fault"), JOB_TIMEOUT_S)
    job = console.api("GET", f"/jobs/{shown['job_id']}")
    print(f"job {job['job_id']} ended {job['state']} after {time.monotonic() - started:.1f} s")
    wait_newer_state_messages(page, console)  # late responses and events must not move the page off the final state
    page.screenshot(path=SCREENSHOT.replace(".png", "-job.png"))
    assert page.evaluate("window.mothership.job.state") == job["state"]
    assert job["state"] == "done", f"job ended {job['state']}: {job.get('reason')} {job.get('reasons')} {job.get('stop')}"
    # The steps were shown as they went; the cups as the world has them.
    assert page.locator("#job-steps li").count() >= 1
    cups = console.api("GET", "/sim/truth")["cups"]
    assert [c["state"] for c in cups] == ["attached"] * 4, (
        f"cups {[c['state'] for c in cups]}; placement errors {job.get('placement_error_mm')}")
    page.wait_for_function(
        "Array.from(document.querySelectorAll('#cups tbody td')).every((td) => td.textContent.includes('attached'))",
        timeout=5000)
    assert "done" in page.locator("#job-status").inner_text()


def test_estop_in_the_middle_of_a_second_job_stops_it(operator, console):
    page = operator
    if console.api("GET", "/state")["estop"].get("latched"):
        # The first job ended in a fault (the executor latches until an operator resets).
        page.click("#reset")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and console.api("GET", "/state")["estop"].get("latched"):
            time.sleep(0.1)
        assert not console.api("GET", "/state")["estop"].get("latched"), (
            f"reset did not clear the latch: page says {page.locator('#estop-status').inner_text()!r}; "
            f"state {console.api('GET', '/state')['estop']}")
    # A fresh cow (no stored pattern yet): new teats; select them again, then start a job and
    # stop it while it moves.
    console.api("POST", "/sim/cow", {"seed": 3})
    page.fill("#cow-tag", "815")
    page.click("#cow-arrive")
    page.wait_for_function("document.getElementById('cow-status').textContent.includes('815 is in the stall')")
    page.keyboard.press("c")
    page.keyboard.press("f")  # unfreeze
    page.wait_for_function("window.mothership.frozen === false")
    page.keyboard.press("f")
    page.wait_for_function("window.mothership.frozen === true")
    frame_id = page.evaluate("window.mothership.frameId")
    projections = console.api("GET", f"/sim/projections?frame_id={frame_id}")
    for teat in (1, 2, 3, 4):
        page.keyboard.press(str(teat))
        for cam in ("left", "right"):
            x, y = pixel_to_client(page, cam, *projections[cam][teat - 1])
            page.mouse.click(x, y)
    page.wait_for_function("window.mothership.selection && window.mothership.selection.teats", timeout=15000)
    page.wait_for_function("!document.getElementById('apply').disabled", timeout=10000)
    page.click("#apply")
    page.wait_for_function("window.mothership.jobId !== null && window.mothership.job")
    # In the middle: once the robot is moving.
    # (the robot may pause between moves: what counts is that it was seen moving, not a second read after)
    wait_for(lambda: console.api("GET", "/state").get("robot", {}).get("moving"), 30.0, "the second job moving the robot",
             poll_s=0.05)
    page.click("#estop")
    page.wait_for_function("document.getElementById('estop-status').textContent.includes('latched')", timeout=5000)
    job = wait_job(page, ("aborted", "fault", "done"), 10.0)
    assert job["state"] in ("aborted", "fault"), f"the E-stopped job ended {job['state']}"
    # the page says why, in words: the job's own reason
    reason = console.api("GET", f"/jobs/{job['job_id']}")["reason"]
    assert reason, "an E-stopped job must carry its reason"
    page.wait_for_function("(r) => { const n = document.getElementById('job-reason'); "
                           "return !n.hidden && n.textContent.includes(r); }", arg=reason, timeout=5000)
    assert console.api("GET", "/state")["estop"]["latched"] is True
    # The robot comes to rest on its deceleration ramp (v²/2a: a fast transfer needs a few tenths
    # of a second) and then holds still.
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and console.api("GET", "/state")["robot"].get("moving"):
        time.sleep(0.05)
    assert not console.api("GET", "/state")["robot"].get("moving"), "the robot still moves 3 s after E-stop"
    first = state_sampled_after(console, time.monotonic(), "a device sample taken after the robot came to rest")
    first = first["robot"]["xyz_mm"]
    second = state_sampled_after(console, time.monotonic() + 0.5, "a device sample taken 0.5 s later")
    second = second["robot"]["xyz_mm"]
    assert math.dist(first, second) < 0.5, f"the robot still moves after E-stop: {first} → {second}"
    assert page.locator("#apply").is_disabled()
    page.click("#reset")
    page.wait_for_function("!document.getElementById('estop-status').textContent.includes('latched')", timeout=5000)
    deadline = time.monotonic() + 3.0  # GET /state answers from the monitor's latest sample
    while time.monotonic() < deadline and console.api("GET", "/state")["estop"]["latched"]:
        time.sleep(0.05)
    assert console.api("GET", "/state")["estop"]["latched"] is False


def test_the_viser_view_loads_in_the_page(operator, console):
    page = operator
    assert page.locator("#scene").get_attribute("src") in (None, "about:blank")
    page.check("#scene-on")
    src = page.locator("#scene").get_attribute("src")
    port = console.api("GET", "/health")["viser_port"]
    assert src.rstrip("/").endswith(f":{port}")
    page.wait_for_function("(port) => { const f = document.getElementById('scene'); "
                           "try { return f.contentWindow.location.port === String(port); } catch (e) { return true; } }",
                           arg=port, timeout=20000)
    frame = page.locator("#scene").element_handle().content_frame()
    assert frame is not None, "the 3D view's iframe has no frame"
    # viser's client keeps a 0×0 helper canvas; the scene's own canvas gets the iframe's size.
    frame.wait_for_function(
        "Array.from(document.querySelectorAll('canvas')).some((c) => c.width > 0 && c.height > 0 && "
        "!!(c.getContext('webgl2') || c.getContext('webgl')))", timeout=40000, polling=500)
    # Off again (a plain DOM click: the page is busy rendering and need not be "stable" for that).
    page.evaluate("document.getElementById('scene-on').click()")
    page.wait_for_function("document.getElementById('scene').hidden")


def reset_until_accepted(console, timeout_s: float = 10.0) -> None:
    """POST /reset as an operator would press Reset: again while the executor says why not yet
    (409: a job still ending, a device coming back), failing with its last reason."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            console.api("POST", "/reset")
            return
        except urllib.error.HTTPError as error:
            reason = error.read().decode(errors="replace")
            if error.code != 409 or time.monotonic() > deadline:
                raise AssertionError(f"reset refused ({error.code}): {reason}") from error
            print(f"reset refused, again: {reason}")
            time.sleep(0.2)


def test_dashboards_for_several_viewers_and_estop_for_every_role(browser, console):
    viewer_token = console.token("viewer")
    pages = [sign_in(browser, console, viewer_token, "dashboard.html") for _ in range(2)]
    try:
        for _, page in pages:
            page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
            page.wait_for_function("document.querySelectorAll('#jobs tbody tr').length >= 1", timeout=15000)
            page.wait_for_function("document.getElementById('live').textContent.includes('robot toolplate')")
            page.wait_for_function("document.getElementById('role').textContent === 'role: viewer'")
            assert page.locator("#plot-cycle canvas").count() >= 1
        # A viewer may not run anything, but E-STOP works for every signed-in role.
        _, page = pages[0]
        page.click("#estop")
        for _, other in pages:
            other.wait_for_function("document.getElementById('estop-status').textContent.includes('latched')",
                                    timeout=5000)
        # GET /state is the monitor's per-tick snapshot (the E-stop nudges it): the next one carries the latch
        wait_for(lambda: console.api("GET", "/state")["estop"]["latched"] is True, 10.0, "/state showing the latch")
        reset_until_accepted(console)
        for _, other in pages:
            other.wait_for_function("!document.getElementById('estop-status').textContent.includes('latched')",
                                    timeout=5000)
    finally:
        for context, _ in pages:
            context.close()
