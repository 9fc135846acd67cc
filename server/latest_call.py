"""Run a callable later on one background thread, keeping only the newest request.

For work a request or a tracker thread wants done but need not wait for, where a newer request
supersedes an older one: drawing the teat estimates in the 3D view (each viser property set is a
message: ~3 ms of a selection's time when drawn inline, and the live tracker has a new estimate for
every pair). A request submitted while another runs
is run after it; requests submitted meanwhile replace each other, so the queue never grows.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["LatestCall"]


class LatestCall:
    def __init__(self, name: str, *, min_interval_s: float = 0.0) -> None:
        """min_interval_s: at least this long (wall) from one call's start to the next's: a faster
        stream of requests is drawn at that rate, its newest always last."""
        self.name = name
        self.min_interval_s = float(min_interval_s)
        self._cond = threading.Condition()
        self._pending: tuple[Callable[..., Any], tuple[Any, ...]] | None = None
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self.runs = 0  # calls made (superseded ones are not counted)

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        with self._cond:
            if self._closed:
                return
            self._pending = (fn, args)
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name=self.name, daemon=True)
                self._thread.start()
            self._cond.notify()

    def wait_idle(self, timeout_s: float) -> bool:
        """True once nothing is pending or running (tests and shutdown)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._closed = True
            self._pending = None
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _loop(self) -> None:
        next_start = 0.0
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                while not self._closed and (wait_s := next_start - time.monotonic()) > 0:
                    self._cond.wait(wait_s)  # newer requests replace the pending one meanwhile
                if self._closed:
                    return
                (fn, args), self._pending = self._pending, None
                self._busy = True
            next_start = time.monotonic() + self.min_interval_s
            try:
                fn(*args)
                self.runs += 1
            except Exception:  # noqa: BLE001 - a failed draw must not end the thread
                log.exception("%s: a background call failed", self.name)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
