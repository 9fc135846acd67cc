"""The one E-stop latch: first source kept, cleared once, seen by the executor and its send gate alike."""

import threading

import pytest

from server.executor import EstopLatchedError
from server.executor.latch import EstopLatch


def test_the_first_source_is_kept_until_cleared():
    latch = EstopLatch()
    assert not latch.is_latched and latch.source is None and latch.at_wall_s is None
    assert latch.latch("api") is True
    assert latch.latch("estop input") is False  # a second press does not rename the stop
    assert latch.is_latched and latch.source == "api" and latch.at_wall_s is not None
    assert not latch.is_fault
    assert latch.clear() == "api"
    assert not latch.is_latched and latch.clear() is None
    assert latch.latch("fault: servo 2") and latch.is_fault


def test_a_waiter_wakes_on_the_latch():
    latch = EstopLatch()
    woke = []
    waiter = threading.Thread(target=lambda: woke.append(latch.wait(5.0)))
    waiter.start()
    latch.latch("api")
    waiter.join(5.0)
    assert woke == [True]
    latch.clear()
    assert latch.wait(0.01) is False


def test_many_threads_latching_at_once_agree_on_one_source():
    latch = EstopLatch()
    barrier = threading.Barrier(8)
    won: list[str] = []

    def press(name: str) -> None:
        barrier.wait()
        if latch.latch(name):
            won.append(name)

    threads = [threading.Thread(target=press, args=(f"source {i}",)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(won) == 1 and latch.source == won[0]


def test_the_executor_its_gate_and_a_shared_latch_are_one(rig):
    lab, executor, recorder = rig
    latch = executor.latch
    assert executor.gate.latch is latch
    latch.latch("someone else")  # e.g. the console's Services, which holds the same object
    state = executor.state()
    assert state["state"] == "estopped" and state["latched_by"] == "someone else"
    with pytest.raises(EstopLatchedError, match="someone else"):
        executor.start_job(schedule="overlapped")
    with pytest.raises(EstopLatchedError):
        with executor.gate.send():
            pass
    executor.estop("api")  # stops the devices; the latch keeps its first source
    assert executor.state()["latched_by"] == "someone else"
    executor.reset()
    assert not latch.is_latched and executor.state()["state"] == "idle"
    with executor.gate.send():
        pass
