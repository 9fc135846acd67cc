"""Device-fault matrix, the robot (issue 18, docs/device_faults.md): each fault of the AX controller's line
(drivers/sim/robot_twin.py) mid-approach, while the arm moves toward the cow.

The robot carries the effector: when its link is dead no retract is possible (the stops go to every other
device; the controller, unable to hear its STOP, finishes the move it has — the approach's own target,
inside the band), the executor latches a fault and nothing moves until the link is back and reset."""

from __future__ import annotations

import pytest

from server.executor import ResetRefusedError
from tests.server.executor.fault_matrix import (
    assert_console_answers,
    assert_cups_accounted,
    assert_event_names,
    assert_retracted_clear,
    assert_stopped_in_place,
    inject_and_finish,
    restore,
    restored,  # noqa: F401 - with rig: the module's lab, restored after every cell
    rig,  # noqa: F401
    run_to_done,
    start,
    wait_in_use,
)


def _robot_moving(rig):
    lab = rig.lab
    return lambda: lab.twins["robot"].physics.is_moving(lab.clock.now_s())


def _mid_approach(rig) -> str:
    job_id = start(rig)
    wait_in_use(rig, job_id, _robot_moving(rig), "the robot moving in the approach", phases=("approaching",))
    return job_id


def test_robot_timeout_mid_approach_is_a_fault_that_stops_everything_in_place(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_no_answer(None))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "robot", "no answer")
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_robot_garbage_burst_mid_approach_is_a_fault_then_a_retract(rig):
    """Line noise on every attempt of one request (the driver's retries used up) is a protocol error; the
    link is fine again after the burst, so the devices come back and the effector retracts."""
    twin = rig.lab.twins["robot"]
    attempts = 1 + rig.lab.robot.retries
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_garbage(attempts))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "robot", "garbled")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_robot_link_dropped_mid_approach_is_a_fault_that_stops_everything_in_place(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), twin.inject_drop)
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "robot", "no answer")
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_robot_axis_limit_mid_approach_is_a_fault_then_a_retract(rig):
    """An axis runs onto its soft limit mid-move (the controller's hard stop, EVT ERR LIMIT, latched
    FAULT): RESET brings it back, the effector retracts."""
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_fault("LIMIT"))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "robot", "LIMIT", "soft limit")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_robot_reconnected_after_a_drop_runs_the_next_job_to_done(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), twin.inject_drop)
    assert job["state"] == "fault" and job["retracted"] is False, job["reason"]
    with pytest.raises(ResetRefusedError, match="robot"):
        rig.executor.reset()  # still unplugged: refused, naming the device
    restore(rig)  # restore_link: the cable back in
    run_to_done(rig)
