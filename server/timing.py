"""`Server-Timing: app;dur=<ms>` on every HTTP response: the time from the request reaching the app
to its response headers (streams: to the first part). Benchmarks and browsers' dev tools read it to
tell the server's own time from the network's and the OS scheduler's."""

from __future__ import annotations

import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class ServerTimingMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()

        async def timed_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                duration_ms = (time.perf_counter() - started) * 1e3
                # `app` first, then any steps the endpoint timed (its own server-timing header): one header
                headers, steps = [], []
                for name, value in message.get("headers", []):
                    (steps if name.lower() == b"server-timing" else headers).append((name, value))
                value = ", ".join([f"app;dur={duration_ms:.3f}"] + [v.decode() for _, v in steps if v])
                headers.append((b"server-timing", value.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, timed_send)


class Phases:
    """Named durations inside one request, for its `Server-Timing` header next to `app`:
    `with phases("estimate"): ...`, then `phases.header()` → "estimate;dur=1.234, track;dur=0.5"."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    def __call__(self, name: str) -> _Phase:
        return _Phase(self, name)

    def header(self) -> str:
        return ", ".join(f"{name};dur={ms:.3f}" for name, ms in self.ms.items())


class _Phase:
    __slots__ = ("phases", "name", "started")

    def __init__(self, phases: Phases, name: str) -> None:
        self.phases, self.name = phases, name

    def __enter__(self) -> None:
        self.started = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        ms = (time.perf_counter() - self.started) * 1e3
        self.phases.ms[self.name] = self.phases.ms.get(self.name, 0.0) + ms
