"""A real simulated lab on a virtual clock (drivers in-process to their twins, the same bytes), brought up, with an
executor. The test's own thread is a participant of the clock: its sleeps are clock sleeps, and a job runs
the same however busy the host is."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np
import pytest

from dataclasses import replace

from core.planning.limits import MotionLimits
from drivers.lab import build_lab
from drivers.clock import RealTimeClock
from drivers.virtual_clock import VirtualClock
from server.executor import JobExecutor, prepare_lab
from server.executor.cups import CUP_STATES

class Recorder:
    """Collects the executor's events (thread-safe) and checks the cups in every one of them."""

    def __init__(self) -> None:
        self.events: list[dict] = []
        self.lock = threading.Lock()

    def __call__(self, event: dict) -> None:
        with self.lock:
            self.events.append(event)

    def of(self, kind: str) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["type"] == kind]

    def check_cups_always_accounted(self) -> None:
        for event in self.of("cups") + self.of("job_finished"):
            cups = event["cups"]
            assert [c["cup"] for c in cups] == [1, 2, 3, 4]
            assert all(c["state"] in CUP_STATES for c in cups), cups


@contextmanager
def virtual_lab(seed: int = 0, *, limits: MotionLimits | None = None):
    """A connected, brought-up sim lab on a VirtualClock, with the calling thread a participant of it."""
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=seed)
    with clock.participate("test"):
        lab.connect()
        try:
            prepare_lab(lab, limits)
            yield lab
        finally:
            lab.close()


@pytest.fixture
def rig():
    with virtual_lab() as lab:
        recorder = Recorder()
        executor = JobExecutor(lab, on_event=recorder)
        yield lab, executor, recorder
        executor.close()


@pytest.fixture
def realtime_rig():
    """The same on a real-time clock, the drivers on ptys to their twins: for what only real concurrency shows
    (an E-stop racing a planner that holds the executor's lock). Timeouts there are wall seconds."""
    lab = build_lab(clock=RealTimeClock(1.0), seed=0)
    lab.connect()
    try:
        prepare_lab(lab)
        recorder = Recorder()
        executor = JobExecutor(lab, on_event=recorder)
        yield lab, executor, recorder
        executor.close()
    finally:
        lab.close()


def wait_until(lab, predicate, timeout_s: float, what: str) -> None:
    """Let clock time pass until `predicate()` (checked every ms of clock time); fail naming `what`."""
    assert lab.clock.wait_until(predicate, timeout_s), f"{what}: not within {timeout_s} s of clock time"


def frozen(lab, duration_s: float = 0.15) -> tuple[float, float, float]:
    """How far the robot (mm), the linear axes (mm) and the servos (rad) moved over `duration_s` of clock
    time (true physics)."""
    t0 = lab.clock.now_s()
    robot0 = lab.twins["robot"].physics.flange_pose(t0)[:3, 3]
    linear0 = lab.twins["linear"].physics.positions_mm(t0)
    servo0 = np.array([lab.twins[f"servo_{i}"].physics.angle_rad(t0) for i in range(1, 5)])
    lab.clock.sleep_s(duration_s)
    t1 = lab.clock.now_s()
    robot1 = lab.twins["robot"].physics.flange_pose(t1)[:3, 3]
    linear1 = lab.twins["linear"].physics.positions_mm(t1)
    servo1 = np.array([lab.twins[f"servo_{i}"].physics.angle_rad(t1) for i in range(1, 5)])
    return (float(np.linalg.norm(robot1 - robot0)), float(np.max(np.abs(linear1 - linear0))),
            float(np.max(np.abs(servo1 - servo0))))


def movel_count(lab) -> int:
    return sum(1 for _, line in list(lab.twins["robot"].received) if line.startswith(b"MOVEL"))


@contextmanager
def rotary_lab():
    """A connected sim lab (virtual clock, the caller a participant) and its motion limits for a rotary job:
    following the stall with the controller tracking the platform."""
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=0)
    limits = replace(MotionLimits.from_mapping(lab.motion_table), rotary_follow_stall=True,
                     rotary_conveyor_tracking=True)
    with clock.participate("test"):
        lab.connect()
        try:
            prepare_lab(lab, limits)
            yield lab, limits
        finally:
            lab.close()
