"""LatestCall: work handed to one background thread, the newest request winning."""

from __future__ import annotations

import threading

from server.latest_call import LatestCall


def test_requests_made_while_one_runs_collapse_into_the_newest():
    gate, started = threading.Event(), threading.Event()
    seen: list[int] = []

    def work(n: int) -> None:
        if n == 0:
            started.set()
            gate.wait(5.0)
        seen.append(n)

    later = LatestCall("test")
    try:
        later.submit(work, 0)
        assert started.wait(5.0)
        for n in range(1, 6):  # while 0 runs: only the newest survives
            later.submit(work, n)
        gate.set()
        assert later.wait_idle(5.0)
        assert seen == [0, 5] and later.runs == 2
    finally:
        later.close()


def test_a_failing_call_is_logged_and_the_thread_goes_on(caplog):
    seen: list[str] = []
    later = LatestCall("test")
    try:
        later.submit(lambda: 1 / 0)
        assert later.wait_idle(5.0)
        later.submit(seen.append, "after")
        assert later.wait_idle(5.0)
        assert seen == ["after"] and "background call failed" in caplog.text
    finally:
        later.close()


def test_a_minimum_interval_draws_the_newest_last():
    seen: list[int] = []
    later = LatestCall("test", min_interval_s=0.05)
    try:
        for n in range(20):
            later.submit(seen.append, n)
        assert later.wait_idle(5.0)
        assert seen[-1] == 19 and len(seen) < 20
    finally:
        later.close()


def test_closed_it_takes_no_more_work():
    seen: list[int] = []
    later = LatestCall("test")
    later.close()
    later.submit(seen.append, 1)
    assert later.wait_idle(1.0) and seen == []
