"""The top bar every page shows (web/common.js builds it from <header class="topbar" data-page=...>),
in a real browser against the real console: the same ids, titles and links on the operator page, the
dashboard, the setup (bring-up), the calibration and the experiments pages, and E-STOP latching the server from each of
them — also when the events WebSocket cannot connect at all.
"""

from __future__ import annotations

import contextlib
import time

import pytest

from tests.browser.conftest import sign_in

pytestmark = pytest.mark.browser

# page -> (brand, the page's extra element in the bar, E-STOP's title, Reset's title)
PAGES = {
    "index.html": ("Mothership", "#faults.faults", "Stop every motion now (Esc)",
                   "Clear the E-stop latch once the cause is cleared"),
    "dashboard.html": ("Mothership · monitoring", None, "Stop every motion now", "Clear the E-stop latch (operator role)"),
    "setup.html": ("Mothership · bring-up", None, "Stop every motion now", "Clear the E-stop latch (operator role)"),
    "calibration.html": ("Mothership · calibration", "#active.pill", "Stop every motion now",
                         "Clear the E-stop latch (operator role)"),
    "experiments.html": ("Mothership · experiments", None, "Stop every motion now",
                         "Clear the E-stop latch (operator role)"),
}
BAR_IDS = ["mode", "role", "ws-status", "estop-status", "reset", "estop", "signout"]
NAV = ["index.html", "dashboard.html", "setup.html", "calibration.html", "experiments.html"]

# A WebSocket that never connects: every attempt closes at once as a dropped connection would.
NO_SOCKET = """
window.__wsAttempts = 0;
window.WebSocket = class {
  constructor(url) { window.__wsAttempts += 1; setTimeout(() => this.onclose && this.onclose({ code: 1006 }), 0); }
  send() {}
  close() {}
};
"""


def _estop(console) -> dict:
    return console.api("GET", "/state")["estop"]


def _wait_estop(console, *, latched: bool, at: str | None = None, timeout_s: float = 10.0) -> dict:
    """GET /state is the monitor's latest snapshot (composed a few times a second): poll it until
    the latch is as wanted (and, given `at`, comes from the E-stop made at that time)."""
    deadline = time.monotonic() + timeout_s
    while True:
        estop = _estop(console)
        if bool(estop.get("latched")) == latched and (at is None or estop.get("at") == at):
            return estop
        if time.monotonic() > deadline:
            raise AssertionError(f"the server's E-stop latch is {estop}, not latched={latched} at={at}")
        time.sleep(0.1)


def _press_estop(page, console, name: str) -> None:
    """Click E-STOP; the page must send POST /estop, show the latch, and the server must hold that
    very E-stop (its time) — whether or not an earlier one was still latched."""
    with page.expect_response("**/api/v1/estop") as answer:
        page.click("#estop")
    assert answer.value.ok, f"E-STOP on {name}: {answer.value.status} {answer.value.text()}"
    entry = answer.value.json()
    page.wait_for_function("document.getElementById('estop-status').textContent === 'E-STOP latched'", timeout=5000)
    _wait_estop(console, latched=True, at=entry["at"])


def _check_bar(page, name: str) -> None:
    brand, extra, estop_title, reset_title = PAGES[name]
    bar = page.locator("header.topbar")
    assert bar.count() == 1
    assert bar.get_attribute("data-page")
    assert page.inner_text("header.topbar .brand") == brand
    for element_id in BAR_IDS:
        assert page.locator(f"header.topbar #{element_id}").count() == 1, f"{name}: no #{element_id} in the top bar"
    assert page.inner_text("#estop") == "E-STOP"
    assert page.get_attribute("#estop", "class") == "estop"
    assert page.get_attribute("#estop", "title") == estop_title
    assert page.get_attribute("#reset", "title") == reset_title
    assert page.get_attribute("#estop-status", "role") == "status"
    if extra:
        assert page.locator(f"header.topbar {extra}").count() == 1, f"{name}: no {extra}"
    links = page.locator("header.topbar nav a")
    assert [links.nth(i).get_attribute("href") for i in range(links.count())] == NAV
    assert page.locator("header.topbar nav a.here").get_attribute("href") == name
    # the bar sits in view (sticky at the top) with E-STOP visible
    assert page.locator("#estop").is_visible()


@contextlib.contextmanager
def _signed_in(browser, console, token: str, init_script: str | None = None):
    """A signed-in page (init_script runs on every page opened after the sign-in); no page errors."""
    context, page = sign_in(browser, console, token, "dashboard.html")
    if init_script:
        context.add_init_script(init_script)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        yield page
        assert not errors, errors
    finally:
        context.close()


def _open(page, console, name: str, role: str) -> None:
    """Open a page: its top bar as every page has it, filled in with the server's mode and the role."""
    page.goto(f"{console.base_url}/{name}")
    _check_bar(page, name)
    page.wait_for_function(f"document.getElementById('role').textContent === 'role: {role}'", timeout=10000)
    page.wait_for_function("!document.getElementById('mode').textContent.includes('…')", timeout=10000)
    assert "server unreachable" not in page.inner_text("#mode")


def test_the_top_bar_on_every_page_and_estop_from_each(browser, console):
    with _signed_in(browser, console, console.admin_token) as page:
        for name in PAGES:
            _open(page, console, name, "admin")
            page.wait_for_function("document.getElementById('ws-status').textContent === 'events: live'", timeout=15000)
            assert "good" in page.get_attribute("#ws-status", "class")

            _press_estop(page, console, name)
            page.wait_for_function("document.body.classList.contains('estopped')", timeout=5000)

            # Reset sends POST /reset and shows the server's answer. The simulated devices may refuse
            # to come back on a loaded machine ("a device did not come back"): then the page must say so.
            # (The operator page re-reads the state after either answer, so a refusal's text may be
            # replaced by "E-STOP latched" at once: every text the status takes is recorded.)
            page.evaluate("""() => {
              const status = document.getElementById('estop-status');
              window.__statusTexts = [];
              new MutationObserver(() => window.__statusTexts.push(status.textContent))
                .observe(status, { childList: true, characterData: true, subtree: true });
            }""")
            with page.expect_response("**/api/v1/reset") as answer:
                page.click("#reset")
            if answer.value.ok:
                _wait_estop(console, latched=False)
                page.wait_for_function("!document.body.classList.contains('estopped')", timeout=5000)
            else:
                assert answer.value.status == 409, answer.value.text()
                page.wait_for_function("window.__statusTexts.some((t) => t.startsWith('reset refused'))", timeout=5000)
                assert _estop(console)["latched"]


def test_estop_works_from_the_top_bar_with_the_events_socket_down(browser, console):
    with _signed_in(browser, console, console.token("viewer"), NO_SOCKET) as page:
        for name in PAGES:
            _open(page, console, name, "viewer")
            page.wait_for_function("window.__wsAttempts >= 1", timeout=5000)
            assert page.inner_text("#ws-status") == "events: offline"

            _press_estop(page, console, name)
            assert page.inner_text("#ws-status") == "events: offline"
