"""An aborted job says why on the operator page, in words, and accounts for every cup (issue 15).

The same abort as tests/server/api/test_console_aborts.py (the cow moves mid-rise: the cow-movement
input stops the job), run on the real console with a signed-in operator page open through the job.
The selection and Apply go through the API — what is under test here is the page's account of the end.
"""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from tests.browser.live_selection import cow_on_a_live_page, select_on_a_new_pair
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

FINAL = ("done", "aborted", "fault", "estopped")
CUP_STATES = ("on_stand", "held", "attached", "dropped")  # server/executor/cups.py
SEED, TAG = 21, "STEP-21"
SCREENSHOT = "/tmp/mothership-abort-reason.png"


def _rising(console, job_id: str) -> bool:
    job = console.api("GET", f"/jobs/{job_id}")
    assert job["state"] not in FINAL, f"the job ended before its rise: {job['state']} {job.get('reason')}"
    return job["state"] == "applying"


def test_an_aborted_job_shows_its_reason_in_words_and_every_cups_state(browser, console):
    context, page = cow_on_a_live_page(browser, console, TAG, SEED)
    try:
        select_on_a_new_pair(console, TAG, SEED)
        started = console.api("POST", "/apply")
        assert started["teats_tracked"] is True, started
        job_id = started["job_id"]
        # the page follows a job started elsewhere (its state messages carry the job)
        page.wait_for_function("(id) => window.mothership.jobId === id", arg=job_id, timeout=15000)
        wait_for(lambda: _rising(console, job_id), timeout_s=120.0, what="the rise to begin", poll_s=0.02)
        # a small step (under the teat-movement threshold): the cow-movement sensor stops the job
        console.api("POST", "/sim/cow/movement", {"kind": "step", "displacement_mm": [3.0, 0.0, 0.0],
                                                  "duration_s": 0.5})
        page.wait_for_function(
            "(states) => { const j = window.mothership.job; return j && states.includes(String(j.state)); }",
            arg=list(FINAL), timeout=120000)
        job = console.api("GET", f"/jobs/{job_id}")
        assert job["state"] == "aborted", (job["state"], job.get("reason"))
        assert "cow moved" in job["reason"] and "cow_movement" in job["reason"], job["reason"]

        # What the operator reads: the job's state, and why it ended, in words.
        expect(page.locator("#job-status")).to_contain_text("aborted", timeout=10000)
        reason = page.locator("#job-reason")
        expect(reason).to_be_visible(timeout=10000)
        expect(reason).to_contain_text("cow moved")
        expect(reason).to_contain_text("cow_movement")
        expect(reason).to_have_class("status bad")
        # and what became of the cups and the effector: the outcome's summary (each cup left off, with
        # its reason) and that it retracted
        assert job["retracted"] is True, job
        expect(reason).to_contain_text(job["outcome"]["summary"])
        expect(reason).to_contain_text("the effector retracted")
        # the step it was in when the cow moved is shown stopped, not still running
        expect(page.locator("#job-steps li.step.running")).to_have_count(0, timeout=10000)
        stopped = page.locator("#job-steps li.step.stopped")
        expect(stopped.first).to_contain_text("stopped")

        # Every cup accounted for: four cells, each a cup state word, the same as the job's record
        # (the page also draws the world's cups from /state: they agree once the job has ended).
        cells = page.locator("#cups tbody td")
        expect(cells).to_have_count(4)
        states = [c["state"] for c in sorted(job["cups"], key=lambda c: c["cup"])]
        assert len(states) == 4 and all(s in CUP_STATES for s in states), job["cups"]
        expect(cells).to_have_text(states, timeout=10000)
        assert job["outcome"]["cups_on"] + len(job["outcome"]["missed"]) == 4, job["outcome"]
        page.screenshot(path=SCREENSHOT)
        print(f"job {job_id}: {job['state']} — {job['reason']}; cups {states}; page: "
              f"{reason.inner_text()!r}; screenshot {SCREENSHOT}")
    finally:
        context.close()
