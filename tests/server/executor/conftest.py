"""A real simulated lab (drivers on ptys to their twins) on a 20× clock, brought up, with an executor."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from dataclasses import replace

from core.planning.limits import MotionLimits
from drivers.lab import build_lab
from drivers.sim.clock import RealTimeClock
from server.executor import JobExecutor, prepare_lab
from server.executor.cups import CUP_STATES

SPEED = 20.0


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


@pytest.fixture
def rig():
    lab = build_lab(clock=RealTimeClock(SPEED), seed=0)
    lab.connect()
    try:
        prepare_lab(lab)
        recorder = Recorder()
        executor = JobExecutor(lab, on_event=recorder)
        yield lab, executor, recorder
        executor.close()
    finally:
        lab.close()


def frozen(lab, wall_s: float = 0.15) -> tuple[float, float, float]:
    """How far the robot (mm), the linear axes (mm) and the servos (rad) moved over `wall_s` (true physics)."""
    t0 = lab.clock.now_s()
    robot0 = lab.twins["robot"].physics.flange_pose(t0)[:3, 3]
    linear0 = lab.twins["linear"].physics.positions_mm(t0)
    servo0 = np.array([lab.twins[f"servo_{i}"].physics.angle_rad(t0) for i in range(1, 5)])
    time.sleep(wall_s)
    t1 = lab.clock.now_s()
    robot1 = lab.twins["robot"].physics.flange_pose(t1)[:3, 3]
    linear1 = lab.twins["linear"].physics.positions_mm(t1)
    servo1 = np.array([lab.twins[f"servo_{i}"].physics.angle_rad(t1) for i in range(1, 5)])
    return (float(np.linalg.norm(robot1 - robot0)), float(np.max(np.abs(linear1 - linear0))),
            float(np.max(np.abs(servo1 - servo0))))


def movel_count(lab) -> int:
    return sum(1 for _, line in list(lab.twins["robot"].received) if line.startswith(b"MOVEL"))


def rotary_lab(clock_speed: float):
    """A connected sim lab and its motion limits for a rotary job: following the stall with the
    controller tracking the platform (TRACK ON, the only way the executor runs one). Close the lab."""
    lab = build_lab(clock=RealTimeClock(clock_speed), seed=0)
    lab.connect()
    limits = replace(MotionLimits.from_mapping(lab.motion_table), rotary_follow_stall=True,
                     rotary_conveyor_tracking=True)
    prepare_lab(lab, limits)
    return lab, limits
