"""Browser-test fixtures: the real console (create_app under uvicorn in a thread, simulated lab,
tmp data dir, free loopback ports) and Debian's Chromium driven by Playwright.

Playwright never downloads a browser here: it launches /usr/bin/chromium with every background
connection off (the machine has no network). Without that binary the tests are skipped, saying so.
"""

from __future__ import annotations

import json
import os
import urllib.request
from pathlib import Path

import pytest

CHROMIUM = Path(os.environ.get("MOTHERSHIP_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1600, "height": 1000}


def pytest_collection_modifyitems(config, items):
    if CHROMIUM.exists():
        return
    skip = pytest.mark.skip(reason=f"{CHROMIUM} is missing: `make test` installs Debian's chromium with apt-get "
                                   "(Playwright's own browser download cannot work offline)")
    for item in items:
        if "browser" in item.keywords:
            item.add_marker(skip)


class Console:
    """A running console: base URL, the admin token, the viser port, and a tiny API client."""

    def __init__(self, base_url: str, data_dir: Path) -> None:
        self.base_url = base_url
        self.data_dir = data_dir
        self.admin_token = (data_dir / "admin-token").read_text().strip()

    def api(self, method: str, path: str, body: object = None, token: str | None = None) -> object:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(f"{self.base_url}/api/v1{path}", data=data, method=method)
        request.add_header("Authorization", f"Bearer {token or self.admin_token}")
        if data is not None:
            request.add_header("Content-Type", "application/json")
        with urllib.request.urlopen(request, timeout=10) as response:
            return json.loads(response.read())

    def token(self, role: str) -> str:
        return self.api("POST", "/auth/tokens", {"role": role, "name": f"browser-{role}"})["token"]


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    """The real server on 127.0.0.1 with free ports (HTTP and viser) and a fresh data directory."""
    from tests.real_console import real_console  # shared with the Python client's test (tests/server/test_client.py)

    data_dir = tmp_path_factory.mktemp("console-data")
    with real_console(data_dir, viser_port=0) as base_url:
        yield Console(base_url, data_dir)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


def sign_in(browser, console: Console, token: str, page_name: str = "index.html", *, scene: bool = False,
            csp: bool = False):
    """A new browser context signed in through the sign-in page; returns (context, page) on `page_name`.

    scene=False starts the operator page with its 3D view switched off (the page remembers the
    choice): the viser client renders WebGL continuously, in software here, and would starve the
    rest of the test of CPU. The 3D-view test switches it on.

    csp=False bypasses the pages' Content-Security-Policy (server/security_headers.py): Playwright's
    `wait_for_function` evaluates its string predicate with eval, which the policy forbids. The
    policy itself is tested with csp=True (tests/browser/test_access_pages.py).
    """
    context = browser.new_context(viewport=VIEWPORT, bypass_csp=not csp)
    if not scene:
        context.add_init_script("try { localStorage.setItem('mothership.scene', 'off'); } catch (e) {}")
    page = context.new_page()
    page.goto(f"{console.base_url}/{page_name}")
    page.wait_for_url("**/signin.html*")
    page.fill("#token", token)
    page.click("#signin-button")
    page.wait_for_url(f"**/{page_name}*")
    return context, page
