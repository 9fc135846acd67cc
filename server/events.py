"""Fan-out of console events to WebSocket clients: `{"type": ..., "data": ..., "t": ...}` (issue 6).

Types: "state" (device state: ≥ 10 Hz while a job runs), "job" (job started/step/finished),
"selection", "fault", "estop", "reset", "cow", "frozen", "control", "auto_apply", "device",
"calibration", "experiment", "hello", "pong" — each message and its data defined once in
server/schemas.py (`WS_MESSAGES`; a type not defined there is refused). Publishers may be any
thread (the executor's, the grabber's); each subscriber has a small bounded queue on the server's
event loop. A client that cannot keep up loses its *oldest* queued messages (state is superseded
by the next one anyway), so the server never accumulates memory for a slow client. The last events are kept for the
dashboard's event log (`recent()`).
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from server.schemas import ws_message

__all__ = ["EventBus", "Subscription", "as_plain", "jsonable"]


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


class Subscription:
    def __init__(self, bus: EventBus, loop: asyncio.AbstractEventLoop, maxsize: int) -> None:
        self.bus, self.loop = bus, loop
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize=maxsize)
        self.dropped = 0

    def _put(self, text: str) -> None:  # on the loop's thread
        while self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(text)

    async def get(self) -> str:
        return await self.queue.get()

    def close(self) -> None:
        self.bus._unsubscribe(self)


class EventBus:
    def __init__(self, *, history: int = 500, queue_size: int = 64) -> None:
        self._subscribers: set[Subscription] = set()
        self._lock = threading.Lock()
        self._recent: deque[dict[str, Any]] = deque(maxlen=history)
        self.queue_size = queue_size
        self.published = 0

    def subscribe(self) -> Subscription:
        sub = Subscription(self, asyncio.get_running_loop(), self.queue_size)
        with self._lock:
            self._subscribers.add(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subscribers.discard(sub)

    @property
    def subscriber_count(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def publish(self, type_: str, data: Any, *, keep: bool = True, plain: bool = False) -> None:
        """Send to every subscriber (from any thread). `keep`: remember it in `recent()` (state is not kept);
        `plain`: data is already plain JSON types."""
        message = ws_message(type_, data if plain else jsonable(data), time.time())
        text = json.dumps(message, allow_nan=False)
        with self._lock:
            if keep:
                self._recent.append(message)
            subscribers = list(self._subscribers)
            self.published += 1
        for sub in subscribers:
            try:
                sub.loop.call_soon_threadsafe(sub._put, text)
            except RuntimeError:  # its loop is closed: the client is gone
                self._unsubscribe(sub)

    def recent(self, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            items = list(self._recent)
        return items[-limit:]
