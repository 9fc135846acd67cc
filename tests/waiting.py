"""Waiting for a condition in tests (issue 14 item 4): a test waits for a condition, never for a sleep.

`wait_for` polls `predicate` on the host clock until it holds or `timeout_s` wall seconds pass, then fails
naming what it waited for. It is for tests that still need real time (a real pty, a real browser, a server
thread); the deadline is generous because a busy 2-core host is slow, not because the condition is.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout_s: float, what: str, *, poll_s: float = 0.01) -> T:
    """Return `predicate()`'s first truthy value; raise AssertionError naming `what` if none within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"waited {timeout_s} s for {what}: it did not happen")
        time.sleep(poll_s)


def inside(thread, function_name: str) -> bool:
    """Whether `thread` is now running (or blocked) inside a function of that name: for a test that must
    act only once another thread has demonstrably entered a blocking call."""
    import sys

    frame = sys._current_frames().get(thread.ident)
    while frame is not None:
        if frame.f_code.co_name == function_name:
            return True
        frame = frame.f_back
    return False
