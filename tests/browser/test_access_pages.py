"""Access (issue 18) in a real browser against the real console: every page works under the
Content-Security-Policy (no violation reported, the viser 3D view embeds), the pages' requests carry
the CSRF header (E-STOP and Reset through the cookie), and the operator page's top bar shows who
holds control of the robot and takes it with Take control."""

from __future__ import annotations

import pytest

from tests.browser.conftest import sign_in
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

# Every violation of the page's policy, kept where the test can read it (a fresh list per document).
WATCH_CSP = """
window.__csp = [];
document.addEventListener("securitypolicyviolation",
  (e) => window.__csp.push(`${e.violatedDirective} blocked ${e.blockedURI}`));
"""
PAGES = ["index.html", "dashboard.html", "setup.html", "calibration.html", "experiments.html"]


def violations(page) -> list[str]:
    return page.evaluate("window.__csp")


def wait_text(page, element_id: str, text: str, timeout_s: float = 15.0) -> None:
    """Under the policy Playwright's wait_for_function cannot run (it evals its predicate): poll instead."""
    wait_for(lambda: page.evaluate(f"(document.getElementById({element_id!r}) || {{}}).textContent") == text,
             timeout_s=timeout_s, what=f"#{element_id} to read {text!r}", poll_s=0.1)


def test_every_page_runs_under_the_policy(browser, console):
    context, page = sign_in(browser, console, console.admin_token, csp=True)  # the sign-in page itself included
    context.add_init_script(WATCH_CSP)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        for name in PAGES:
            page.goto(f"{console.base_url}/{name}")
            wait_text(page, "role", "role: admin")
            wait_text(page, "ws-status", "events: live")
            assert violations(page) == [], name
        # the watch does see a violation: an inline style, as an old page had, is blocked and reported
        page.evaluate("document.body.append(Object.assign(document.createElement('style'), {textContent: 'p {}'}))")
        wait_for(lambda: any("style-src" in v for v in violations(page)), timeout_s=10.0,
                 what="the inline <style> reported as a violation", poll_s=0.1)
        assert not errors, errors
    finally:
        context.close()


def test_the_3d_view_embeds_under_the_policy(browser, console):
    port = console.api("GET", "/health")["viser_port"]
    context, page = sign_in(browser, console, console.admin_token, scene=True, csp=True)
    context.add_init_script(WATCH_CSP)
    try:
        with page.expect_event("framenavigated", predicate=lambda frame: f":{port}/" in frame.url, timeout=30000):
            page.goto(f"{console.base_url}/index.html")
        assert violations(page) == []
    finally:
        page.evaluate("try { localStorage.setItem('mothership.scene', 'off'); } catch (e) {}")
        context.close()  # the viser client renders all the time: not a moment longer than needed


def test_the_top_bar_shows_the_holder_and_take_control_moves_it(browser, console):
    other = console.token("operator")  # "browser-operator"
    context, page = sign_in(browser, console, console.admin_token, csp=True)
    context.add_init_script(WATCH_CSP)
    try:
        page.goto(f"{console.base_url}/index.html")
        wait_text(page, "ws-status", "events: live")
        console.api("POST", "/control/take", token=other)
        wait_text(page, "control", "control: browser-operator")
        assert page.locator("#take-control").is_visible()
        with page.expect_response("**/api/v1/control/take") as answer:
            page.click("#take-control")
        assert answer.value.ok, answer.value.text()
        wait_text(page, "control", "control: you")
        assert not page.locator("#take-control").is_visible()
        taken = [e for e in console.api("GET", "/audit?limit=50")["entries"] if e["action"] == "control_take"]
        assert taken[0]["actor"] == "admin" and taken[0]["detail"]["from"]["name"] == "browser-operator"

        # E-STOP and Reset go through the cookie: the page's requests carry X-Mothership-Request
        with page.expect_response("**/api/v1/estop") as stopped:
            page.click("#estop")
        assert stopped.value.ok, stopped.value.text()
        with page.expect_response("**/api/v1/reset") as reset:
            page.click("#reset")
        assert reset.value.status in (200, 409), reset.value.text()
        if reset.value.status == 409:  # a loaded machine's device may refuse to come back: not control, though
            assert "control" not in reset.value.json()["message"].split(":")[0]
        assert violations(page) == []
    finally:
        context.close()
