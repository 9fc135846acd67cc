"""Security headers on every answer (issue 18, "Access").

- `Content-Security-Policy`: scripts, styles, images and requests from this origin only (the pages
  have no inline script or style: web/README.md), the event WebSocket on this origin, and frames from
  this origin plus the viser 3D view, which is served on its own port of the same host — the operator
  page embeds it (web/operator.js `viserUrl`: this page's scheme and hostname, viser's port). Framing
  by other origins is refused (`frame-ancestors 'self'`).
- `X-Frame-Options: SAMEORIGIN` (the older form of frame-ancestors), `X-Content-Type-Options: nosniff`,
  `Referrer-Policy: same-origin`.

FastAPI's interactive docs (/docs, /redoc) load their scripts from a CDN and run an inline one: they
get every header but the CSP.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["SecurityHeadersMiddleware", "content_security_policy"]

NO_CSP_PREFIXES = ("/docs", "/redoc")
# A Host header we are willing to echo into the policy: a DNS name or IPv4 address, or a bracketed IPv6.
_HOST = re.compile(r"^(?:[A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\])(?::\d{1,5})?$")


def _hostname(host: str) -> str:
    if host.startswith("["):
        return host[: host.index("]") + 1]
    return host.rsplit(":", 1)[0] if ":" in host else host


def content_security_policy(scheme: str, host: str | None, viser_port: int | None) -> str:
    """The policy for a page answered to `scheme`://`host` (the request's Host header) when the 3D view
    listens on `viser_port` (None: no 3D view). An unusable Host gives the policy without the explicit
    WebSocket and viser sources ('self' still covers the page's own requests)."""
    secure = scheme in ("https", "wss")
    connect = ["'self'"]
    frames = ["'self'"]
    if host and _HOST.match(host):
        connect.append(f"{'wss' if secure else 'ws'}://{host}")  # 'self' covers it in CSP3 browsers; older need it
        if viser_port:
            frames.append(f"{'https' if secure else 'http'}://{_hostname(host)}:{int(viser_port)}")
    return "; ".join((
        "default-src 'self'", "script-src 'self'", "style-src 'self'", "img-src 'self'",
        f"connect-src {' '.join(connect)}", f"frame-src {' '.join(frames)}", "frame-ancestors 'self'",
        "base-uri 'self'", "form-action 'self'", "object-src 'none'",
    ))


class SecurityHeadersMiddleware:
    """`viser_port()`: the 3D view's port now, or None (read per page: viser may move off its port)."""

    def __init__(self, app: ASGIApp, viser_port: Callable[[], int | None] = lambda: None) -> None:
        self.app = app
        self.viser_port = viser_port

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        with_csp = not path.startswith(NO_CSP_PREFIXES)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("X-Frame-Options", "SAMEORIGIN")
                headers.setdefault("X-Content-Type-Options", "nosniff")
                headers.setdefault("Referrer-Policy", "same-origin")
                if with_csp:
                    try:
                        port = self.viser_port()
                    except Exception:  # noqa: BLE001 - no 3D view known: the policy without it
                        port = None
                    policy = content_security_policy(scope.get("scheme", "http"), Headers(scope=scope).get("host"),
                                                     port)
                    headers.setdefault("Content-Security-Policy", policy)
            await send(message)

        await self.app(scope, receive, send_with_headers)
