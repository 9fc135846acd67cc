"""The one E-stop latch: first source kept, cleared once, seen by the executor and its send gate alike."""

import threading
import time
from dataclasses import replace

import pytest

from core.tracking.platform import RotaryPlatform, StallPrediction
from server.executor import EstopLatch, EstopLatchedError, JobExecutor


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


def _stops(lab) -> int:
    return sum(1 for _, line in list(lab.twins["robot"].received) if line.startswith(b"STOP"))


def test_an_estop_goes_out_while_a_planner_holds_the_executor(realtime_rig):
    """start_job plans under the executor's lock; an E-stop meanwhile latches and writes its stops at
    once (the lock is taken only after the stops, to record the report). Real threads on a real-time
    clock: the property is about real concurrency."""
    lab, executor, _ = realtime_rig
    rotary = JobExecutor(lab, replace(executor.limits, rotary_follow_stall=True, rotary_conveyor_tracking=True))
    tips = lab.world.true_tips_robot()
    platform = RotaryPlatform.from_radius(100.0 / 8000.0, 8000.0, tips.mean(axis=0))
    prediction = StallPrediction(platform, tips, lab.clock.now_s())
    planning, release = threading.Event(), threading.Event()

    class SlowPrediction:  # the planner is stuck in its first call of the prediction
        def __init__(self) -> None:
            self.platform = platform

        def __call__(self, t_s: float):
            planning.set()
            release.wait(10.0)
            return prediction(t_s)

    outcome: dict = {}

    def start() -> None:
        try:
            outcome["job_id"] = rotary.start_job(teats_robot_mm=tips, predict_tips_at=SlowPrediction())
        except Exception as error:  # noqa: BLE001 - the plan itself does not matter here
            outcome["error"] = error

    starter = threading.Thread(target=start, daemon=True)
    stopper = threading.Thread(target=rotary.estop, args=("api",), daemon=True)
    try:
        starter.start()
        assert planning.wait(10.0), "the planner never asked the prediction"
        before = _stops(lab)
        stopper.start()
        deadline = time.monotonic() + 2.0
        while _stops(lab) == before and time.monotonic() < deadline:
            time.sleep(0.001)
        assert _stops(lab) > before, "the robot's STOP waited for the planner"
        assert rotary.latch.source == "api"
        assert starter.is_alive()  # the planner still holds the executor's lock
    finally:
        release.set()
        starter.join(10.0)
        stopper.join(10.0)
        if "job_id" in outcome:
            assert rotary.wait(outcome["job_id"], 20.0)["state"] == "aborted"
        rotary.close()
