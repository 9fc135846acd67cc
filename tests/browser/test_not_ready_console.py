"""A console that is NOT ready, in a real browser (issue 19): what is missing is on the page.

A real `mothership serve` in hardware mode (tests/hardware_lab.py, as tests/server/test_missing_devices.py
runs it), its devices served by `mothership twin` processes on sockets, its cameras replaying a blank
frame — with no calibration file and servo_2's twin never started. Signed in as operator, Chromium
sees: the top bar's devices pill naming servo_2; the operator page's reasons under Apply; the setup
page's devices step failed with "Reconnect servo_2" and its stereo step to do with the calibration
page's link. Then servo_2's twin starts late, Reconnect servo_2 is clicked on the setup page, and the
devices step comes back done. Every wait has a deadline; every process is stopped by its PID.
"""

from __future__ import annotations

import pytest

from tests.browser.conftest import sign_in
from tests.hardware_lab import (
    TWINS,
    Console,
    Twin,
    assert_no_traceback,
    free_port,
    hardware_config,
    start_twins,
    wait_for,
    write_replay_frames,
)

pytestmark = pytest.mark.browser

DEVICES_STEP = "li.setup-step[data-step='devices']"
RECONNECT = f"{DEVICES_STEP} button.setup-action[data-device='servo_2']"
# the lab's background tries of a disconnected device double from 1 s: servo_2's twin is started only
# while the next one is at least this far off, so it is the click that reconnects it, not the backoff
CLICK_MARGIN_S = 5.0


@pytest.fixture
def not_ready(tmp_path):
    """(console, twins): serve in hardware mode without a calibration file, every twin but servo_2's up."""
    twins = {key: Twin(kind, seed, free_port(), tmp_path) for key, (kind, seed) in TWINS.items()}
    console: Console | None = None
    try:
        start_twins([twin for key, twin in twins.items() if key != "servo_2"])
        replay = tmp_path / "replay"
        replay.mkdir()
        config = hardware_config(tmp_path / "hw.toml", {key: twin.port for key, twin in twins.items()},
                                 replay=write_replay_frames(replay), calibration="calibration/lab.yaml")
        console = Console(config, tmp_path)
        yield console, twins
    finally:
        if console is not None:
            console.close()
        for twin in twins.values():
            twin.kill()


def test_the_pages_say_what_is_missing_and_reconnect_brings_servo_2_back(browser, not_ready):
    console, twins = not_ready
    late = twins["servo_2"]
    status, body = console.api("POST", "/auth/tokens", {"role": "operator", "name": "browser-operator"})
    assert status in (200, 201), body
    context, page = sign_in(browser, console, body["token"], "index.html")
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.wait_for_function("document.getElementById('role').textContent === 'role: operator'", timeout=15000)

        # 1. the top bar's devices pill: a problem, naming servo_2 (its port and fix in the title)
        page.wait_for_function("(() => { const pill = document.getElementById('devices');"
                               " return pill.classList.contains('bad') &&"
                               " pill.textContent.includes('servo_2 disconnected'); })()", timeout=15000)
        pill = page.locator("#devices")
        assert "no calibration" in pill.inner_text()
        title = pill.get_attribute("title")
        assert f"servo_2 ({late.url})" in title and "connection refused" in title, title
        assert "no active calibration" in title and "calibration/lab.yaml" in title, title

        # 2. the operator page's list under Apply: no calibration, servo_2 disconnected (and not homed)
        page.wait_for_function("document.querySelectorAll('#apply-blockers li').length >= 2", timeout=15000)
        blockers = page.locator("#apply-blockers li").all_inner_texts()
        assert blockers[0].startswith("no active calibration") and "calibration page" in blockers[0], blockers
        assert any(text.startswith("device servo_2 is disconnected") and late.url in text
                   for text in blockers), blockers
        assert any(text.startswith("axes not homed") for text in blockers), blockers
        assert page.locator("#apply").is_disabled()
        assert "no active calibration" in page.get_attribute("#apply", "title")

        # 3. the setup page: devices failed naming servo_2 with its Reconnect; stereo to do, linked
        page.goto(f"{console.base_url}/setup.html")
        page.wait_for_function(f"document.querySelector(\"{DEVICES_STEP}\")?.dataset.state === 'failed'",
                               timeout=15000)
        devices = page.locator(DEVICES_STEP)
        assert devices.locator(".step-state").inner_text() == "failed"
        why = devices.locator(".why").inner_text()
        assert f"servo_2 is disconnected ({late.url})" in why and "mothership twin" in why, why
        reconnect = page.locator(RECONNECT)
        assert reconnect.inner_text() == "Reconnect servo_2" and reconnect.is_enabled()
        stereo = page.locator("li.setup-step[data-step='stereo']")
        assert stereo.get_attribute("data-state") == "todo"
        assert stereo.locator(".step-state").inner_text() == "todo"
        assert "no active calibration" in stereo.locator(".why").inner_text()
        link = stereo.locator("a.setup-link")
        assert link.inner_text() == "Calibration page" and link.get_attribute("href") == "calibration.html#run-panel"
        assert page.inner_text("#setup-ready") == "not ready"

        # 4. servo_2's twin starts late; Reconnect servo_2 on the page brings it back
        wait_for(f"servo_2's next background try at least {CLICK_MARGIN_S} s away", lambda: (
            console.state()["devices"]["servo_2"]["retry_in_s"] or 0) >= CLICK_MARGIN_S, 60, 0.1)
        late.start().wait_listening()
        with page.expect_response("**/api/v1/devices/servo_2/reconnect", timeout=30000) as answer:
            page.click(RECONNECT)
        assert answer.value.status == 200, answer.value.text()
        assert answer.value.json()["state"] == "connected", answer.value.json()
        page.wait_for_function(
            f"(() => {{ const step = document.querySelector(\"{DEVICES_STEP}\");"
            f" return step && step.dataset.state === 'done' && !document.querySelector(\"{RECONNECT}\") &&"
            " !step.querySelector('.why').textContent.includes('servo_2 is disconnected'); })()", timeout=30000)
        assert page.inner_text("#setup-status") == "Reconnect servo_2: ok"
        assert page.inner_text(f"{DEVICES_STEP} .why").startswith("every device answers")
        # the top bar follows: only the calibration is missing now
        page.wait_for_function("document.getElementById('devices').textContent === 'no calibration'", timeout=15000)
        assert page.inner_text("#setup-ready") == "not ready"  # still no calibration
        assert not errors, errors
        assert_no_traceback(console)
    finally:
        context.close()
