"""Every operator page shows the server's state, not its own (issue 18, "One definition of every message").

One console and two operator pages per module (the admin's, which selects, and another operator's,
which only watches); the tests run in file order, as a shift does: a selection made through the API
appears on the open page, the watcher opens and shows it too, a selection clicked on the first page
appears on the second, a freeze through the API shows on both, a cow arriving through the API is
shown, and a job started through the API is followed to its end from the event socket, with no
GET /jobs/{id} on a timer.
"""

from __future__ import annotations

import re
from urllib.parse import urlsplit

import numpy as np
import pytest

from tests.browser.conftest import sign_in
from tests.browser.live_selection import cow_on_a_live_page, select_on_a_new_pair
from tests.browser.test_operator_flow import pixel_to_client
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

SEED, TAG = 7, "FOLLOW-7"  # cow 7 of the herd: her teats are reachable (test_detect_confirm applies on her)
NEXT_TAG = "FOLLOW-7-AGAIN"  # the same cow arriving again under another tag (a re-read RFID)
FINAL = ("done", "aborted", "fault", "interrupted")  # server/schemas.py FINAL_JOB_STATES
JOB_TIMEOUT_S = 120.0
CAMS = ("left", "right")
JOB_PATH = re.compile(r"^/api/v1/jobs/[^/]+$")

# The page's points and the markers drawn for them, read in one task (the overlay is redrawn with them).
MARKERS_JS = """() => {
  const m = window.mothership;
  const out = {picks: m.picks, hidden: m.hidden, markers: {}, selection_id: m.selection && m.selection.selection_id,
               status: document.getElementById("selection-status").textContent};
  for (const cam of ["left", "right"]) {
    out.markers[cam] = Array.from(document.querySelectorAll(`#feed-${cam} svg g.marker circle`))
      .map((c) => [Number(c.getAttribute("cx")), Number(c.getAttribute("cy"))]);
  }
  return out;
}"""


@pytest.fixture(scope="module")
def pages(browser, console):
    """{"admin": page, "watcher": page, "errors": [...]}: the admin's page open from the start, the
    watcher's (another operator) opened by the second test."""
    context, page = cow_on_a_live_page(browser, console, TAG, SEED)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(f"admin page: {error}"))
    opened = {"admin": page, "errors": errors, "contexts": [context], "browser": browser}
    try:
        yield opened
    finally:
        for each in opened["contexts"]:
            each.close()
    assert not errors, f"page errors: {errors}"


def wait_selection_shown(page, selection_id: int) -> dict:
    page.wait_for_function("(id) => { const s = window.mothership.selection; return s && s.selection_id === id; }",
                           arg=selection_id, timeout=20000)
    return page.evaluate(MARKERS_JS)


def assert_shows(shown: dict, selection: dict) -> None:
    """The page's points are the selection's (as the server rounded them), drawn on both feeds, and
    the page says what the server's answer says."""
    for cam in CAMS:
        raw = selection["pixels"][cam]["raw"]
        assert shown["hidden"][cam] == [p is None for p in raw], cam
        placed = [p for p in raw if p is not None]
        np.testing.assert_allclose([p for p in shown["picks"][cam] if p is not None], placed, atol=1e-9)
        assert len(shown["markers"][cam]) == len(placed), (cam, shown["markers"][cam])
        np.testing.assert_allclose(sorted(shown["markers"][cam]), sorted(placed), atol=1e-3)
    assert "needed" not in shown["status"], shown["status"]
    assert shown["status"] == ("plan ready" if selection["usable"] else "no valid plan"), shown["status"]


def test_a_selection_made_through_the_api_appears_on_the_open_page(pages, console):
    page = pages["admin"]
    assert "clicks needed" in page.locator("#selection-status").inner_text()
    selection = select_on_a_new_pair(console, TAG, SEED)  # POST /selection with the admin token: no page clicked
    shown = wait_selection_shown(page, selection["selection_id"])
    assert_shows(shown, selection)
    # the results table is the answer's
    rows = page.locator("#results tbody tr")
    assert rows.count() == 4
    first = [float(x) for x in rows.nth(0).locator("td").nth(1).inner_text().split(",")]
    assert first == pytest.approx(selection["teats"][0]["robot_mm"], abs=0.051)
    assert page.evaluate("window.mothership.frozen") is False  # the API did not freeze: the feeds stay live


def test_a_page_opened_later_shows_the_selection_and_one_clicked_on_another_page(pages, browser, console):
    admin = pages["admin"]
    context, watcher = sign_in(browser, console, console.token("operator"))  # another operator: does not hold control
    pages["contexts"].append(context)
    watcher.on("pageerror", lambda error: pages["errors"].append(f"watcher page: {error}"))
    watcher.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    pages["watcher"] = watcher
    latest = console.api("GET", "/teats")
    assert_shows(wait_selection_shown(watcher, latest["selection_id"]), latest)  # from the hello's recent events

    # The admin freezes and clicks the eight points on its page: the watcher shows the freeze, then the selection.
    admin.keyboard.press("f")
    admin.wait_for_function("window.mothership.frozen === true")
    frozen_on = admin.evaluate("window.mothership.frameId")
    watcher.wait_for_function("(id) => window.mothership.frozen && window.mothership.frameId === id", arg=frozen_on,
                              timeout=10000)
    assert watcher.locator("#freeze-status").inner_text() == f"FROZEN · frame {frozen_on}"
    projections = console.api("GET", f"/sim/projections?frame_id={frozen_on}")
    for teat in (1, 2, 3, 4):
        admin.keyboard.press(str(teat))
        for cam in CAMS:
            admin.mouse.click(*pixel_to_client(admin, cam, *projections[cam][teat - 1]))
    admin.wait_for_function("(id) => { const s = window.mothership.selection; return s && s.selection_id > id; }",
                            arg=latest["selection_id"], timeout=20000)
    clicked = admin.evaluate("window.mothership.selection")
    assert clicked["frame_id"] == frozen_on
    shown = wait_selection_shown(watcher, clicked["selection_id"])
    assert_shows(shown, clicked)
    np.testing.assert_allclose(shown["picks"]["left"], admin.evaluate("window.mothership.picks.left"), atol=1e-4)


def test_a_freeze_through_the_api_shows_on_every_page(pages, console):
    console.api("POST", "/cameras/freeze", {"frozen": False})
    for page in (pages["admin"], pages["watcher"]):
        page.wait_for_function("!window.mothership.frozen", timeout=10000)
        assert page.locator("#freeze-status").inner_text() == "LIVE"
        # unfrozen: the points of the frozen pair went with it
        page.wait_for_function("document.getElementById('selection-status').textContent === '8 clicks needed'")
    frozen = console.api("POST", "/cameras/freeze", {"frozen": True})
    for page in (pages["admin"], pages["watcher"]):
        page.wait_for_function("(id) => window.mothership.frozen && window.mothership.frameId === id",
                               arg=frozen["frame_id"], timeout=10000)
        assert page.locator("#freeze-status").inner_text() == f"FROZEN · frame {frozen['frame_id']}"
        src = page.locator("#feed-left img.frame").get_attribute("src")
        assert src.endswith(f"frame.png?frame_id={frozen['frame_id']}"), src
    console.api("POST", "/cameras/freeze", {"frozen": False})
    for page in (pages["admin"], pages["watcher"]):
        page.wait_for_function("!window.mothership.frozen", timeout=10000)


def test_a_cow_arriving_through_the_api_is_shown_on_every_page(pages, console):
    console.api("POST", f"/cows/{NEXT_TAG}/arrive")
    for page in (pages["admin"], pages["watcher"]):
        page.wait_for_function("(tag) => document.getElementById('cow-status').textContent.includes(`Cow ${tag} is "
                               "in the stall`)", arg=NEXT_TAG, timeout=10000)
        assert page.locator("#cow-tag").input_value() == NEXT_TAG
        assert "No stored pattern yet" in page.locator("#cow-status").inner_text()


def test_a_job_started_through_the_api_is_followed_to_its_end_without_polling(pages, console):
    page = pages["admin"]
    job_requests: list[str] = []
    page.on("request", lambda request: job_requests.append(request.url)
            if JOB_PATH.match(urlsplit(request.url).path) else None)
    reconnections: list[str] = []  # a socket opened from now on is a reconnection: it may catch up once
    page.on("websocket", lambda socket: reconnections.append(socket.url))
    # every text the job's pill shows, as it shows it
    page.evaluate("""() => {
      window.jobStatusSeen = [];
      const node = document.getElementById("job-status");
      new MutationObserver(() => window.jobStatusSeen.push(node.textContent))
        .observe(node, {childList: true, characterData: true, subtree: true});
    }""")
    # a viewer's dashboard, open before the job: it reads the list once, then only the job events name
    dash_context, dashboard = sign_in(pages["browser"], console, console.token("viewer"), "dashboard.html")
    pages["contexts"].append(dash_context)
    dashboard.on("pageerror", lambda error: pages["errors"].append(f"dashboard: {error}"))
    dashboard.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    dashboard.wait_for_function("document.getElementById('jobs-status').textContent.includes('application')",
                                timeout=15000)
    dash_requests: list[str] = []  # its requests for jobs from now on, path and query

    def jobs_request(request) -> None:
        url = urlsplit(request.url)
        if url.path.startswith("/api/v1/jobs"):
            dash_requests.append(url.path + (f"?{url.query}" if url.query else ""))

    dashboard.on("request", jobs_request)
    dash_sockets: list[str] = []
    dashboard.on("websocket", lambda socket: dash_sockets.append(socket.url))
    selection = select_on_a_new_pair(console, NEXT_TAG, SEED)
    assert selection["usable"], (selection["placement"]["reasons"], selection["misidentification"])
    wait_selection_shown(page, selection["selection_id"])
    wait_for(lambda: not console.api("GET", "/state")["apply_blockers"], 30.0, "nothing to stop Apply")
    started = console.api("POST", "/apply")
    job_id = started["job_id"]
    page.wait_for_function("(id) => window.mothership.jobId === id", arg=job_id, timeout=15000)
    page.wait_for_function("(states) => { const j = window.mothership.job; return j && states.includes(j.state); }",
                           arg=list(FINAL), timeout=JOB_TIMEOUT_S * 1000)
    job = wait_for(lambda: (j := console.api("GET", f"/jobs/{job_id}"))["state"] in FINAL and j, 10.0, "the job's end")
    page.wait_for_function("(s) => window.mothership.job.state === s", arg=job["state"], timeout=10000)
    assert page.locator("#job-status").inner_text() == f"job {job_id}: {job['state']}"
    seen = page.evaluate("window.jobStatusSeen")
    running = [text for text in seen if text.startswith(f"job {job_id}: ") and text.split(": ")[1] not in (*FINAL, "idle")]
    assert running, f"the page never showed the job running: {seen}"
    assert page.locator("#job-steps li.step").count() >= 1
    # the events drove it: no GET /jobs/{id} while the job ran, but one per reconnection (none expected)
    assert len(job_requests) <= len(reconnections), (job_requests, reconnections)
    assert page.evaluate("document.getElementById('ws-status').textContent") == "events: live"
    # the dashboard shows the job's end in its list, read alone (GET /jobs/{id}), never the whole list again
    dashboard.wait_for_function(
        "([id, state]) => Array.from(document.querySelectorAll('#jobs tbody tr')).some((tr) =>"
        " tr.cells[0].textContent === id && tr.cells[5].textContent === state)", arg=[job_id, job["state"]],
        timeout=10000)
    assert f"/api/v1/jobs/{job_id}" in dash_requests, dash_requests
    assert set(dash_requests) == {f"/api/v1/jobs/{job_id}"} or dash_sockets, (dash_requests, dash_sockets)
    print(f"job {job_id} ended {job['state']} ({job.get('reason')}); the page showed {len(set(running))} running "
          f"states: {sorted(set(running))}; GET /jobs/{{id}} requests: {len(job_requests)}, reconnections: "
          f"{len(reconnections)}")
