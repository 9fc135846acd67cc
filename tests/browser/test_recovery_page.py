"""The recovery after a restart, on the pages (web/recovery.js; issue 18, "Crashes"), in a real Chromium.

A real console (uvicorn, simulated lab) runs a job; it is E-stopped while the cups rise under the cow, and
the console is stopped: the job ended without retracting, so it is recorded for a recovery
(server/crash_recovery.py `record_at_shutdown`). Started again on the same data dir, the console comes up
latched "recovery needed". A viewer's dashboard shows the panel without the button; an operator's page
shows which job and what the retract will do, the click confirms it, and the panel follows it to
"done" with every cup listed; the console is then no longer latched.
"""

from __future__ import annotations

import pytest

from tests.browser.conftest import Console, sign_in
from tests.real_console import real_console
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

FINAL = ("done", "aborted", "fault")


def _e_stop_a_job_under_the_cow(console: Console) -> str:
    wait_for(lambda: (s := console.api("GET", "/state"))["bringup"].get("state") == "done"
             and not s.get("apply_blockers"), 120.0, "the lab brought up", poll_s=0.2)
    console.api("POST", "/sim/cups/reset")
    frame = wait_for(lambda: console.api("GET", "/cameras").get("latest_frame_id"), 30.0, "a frame pair")
    truth = console.api("GET", f"/sim/projections?frame_id={frame}")
    console.api("POST", "/selection", {"frame_id": frame, "left": truth["left"], "right": truth["right"], "snap": False})
    job_id = console.api("POST", "/apply", {})["job_id"]
    wait_for(lambda: console.api("GET", f"/jobs/{job_id}")["state"] == "applying", 120.0, "the rise under the cow",
             poll_s=0.05)
    console.api("POST", "/estop")
    job = wait_for(lambda: (j := console.api("GET", f"/jobs/{job_id}"))["state"] in FINAL and j, 30.0, "the job's end")
    assert job["state"] == "aborted" and job["retracted"] is False, job  # left where the E-stop stopped it
    return job_id


def test_an_operator_confirms_the_recovery_on_the_page_and_sees_it_done(browser, tmp_path):
    data_dir = tmp_path / "console-data"
    with real_console(data_dir, viser_port=None) as base_url:
        job_id = _e_stop_a_job_under_the_cow(Console(base_url, data_dir))
    # stopped with the arms under the cow: the next start needs the operator's confirmation
    with real_console(data_dir, viser_port=None) as base_url:
        console = Console(base_url, data_dir)
        recovery = console.api("GET", "/state")["recovery"]
        assert recovery["needed"] and recovery["job_ids"] == [job_id], recovery

        context, page = sign_in(browser, console, console.token("viewer"), "dashboard.html")
        try:
            page.wait_for_selector("#recovery:not([hidden])", timeout=15000)
            assert job_id in page.inner_text("#recovery-text")
            assert page.locator("#recovery-confirm").is_hidden()  # a viewer cannot confirm it
        finally:
            context.close()

        context, page = sign_in(browser, console, console.token("operator"), "index.html")
        try:
            page.wait_for_selector("#recovery[data-state='needed'] #recovery-confirm:visible", timeout=15000)
            text = page.inner_text("#recovery-text")
            assert job_id in text and "Nothing moves" in text and "entry point" in text, text
            page.click("#recovery-confirm")
            page.wait_for_selector("#recovery[data-state='done']", timeout=120000)
            assert "every cup accounted for" in page.inner_text("#recovery-text")
            assert page.locator("#recovery-cups li").count() == 4
            assert page.locator("#recovery-confirm").is_hidden()
        finally:
            context.close()
        state = console.api("GET", "/state")
        assert not state["recovery"]["needed"] and not state["estop"]["latched"], state["recovery"]
        assert state["recovery"]["result"]["under_cow"] is True, state["recovery"]["result"]
