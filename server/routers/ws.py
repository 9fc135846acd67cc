"""WS /api/v1/ws — the event stream: JSON `{"type", "data", "t"}` messages (server/events.py).

Sign in with the cookie, `Authorization: Bearer`, or `?token=`; a connection without a valid token
is closed with code 4401 (4403: role too low). A browser's `Origin` header must be this server's
own origin (the Host it was asked for) or one of `Settings.ws_allowed_origins`, else the connection
is closed with 1008 (policy violation): another site's page cannot open the console's sockets with
the operator's cookie. A token revoked while its socket is open closes it (4401) within
`REVERIFY_S`. The first message is "hello" with who you are,
the current state and the recent events; then state (≥ 10 Hz while a job runs), job steps,
selections, faults, E-stop. Messages from the client are ignored, except {"type": "ping"} → "pong".

Every message from the bus carries its `seq` (server/events.py); the hello's `seq` is the last one
its `recent` covers, so the messages after it continue from there with no duplicate. A gap in `seq`
is superseded state snapshots only: every other message arrives, in order. A client so slow that
its backlog of those passes the bus's bound is closed with code 4429 (`SLOW_CLIENT_CLOSE`) and a
reason saying so: reconnect (the new hello carries the recent events).
"""

from __future__ import annotations

import asyncio
import json
from urllib.parse import urlsplit

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.auth import Principal, token_from_request
from server.events import SLOW_CLIENT_CLOSE, SubscriberTooSlow, Subscription
from server.schemas import HelloData, HelloMessage, PongMessage

router = APIRouter(tags=["events"])

REVERIFY_S = 1.0  # wall time between checks that an open socket's token is still valid (revocation)
POLICY_VIOLATION = 1008
DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


def _origin_key(scheme: str, netloc: str) -> tuple[str, int | None] | None:
    """(hostname, port) of `netloc` with the scheme's default port filled in; None if malformed."""
    try:
        parsed = urlsplit(f"//{netloc}")
        return (parsed.hostname or "").lower(), parsed.port or DEFAULT_PORTS.get(scheme)
    except ValueError:
        return None


def origin_allowed(origin: str | None, host: str | None, scheme: str, allowed: list[str]) -> bool:
    """No Origin (not a browser) is allowed; a browser's must be the Host it asked (same origin, so the
    console behind a reverse proxy that keeps the Host works) or in `allowed` (normalised origins)."""
    if origin is None:
        return True
    origin = origin.strip().lower()
    if origin in allowed:
        return True
    parsed = urlsplit(origin)
    if parsed.scheme not in ("http", "https") or not parsed.netloc or not host:
        return False  # "null" (a sandboxed or file page) and anything not an origin
    mine = _origin_key(parsed.scheme, host)
    return mine is not None and mine[0] != "" and _origin_key(parsed.scheme, parsed.netloc) == mine


async def authenticate_ws(websocket: WebSocket, role: str) -> tuple[Principal | None, object]:
    services = getattr(websocket.app.state, "services", None)
    if services is None:
        await websocket.close(code=1013, reason="the console is starting or stopping")
        return None, None
    origin = websocket.headers.get("origin")
    if not origin_allowed(origin, websocket.headers.get("host"), websocket.url.scheme,
                          services.settings.ws_allowed_origins):
        await websocket.close(code=POLICY_VIOLATION, reason=f"Origin {origin[:100]!r} is not this console's origin "
                                                            "(nor in ws_allowed_origins)")
        return None, services
    token = token_from_request(websocket, services.settings.cookie_name)
    principal = services.tokens.verify(token)
    if principal is None:
        await websocket.close(code=4401, reason="sign in: give a valid token")
        return None, services
    if not principal.has(role):
        await websocket.close(code=4403, reason=f"this needs the {role} role")
        return None, services
    websocket.state.token = token  # for close_when_revoked
    return principal, services


async def close_when_revoked(websocket: WebSocket, services) -> None:
    """Runs beside a socket's loop: once its token no longer verifies (revoked: TokenStore.revoke clears
    the cache, so the next check reads the database), close it with 4401. The loop then ends on its
    next send or receive."""
    token = websocket.state.token
    while True:
        await asyncio.sleep(REVERIFY_S)
        if services.tokens.verify(token) is None:
            try:
                await websocket.close(code=4401, reason="your token was revoked: sign in again")
            except Exception:  # noqa: BLE001 - closed already, or the client went meanwhile
                pass
            return


@router.websocket("/ws")
async def events(websocket: WebSocket) -> None:
    principal, services = await authenticate_ws(websocket, "viewer")
    if principal is None:
        return
    await websocket.accept()
    subscription = services.bus.subscribe()
    state = services.monitor.snapshot() if services.monitor else None
    if state is not None and state.get("sampled") is False:
        state = None  # the monitor has not composed its first snapshot yet: the next "state" message brings it
    hello = HelloMessage(seq=subscription.start_seq, data=HelloData(
        name=principal.name, role=principal.role, state=state,
        recent=services.bus.recent(50, up_to_seq=subscription.start_seq))).model_dump(mode="json")
    pongs: asyncio.Queue[str] = asyncio.Queue(maxsize=8)

    async def receive() -> None:
        while True:
            text = await websocket.receive_text()
            try:
                message = json.loads(text)
            except ValueError:
                continue
            if isinstance(message, dict) and message.get("type") == "ping" and not pongs.full():
                pongs.put_nowait(PongMessage(data=message.get("data")).model_dump_json())

    receiver = asyncio.create_task(receive())
    watcher = asyncio.create_task(close_when_revoked(websocket, services))
    too_slow = asyncio.create_task(subscription.too_slow.wait())
    tasks = [receiver, watcher, too_slow]
    try:
        await websocket.send_text(json.dumps(hello, allow_nan=False))
        while not receiver.done() and not watcher.done():
            getter = asyncio.create_task(subscription.get())
            ponger = asyncio.create_task(pongs.get())
            tasks[3:] = [getter, ponger]
            done, pending = await asyncio.wait({getter, ponger, receiver, watcher},
                                               return_when=asyncio.FIRST_COMPLETED)
            for task in (getter, ponger):
                if task in done and not watcher.done():
                    await _send(websocket, task.result(), subscription, too_slow)
                else:
                    task.cancel()
    except SubscriberTooSlow as slow:
        await _close_too_slow(websocket, str(slow))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        for task in tasks:
            task.cancel()
        subscription.close()


async def _send(websocket: WebSocket, text: str, subscription: Subscription, too_slow: asyncio.Task) -> None:
    """Send `text`, unless the client falls past the bus's bound meanwhile: a send to a client that
    does not read blocks (the transport's buffer is full), and the bound must still cut it off."""
    sender = asyncio.create_task(websocket.send_text(text))
    await asyncio.wait({sender, too_slow}, return_when=asyncio.FIRST_COMPLETED)
    if not sender.done():
        sender.cancel()
        raise SubscriberTooSlow(subscription.reason)
    sender.result()


async def _close_too_slow(websocket: WebSocket, reason: str) -> None:
    try:  # a close frame to a client that does not read may never drain: do not wait for it for ever
        await asyncio.wait_for(websocket.close(code=SLOW_CLIENT_CLOSE,
                                               reason=reason.encode()[:123].decode(errors="ignore")), 5.0)
    except Exception:  # noqa: BLE001 - gone meanwhile, or stuck: the server drops the connection as the handler ends
        pass
