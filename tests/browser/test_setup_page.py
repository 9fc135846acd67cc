"""The bring-up checklist page (web/setup.html, issue 19) in a real browser against the real default
console: every step done (devices, homing, stereo calibration, camera→robot transform, ready), each
with its why, and the ready step's link to the operator page, which opens it."""

from __future__ import annotations

import pytest

from tests.browser.conftest import sign_in

pytestmark = pytest.mark.browser

STEPS = ["devices", "homed", "stereo", "transform", "ready"]


def test_every_step_done_and_the_ready_link_opens_the_operator_page(browser, console):
    context, page = sign_in(browser, console, console.admin_token, "setup.html")
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        assert page.locator("header.topbar nav a.here").get_attribute("href") == "setup.html"
        # the page asks again every 2 s: homing at start may still be running when it first loads
        page.wait_for_function(
            "document.querySelectorAll('#setup-steps li.setup-step').length === 5 && "
            "[...document.querySelectorAll('#setup-steps li.setup-step')].every((li) => li.dataset.state === 'done')",
            timeout=120000)
        items = page.locator("#setup-steps li.setup-step")
        assert [items.nth(i).get_attribute("data-step") for i in range(items.count())] == STEPS
        for i in range(items.count()):
            assert items.nth(i).locator(".step-state").inner_text() == "done"
            assert items.nth(i).locator(".why").inner_text().strip(), STEPS[i]
        assert page.inner_text("#setup-ready") == "ready for Apply"
        assert "every device answers" in page.inner_text("li[data-step='devices'] .why")
        assert "T_robot_camera is current" in page.inner_text("li[data-step='transform'] .why")
        calibration = page.locator("li[data-step='stereo'] a.setup-link")
        assert calibration.get_attribute("href") == "calibration.html#run-panel"
        home = page.locator("li[data-step='homed'] button.setup-action")
        assert home.inner_text() == "Home axes" and home.is_enabled()  # admin: operator's buttons enabled
        page.screenshot(path="/tmp/mothership-setup.png", full_page=True)

        ready = page.locator("li[data-step='ready'] a.setup-link")
        assert ready.inner_text() == "Operator page" and ready.get_attribute("href") == "index.html"
        ready.click()
        page.wait_for_url("**/index.html")
        assert not errors, errors
    finally:
        context.close()
