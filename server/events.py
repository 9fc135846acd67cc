"""Fan-out of console events to WebSocket clients: `{"seq": ..., "type": ..., "data": ..., "t": ...}` (issue 6, 18).

Types: "state" (device state: ≥ 10 Hz while a job runs), "job" (job started/step/finished),
"selection", "fault", "estop", "reset", "cow", "frozen", "control", "auto_apply", "device",
"calibration", "experiment", "hello", "pong" — each message and its data defined once in
server/schemas.py (`WS_MESSAGES`; a type not defined there is refused). Publishers may be any
thread (the executor's, the grabber's); each subscriber has a queue on the server's event loop.

Every published message carries `seq`, the bus's sequence number (1, 2, … one per message, the same
on every socket), so a client can tell what it did not get. What a slow client may miss:

- a *snapshot* — a message the next one of its kind supersedes: "state", and whatever a publisher
  marks `keep=False` (a calibration's or an experiment's progress) — is kept only as the latest of
  its kind (per `run_id`); an older one not yet sent is dropped, so a gap in `seq` is always and
  only superseded snapshots;
- every other message (job events, selection, E-stop, reset, fault, control, frozen, cow, …) is
  never dropped: they go out in `seq` order. A client whose backlog of those passes a bound
  (`max_backlog` messages or `max_backlog_bytes`) is unsubscribed at once (its memory freed) and
  its socket closed with `SLOW_CLIENT_CLOSE` and a reason saying so: it reconnects, and the hello
  carries the recent events. Memory stays bounded and nothing is silently lost.

The last non-snapshot events are kept for the dashboard's event log and the hello (`recent()`).
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from collections.abc import Hashable
from typing import Any

import numpy as np

from server.schemas import ws_message

__all__ = ["EventBus", "SLOW_CLIENT_CLOSE", "SubscriberTooSlow", "Subscription", "as_plain", "jsonable"]

SLOW_CLIENT_CLOSE = 4429  # WebSocket close code (application range; 429 as in "too many"): backlog over the bound
MAX_BACKLOG = 2000  # undelivered non-snapshot messages of one client (a job sends a few hundred)
MAX_BACKLOG_BYTES = 8 * 2 ** 20


def jsonable(value: Any) -> Any:
    """Plain JSON types: numpy arrays/scalars to lists/numbers, enums to values, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if hasattr(value, "value") and hasattr(type(value), "__members__"):  # an Enum
        return jsonable(value.value)
    if value is None or isinstance(value, (str, int, bool)):
        return value
    return str(value)


def as_plain(value: Any) -> Any:
    """`jsonable(value)`, without its walk when `value` is already plain, finite JSON: the C encoder
    checks that at a fraction of the walk's cost (a selection's body: ~0.2 ms against ~1 ms)."""
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):  # numpy scalars or arrays, enums, NaN or inf: convert them
        return jsonable(value)
    return value


class SubscriberTooSlow(Exception):
    """Its client's backlog of messages that are never dropped passed the bound: it was unsubscribed."""


class Subscription:
    """One client's queue, on its event loop's thread: the non-snapshot messages in order, and the
    latest snapshot of each kind; `get()` hands them out in `seq` order."""

    def __init__(self, bus: EventBus, loop: asyncio.AbstractEventLoop, start_seq: int, *,
                 max_backlog: int, max_backlog_bytes: int) -> None:
        self.bus, self.loop = bus, loop
        self.start_seq = start_seq  # the last message published before it: every later one comes here
        self.max_backlog, self.max_backlog_bytes = max_backlog, max_backlog_bytes
        self._events: deque[tuple[int, str]] = deque()
        self._snapshots: dict[Hashable, tuple[int, str]] = {}
        self._backlog_bytes = 0
        self._ready = asyncio.Event()
        self.too_slow = asyncio.Event()  # set once unsubscribed for a backlog over the bound
        self.reason: str | None = None
        self.dropped = 0  # snapshots superseded before they were sent

    @property
    def backlog(self) -> int:
        return len(self._events)

    def _put(self, seq: int, text: str, key: Hashable | None) -> None:  # on the loop's thread
        if self.reason is not None:
            return
        if key is None:
            self._events.append((seq, text))
            self._backlog_bytes += len(text)
            if len(self._events) > self.max_backlog or self._backlog_bytes > self.max_backlog_bytes:
                self._overflow()
                return
        else:
            if self._snapshots.pop(key, None) is not None:
                self.dropped += 1
            self._snapshots[key] = (seq, text)
        self._ready.set()

    def _overflow(self) -> None:
        # a WebSocket close reason: at most 123 bytes
        self.reason = (f"too slow: {len(self._events)} events ({self._backlog_bytes / 2 ** 20:.1f} MB) unread, "
                       f"bound {self.max_backlog} / {self.max_backlog_bytes / 2 ** 20:g} MB; reconnect: the hello "
                       "has the recent ones")
        self._events.clear()
        self._snapshots.clear()
        self._backlog_bytes = 0
        self.close()
        self.too_slow.set()
        self._ready.set()

    def get_nowait(self) -> str | None:
        """The next message (lowest `seq`) or None; SubscriberTooSlow once over the bound."""
        if self.reason is not None:
            raise SubscriberTooSlow(self.reason)
        first = self._events[0][0] if self._events else math.inf
        snapshot = min(self._snapshots.items(), key=lambda item: item[1][0], default=None)
        if snapshot is not None and snapshot[1][0] < first:
            del self._snapshots[snapshot[0]]
            return snapshot[1][1]
        if not self._events:
            return None
        _, text = self._events.popleft()
        self._backlog_bytes -= len(text)
        return text

    async def get(self) -> str:
        while (text := self.get_nowait()) is None:
            self._ready.clear()
            await self._ready.wait()
        return text

    def close(self) -> None:
        self.bus._unsubscribe(self)


def _snapshot_key(type_: str, data: Any) -> Hashable:
    """Which earlier snapshot a snapshot supersedes: the last of its type (and of its run)."""
    return type_, data.get("run_id") if isinstance(data, dict) else None


class EventBus:
    def __init__(self, *, history: int = 500, max_backlog: int = MAX_BACKLOG,
                 max_backlog_bytes: int = MAX_BACKLOG_BYTES) -> None:
        self._subscribers: set[Subscription] = set()
        self._lock = threading.Lock()
        self._recent: deque[dict[str, Any]] = deque(maxlen=history)
        self.max_backlog, self.max_backlog_bytes = max_backlog, max_backlog_bytes
        self._seq = 0
        self.published = 0

    def subscribe(self) -> Subscription:
        """A queue on the running loop for every message published from now on (seq > its `start_seq`)."""
        loop = asyncio.get_running_loop()
        with self._lock:
            sub = Subscription(self, loop, self._seq, max_backlog=self.max_backlog,
                               max_backlog_bytes=self.max_backlog_bytes)
            self._subscribers.add(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subscribers.discard(sub)

    @property
    def subscriber_count(self) -> int:
        with self._lock:
            return len(self._subscribers)

    @property
    def seq(self) -> int:
        """The last sequence number given."""
        with self._lock:
            return self._seq

    def publish(self, type_: str, data: Any, *, keep: bool = True, plain: bool = False,
                snapshot: bool | None = None) -> int:
        """Send to every subscriber (from any thread); returns the message's `seq`. `keep`: remember it
        in `recent()`; `snapshot` (default: not `keep`): the next one of its type (and `run_id`)
        supersedes it, so a slow client may miss it; `plain`: data is already plain JSON types."""
        message = ws_message(type_, data if plain else jsonable(data), time.time())
        body = json.dumps(message, allow_nan=False)  # encoded outside the lock; its seq is put in front below
        key = _snapshot_key(type_, message["data"]) if (not keep if snapshot is None else snapshot) else None
        with self._lock:
            # under the lock: seq order is the order every loop is handed the messages (call_soon is FIFO)
            self._seq += 1
            seq = self._seq
            message["seq"] = seq
            text = f'{{"seq": {seq}, {body[1:]}'
            if keep:
                self._recent.append(message)
            by_loop: dict[asyncio.AbstractEventLoop, list[Subscription]] = {}
            for sub in self._subscribers:
                by_loop.setdefault(sub.loop, []).append(sub)
            self.published += 1
            for loop, subs in by_loop.items():
                try:  # one wake-up per loop, not per client
                    loop.call_soon_threadsafe(_deliver, subs, seq, text, key)
                except RuntimeError:  # its loop is closed: those clients are gone
                    self._subscribers.difference_update(subs)
        return seq

    def recent(self, limit: int = 100, *, up_to_seq: int | None = None) -> list[dict[str, Any]]:
        """The last `limit` kept messages, oldest first (up to `seq` `up_to_seq`)."""
        with self._lock:
            items = list(self._recent)
        if up_to_seq is not None:
            items = [m for m in items if m["seq"] <= up_to_seq]
        return items[-limit:]


def _deliver(subs: list[Subscription], seq: int, text: str, key: Hashable | None) -> None:
    for sub in subs:
        sub._put(seq, text, key)
