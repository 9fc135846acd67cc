"""The calibration and experiments pages in a real browser against the real console (issues 7, 8).

Sign in → the calibration page → the simulated auto-capture places the board at a handful of
poses → thumbnails → run the calibration → the Table 3.1 results and the plots; then the
experiments page → start a quick experiment → its progress bar reaches 100 % and the report shows.
"""

from __future__ import annotations

import pytest

from tests.browser.conftest import sign_in

pytestmark = pytest.mark.browser

N_POSES = 5


def test_auto_capture_calibrate_and_an_experiment_report(browser, console):
    context, page = sign_in(browser, console, console.admin_token, "calibration.html")
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
        page.wait_for_selector("#sim-tools:not([hidden])", timeout=10000)
        page.wait_for_function("document.querySelector('#cal-left .det').textContent === 'no board'", timeout=15000)
        page.fill("#auto-n", str(N_POSES))
        page.click("#auto-capture")
        page.wait_for_function(f"document.querySelectorAll('#thumbs .thumb').length === {N_POSES}", timeout=45000)
        assert page.get_attribute("#capture-progress", "aria-valuenow") == "100"
        # every thumbnail is a real decoded JPEG
        page.wait_for_function("[...document.querySelectorAll('#thumbs img')].every((i) => i.complete && i.naturalWidth > 0)",
                               timeout=10000)

        page.click("#run")
        page.wait_for_selector("#results:not([hidden])", timeout=30000)
        assert page.get_attribute("#run-progress", "aria-valuenow") == "100"
        rows = page.locator("#results-table tbody tr")
        assert rows.count() == 8
        assert "±" in rows.nth(0).inner_text()  # fc with its 1σ
        rms = float(page.inner_text("#rms").split()[0])
        assert 0 < rms < 0.5
        # per-view errors on the thumbnails
        page.wait_for_function("[...document.querySelectorAll('#thumbs .err')].every((e) => e.textContent.includes('px'))")
        page.wait_for_function("[...document.querySelectorAll('#plots img')].length === 3 && "
                               "[...document.querySelectorAll('#plots img')].every((i) => i.complete && i.naturalWidth > 0)",
                               timeout=20000)
        page.screenshot(path="/tmp/mothership-calibration.png", full_page=True)

        page.click("nav a[href='experiments.html']")
        page.wait_for_url("**/experiments.html")
        page.wait_for_selector("#catalogue button[data-experiment='misid']", timeout=10000)
        page.click("#catalogue button[data-experiment='misid']")
        page.wait_for_function("document.getElementById('experiment-progress').getAttribute('aria-valuenow') === '100'",
                               timeout=40000)
        page.wait_for_selector("#report:not([hidden])", timeout=10000)
        assert page.locator("#comparisons tbody tr").count() > 0
        assert "report.md" in page.inner_text("#files")
        page.wait_for_function("document.querySelectorAll('#figures img').length > 0 && "
                               "[...document.querySelectorAll('#figures img')].every((i) => i.complete && i.naturalWidth > 0)",
                               timeout=15000)
        page.screenshot(path="/tmp/mothership-experiments.png", full_page=True)
        assert errors == []
    finally:
        context.close()


def test_the_refit_sends_the_operators_clicks_on_the_marker(browser, console):
    """Click mode: a click on each live feed is drawn there and sent, in image pixels, with the
    re-fit; the real console runs it. The robot stands at home with the marker out of view, so
    the snap finds nothing near the clicks and the run fails saying so on the page."""
    context, page = sign_in(browser, console, console.admin_token, "calibration.html")
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
        page.wait_for_selector("#cal-left img", state="visible")
        page.check("#refit-click-mode")
        page.fill("#refit-points", "6")
        page.fill("#refit-visits", "1")
        page.click("#refit")  # no clicks yet: refused on the page, nothing sent
        assert "both images" in page.inner_text("#refit-status")
        clicks = {}
        for cam, (fx, fy) in (("left", (0.25, 0.5)), ("right", (0.75, 0.25))):
            box = page.locator(f"#cal-{cam} img").bounding_box()
            page.click(f"#cal-{cam} img", position={"x": fx * box["width"], "y": fy * box["height"]})
            clicks[cam] = (fx * 1360, fy * 1024)
            assert page.locator(f"#cal-{cam} svg line.marker-click").count() == 2
        assert page.inner_text("#refit-clicks").startswith("left (3") and "right (10" in page.inner_text("#refit-clicks")
        with page.expect_request(lambda r: r.url.endswith("/calibration/camera-robot") and r.method == "POST") as sent:
            page.click("#refit")
        body = sent.value.post_data_json
        assert body["points"] == 6 and body["visits"] == 1
        for cam in ("left", "right"):
            assert abs(body["click"][cam][0] - clicks[cam][0]) < 2 and abs(body["click"][cam][1] - clicks[cam][1]) < 2
        page.wait_for_function("document.getElementById('refit-status').textContent.startsWith('failed')",
                               timeout=30000)
        assert "no marker near the predicted pixel" in page.inner_text("#refit-status")
        page.click("#refit-clear-clicks")
        assert page.locator("#cal-left svg line.marker-click").count() == 0
        assert errors == []
    finally:
        context.close()
