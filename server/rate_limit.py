"""Failed sign-ins per client, limited (issue 18, "Access"): `max_failures` in a sliding `window_s`,
then every sign-in from that client is refused (429 with Retry-After) until the oldest failure in
the window is `window_s` old.

Time is the host's monotonic clock, not the lab's Clock (drivers/clock.py): the lab's clock models
device time (virtual in tests and benches, advancing only when the lab waits), while this limit is a
defence against a person or a script guessing tokens at the speed of the network, which only wall
time measures. `now` is a parameter so a test can move time on without sleeping.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

__all__ = ["FailureLimit"]

MAX_CLIENTS = 10_000  # remembered clients: beyond this, the ones with no failure in the window are forgotten


class FailureLimit:
    def __init__(self, max_failures: int = 10, window_s: float = 60.0, *,
                 now: Callable[[], float] = time.monotonic) -> None:  # wall time: see the module's docstring
        if max_failures < 1:
            raise ValueError("max_failures: at least 1")
        if not window_s > 0:
            raise ValueError("window_s: must be > 0")
        self.max_failures = int(max_failures)
        self.window_s = float(window_s)
        self.now = now
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, client: str, now: float) -> deque[float]:
        failures = self._failures.get(client)
        if failures is None:
            return deque()
        while failures and now - failures[0] >= self.window_s:
            failures.popleft()
        if not failures:
            del self._failures[client]
        return failures

    def retry_after_s(self, client: str) -> int | None:
        """Whole seconds until `client` may try again (≥ 1), or None if it may now."""
        with self._lock:
            now = self.now()
            failures = self._recent(client, now)
            if len(failures) < self.max_failures:
                return None
            return max(1, math.ceil(failures[-self.max_failures] + self.window_s - now))

    def failed(self, client: str) -> None:
        with self._lock:
            now = self.now()
            if len(self._failures) >= MAX_CLIENTS:
                for other in list(self._failures):
                    self._recent(other, now)
            failures = self._failures.setdefault(client, deque())
            failures.append(now)
            while len(failures) > self.max_failures:
                failures.popleft()
