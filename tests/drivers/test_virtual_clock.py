"""The discrete-event clock: exact wake-up times, a fixed order, no freezes, the same run every time."""

from __future__ import annotations

import random
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.clock import ManualClock, RealTimeClock, make_clock
from drivers.virtual_clock import VirtualClock


def test_a_lone_sleep_jumps_straight_to_its_end():
    clock = VirtualClock()
    started = time.perf_counter()
    clock.sleep_s(3600.0)
    assert clock.now_s() == 3600.0
    assert time.perf_counter() - started < 1.0  # an hour of clock time costs no wall time


@settings(max_examples=25, deadline=None)
@given(st.lists(st.lists(st.floats(0.0, 5.0, allow_nan=False), min_size=1, max_size=6), min_size=1, max_size=5))
def test_participants_wake_exactly_when_they_asked_in_time_order(sleeps_per_thread):
    clock = VirtualClock()
    log: list[tuple[float, int, float]] = []

    def worker(index: int, sleeps: list[float]) -> None:
        for duration in sleeps:
            asked = clock.now_s() + duration
            clock.sleep_s(duration)
            log.append((clock.now_s(), index, asked))

    with clock.participate("main"):
        threads = [clock.start_thread(worker, name=f"w{i}", args=(i, s)) for i, s in enumerate(sleeps_per_thread)]
        for thread in threads:
            thread.join()
    for woke, _, asked in log:
        assert woke == pytest.approx(asked, abs=1e-12)  # never early, never late
    assert [entry[0] for entry in log] == sorted(entry[0] for entry in log)  # time never runs backwards
    assert clock.now_s() == pytest.approx(max(sum(s) for s in sleeps_per_thread), abs=1e-9)


def _scenario(seed: int) -> list[tuple]:
    """Threads that sleep, signal each other, share a lock across a wait and draw from one RNG."""
    clock = VirtualClock()
    rng = random.Random(seed)
    shared = clock.lock()
    ping = clock.event()
    log: list[tuple] = []

    def chatter(index: int) -> None:
        for _ in range(20):
            with shared:
                clock.sleep_s(rng.random() * 0.01)  # held across a wait: must not freeze the others
                log.append(("chat", index, round(clock.now_s(), 12), rng.random()))
            if rng.random() < 0.3:
                ping.set()
            clock.sleep_s(0)

    def listener() -> None:
        while len([e for e in log if e[0] == "chat"]) < 60:
            got = ping.wait(0.005)
            ping.clear()
            log.append(("heard", got, round(clock.now_s(), 12)))

    with clock.participate("main"):
        threads = [clock.start_thread(chatter, name=f"c{i}", args=(i,)) for i in range(3)]
        threads.append(clock.start_thread(listener, name="listener"))
        for thread in threads:
            thread.join()
    return log


def test_the_same_seed_gives_the_same_run_even_with_the_host_busy():
    quiet = _scenario(7)
    burners_stop = threading.Event()

    def burn() -> None:
        x = 0
        while not burners_stop.is_set():
            x += 1

    burners = [threading.Thread(target=burn, daemon=True) for _ in range(2)]
    for burner in burners:
        burner.start()
    try:
        busy = _scenario(7)
    finally:
        burners_stop.set()
    assert busy == quiet
    assert _scenario(8) != quiet  # the scenario does depend on its seed


def test_an_event_wakes_its_waiter_at_the_setters_time_and_a_timeout_ends_exactly():
    clock = VirtualClock()
    flag = clock.event()
    seen: dict[str, object] = {}

    def waiter() -> None:
        seen["first"] = (flag.wait(10.0), clock.now_s())
        flag.clear()
        seen["second"] = (flag.wait(0.25), clock.now_s())

    with clock.participate():
        thread = clock.start_thread(waiter, name="waiter")
        clock.sleep_s(1.5)
        flag.set()
        thread.join()
    assert seen["first"] == (True, 1.5)
    assert seen["second"] == (False, 1.75)


def test_join_with_a_timeout_returns_at_the_timeout_and_the_thread_keeps_running():
    clock = VirtualClock()
    with clock.participate():
        thread = clock.start_thread(lambda: clock.sleep_s(5.0), name="long")
        thread.join(1.0)
        assert clock.now_s() == 1.0 and thread.is_alive()
        thread.join()
        assert clock.now_s() == 5.0 and not thread.is_alive()


def test_a_thread_outside_the_clock_is_woken_but_not_waited_for():
    clock = VirtualClock()
    done = clock.event()
    with clock.participate():
        clock.start_thread(lambda: (clock.sleep_s(2.0), done.set()), name="worker")
    # This test's own thread is no participant any more: its wait is woken when the worker sets the event.
    assert done.wait(60.0)
    assert clock.now_s() == 2.0


def test_an_rlock_is_reentrant_and_a_plain_lock_refuses_a_second_acquire_without_blocking():
    clock = VirtualClock()
    rlock, lock = clock.rlock(), clock.lock()
    with rlock, rlock:
        assert rlock.locked()
    assert not rlock.locked()
    assert lock.acquire()
    assert not lock.acquire(blocking=False)
    lock.release()
    with pytest.raises(RuntimeError):
        lock.release()


def test_a_contended_lock_with_a_timeout_gives_up_at_its_timeout():
    clock = VirtualClock()
    lock = clock.lock()
    result: dict[str, object] = {}

    def holder() -> None:
        with lock:
            clock.sleep_s(3.0)

    def contender() -> None:
        clock.sleep_s(0.5)
        result["got"] = lock.acquire(timeout=1.0)
        result["at"] = clock.now_s()

    with clock.participate():
        threads = [clock.start_thread(holder, name="holder"), clock.start_thread(contender, name="contender")]
        for thread in threads:
            thread.join()
    assert result == {"got": False, "at": 1.5}


def test_stalled_report_names_the_participants_and_what_they_wait_on():
    clock = VirtualClock()
    gate = clock.event()
    with clock.participate("main"):
        thread = clock.start_thread(lambda: gate.wait(), name="blocked-worker")
        clock.sleep_s(0)
        report = clock.stalled_report()
        gate.set()
        thread.join()
    assert "blocked-worker: waiting on event" in report and "holder: main" in report


def test_real_and_manual_clocks_share_the_interface():
    real = RealTimeClock(50.0)
    event = real.event()
    started = time.perf_counter()
    assert event.wait(0.5) is False  # 0.5 clock s at 50× ≈ 10 ms of wall time
    assert time.perf_counter() - started < 0.4
    manual = ManualClock()
    assert manual.event().wait(0.25) is False and manual.now_s() == pytest.approx(0.25)
    assert manual.deadline(1.0).remaining_s() == pytest.approx(1.0)
    assert make_clock("virtual").is_virtual and not make_clock("real").is_virtual
    with pytest.raises(ValueError, match="clock"):
        make_clock("wall")
    with pytest.raises(ValueError, match="speed"):
        RealTimeClock(float("nan"))


def test_a_condition_wakes_its_waiter_when_notified_and_times_out_exactly():
    clock = VirtualClock()
    cond = clock.condition()
    box: dict[str, object] = {"value": 0}

    def waiter() -> None:
        with cond:
            box["got"] = cond.wait_for(lambda: box["value"] == 2, 10.0)
            box["at"] = clock.now_s()
            box["timed_out"] = cond.wait(0.5)
            box["end"] = clock.now_s()

    with clock.participate():
        thread = clock.start_thread(waiter, name="waiter")
        for value in (1, 2):
            clock.sleep_s(1.0)
            with cond:
                box["value"] = value
                cond.notify_all()
        thread.join()
    assert (box["got"], box["at"], box["timed_out"], box["end"]) == (True, 2.0, False, 2.5)


def test_a_barrier_releases_all_at_the_last_arrival_and_breaks_on_abort_or_timeout():
    from drivers.clock import ClockBarrier

    clock = VirtualClock()
    barrier = ClockBarrier(clock, 3)
    released: list[tuple[str, float]] = []

    def party(name: str, delay_s: float) -> None:
        clock.sleep_s(delay_s)
        barrier.wait(10.0)
        released.append((name, clock.now_s()))

    with clock.participate():
        threads = [clock.start_thread(party, name=n, args=(n, d)) for n, d in (("a", 0.1), ("b", 0.7), ("c", 0.3))]
        for thread in threads:
            thread.join()
        assert sorted(released) == [("a", 0.7), ("b", 0.7), ("c", 0.7)]
        lonely = ClockBarrier(clock, 2)
        with pytest.raises(threading.BrokenBarrierError):
            lonely.wait(0.5)
        assert clock.now_s() == pytest.approx(1.2)
        aborted = ClockBarrier(clock, 2)
        clock.start_thread(lambda: (clock.sleep_s(0.2), aborted.abort()), name="aborter")
        with pytest.raises(threading.BrokenBarrierError):
            aborted.wait(5.0)
        assert clock.now_s() == pytest.approx(1.4)


def test_set_at_wakes_a_waiter_exactly_then_and_a_past_time_sets_at_once():
    clock = VirtualClock()
    woke: list[tuple[float, bool]] = []
    with clock.participate("main"):
        event = clock.event()

        def waiter() -> None:
            was_set = event.wait(10.0)
            woke.append((clock.now_s(), was_set))

        thread = clock.start_thread(waiter, name="waiter")
        clock.sleep_s(0.5)
        event.set_at(2.25)  # from now on: the waiter sleeps on until 2.25 s, no earlier
        assert not event.is_set()
        clock.sleep_s(1.0)
        assert woke == [] and not event.is_set()
        thread.join()
        assert woke == [(2.25, True)] and event.is_set()
        event.clear()
        event.set_at(clock.now_s() - 1.0)  # a time already past: set now
        assert event.is_set() and clock.now_s() == 2.25
