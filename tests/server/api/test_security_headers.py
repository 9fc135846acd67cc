"""Security headers, CSRF and the WebSocket Origin check (issue 18) against the real console with its
3D view: the pages' Content-Security-Policy allows the viser embed and nothing else, no framing by
other origins; a cookie-signed change needs X-Mothership-Request; a foreign Origin cannot open a socket."""

from __future__ import annotations

import re
from html.parser import HTMLParser

import pytest
from starlette.websockets import WebSocketDisconnect

from drivers.config_files import web_dir
from server.security_headers import content_security_policy
from tests.server.api.conftest import call

CONSOLE_SETTINGS = {"viser_port": 0, "ws_allowed_origins": ["https://proxy.example:8443"]}  # a real 3D view

PAGES = sorted(p.name for p in web_dir().glob("*.html"))


def policy(response) -> dict[str, list[str]]:
    directives = {}
    for part in response.headers["content-security-policy"].split(";"):
        name, *values = part.split()
        directives[name] = values
    return directives


@pytest.mark.parametrize("page", PAGES + [""])
def test_every_page_has_the_policy_and_cannot_be_framed_elsewhere(console, page):
    console.client.cookies.clear()
    response = console.client.get(f"/{page}")
    assert response.status_code == 200
    csp = policy(response)
    viser = console.services.scene3d.port
    assert csp["default-src"] == ["'self'"] and csp["script-src"] == ["'self'"] and csp["style-src"] == ["'self'"]
    assert csp["frame-src"] == ["'self'", f"http://testserver:{viser}"]  # the viser embed, nothing else
    assert csp["frame-ancestors"] == ["'self'"] and csp["object-src"] == ["'none'"]
    assert csp["connect-src"] == ["'self'", "ws://testserver"]
    assert response.headers["x-frame-options"] == "SAMEORIGIN"
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["referrer-policy"] == "same-origin"


def test_the_policy_follows_the_host_asked_and_the_scheme():
    assert "frame-src 'self' https://[::1]:8080;" in content_security_policy("https", "[::1]:8443", 8080)
    assert "connect-src 'self' wss://console.example;" in content_security_policy("https", "console.example", 8080)
    # a Host that is not a host name is not echoed into the header
    assert "frame-src 'self';" in content_security_policy("http", "evil\" 'unsafe-inline'", 8080)
    assert "frame-src 'self';" in content_security_policy("http", "console.example:8000", None)


def test_api_answers_and_errors_carry_the_headers_and_docs_keep_their_scripts(console):
    console.client.cookies.clear()
    refused = console.client.get("/api/v1/state")
    assert refused.status_code == 401 and refused.headers["x-content-type-options"] == "nosniff"
    assert "frame-ancestors 'self'" in refused.headers["content-security-policy"]
    docs = console.client.get("/docs")
    assert docs.status_code == 200 and "content-security-policy" not in docs.headers  # CDN + inline script
    assert docs.headers["x-frame-options"] == "SAMEORIGIN"


class _Inline(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.found: list[str] = []

    def handle_starttag(self, tag, attrs):
        names = dict(attrs)
        if tag == "script" and "src" not in names:
            self.found.append("<script> without src")
        if tag == "style":
            self.found.append("<style>")
        for name in names:
            if name == "style" or name.startswith("on"):
                self.found.append(f"<{tag} {name}=...>")
        if tag == "a" and (names.get("href") or "").startswith("javascript:"):
            self.found.append("javascript: link")


@pytest.mark.parametrize("page", PAGES)
def test_no_page_needs_what_the_policy_blocks(page):
    parser = _Inline()
    parser.feed((web_dir() / page).read_text())
    assert parser.found == [], f"{page}: the CSP (style-src/script-src 'self') blocks {parser.found}"


@pytest.mark.parametrize("script", sorted(p.name for p in web_dir().glob("*.js")))
def test_no_script_writes_inline_styles_or_evaluates_code(script):
    text = (web_dir() / script).read_text()
    blocked = re.findall(r"setAttribute\(\s*[\"']style[\"']|\beval\(|new Function\(|style=\\?[\"']", text)
    assert blocked == [], f"{script}: the CSP blocks {blocked}"


def test_a_cookie_signed_change_needs_the_custom_header(console):
    client = console.client
    client.cookies.clear()
    assert client.post("/api/v1/auth/signin", json={"token": console.tokens["operator"]}).status_code == 200
    try:
        assert client.get("/api/v1/cameras").status_code == 200  # reading needs no header
        refused = client.post("/api/v1/cameras/freeze", json={"frozen": False})
        assert refused.status_code == 403
        assert refused.json()["message"].startswith("X-Mothership-Request"), refused.json()
        done = client.post("/api/v1/cameras/freeze", json={"frozen": False}, headers={"X-Mothership-Request": "1"})
        assert done.status_code == 200, done.text
        # a Bearer client is not a browser: no header needed, even with a cookie beside it
        bearer = client.post("/api/v1/cameras/freeze", json={"frozen": False}, headers=console.headers("operator"))
        assert bearer.status_code == 200, bearer.text
        # sign-out needs no sign-in, so no header either
        assert client.post("/api/v1/auth/signout").status_code == 200
    finally:
        client.cookies.clear()


def _closed_code(console, path: str, origin: str | None, **kwargs) -> int | None:
    headers = {**console.headers("viewer"), **({} if origin is None else {"Origin": origin})}
    try:
        with console.client.websocket_connect(path, headers=headers, **kwargs) as ws:
            if path.endswith("/ws") and "cameras" in path:
                ws.receive_bytes()
            else:
                assert ws.receive_json()["type"] == "hello"
    except WebSocketDisconnect as closed:
        return closed.code
    return None


@pytest.mark.parametrize("origin", ["http://evil.example", "http://testserver:8001", "https://testserver.evil",
                                    "null", "file://"])
def test_a_websocket_from_another_origin_is_closed(console, origin):
    console.client.cookies.clear()
    assert _closed_code(console, "/api/v1/ws", origin) == 1008
    assert _closed_code(console, "/api/v1/cameras/left/ws", origin) == 1008


@pytest.mark.parametrize("origin", [None, "http://testserver", "http://TESTSERVER:80", "https://proxy.example:8443"])
def test_a_websocket_from_this_origin_or_an_allowed_one_opens(console, origin):
    console.client.cookies.clear()
    assert _closed_code(console, "/api/v1/ws", origin) is None
    assert _closed_code(console, "/api/v1/cameras/left/ws", origin) is None
