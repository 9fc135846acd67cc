"""Device-fault matrix, the digital I/O (issue 18, docs/device_faults.md): the vacuum pads and the E-stop /
cow-movement inputs on the robot controller's I/O board (drivers/sim/robot_twin.py `inject_io_fault`).

The executor reads the inputs every 20 ms of a job (the safety monitor's GETIO) and switches the pads
with SETIO, so the I/O is in use all along: its faults are injected mid-approach — and the cable pulled
as the pads are switched on at the stand. Inputs that cannot be read end the job as a fault; the
effector still retracts (the E-stop is wired to the controller itself, which stops the arm on its own),
and a reset is refused until the inputs can be read again."""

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


def _mid_approach(rig) -> str:
    lab = rig.lab
    job_id = start(rig)
    wait_in_use(rig, job_id, lambda: lab.twins["robot"].physics.is_moving(lab.clock.now_s()),
                "the robot moving in the approach (the inputs read every 20 ms)", phases=("approaching",))
    return job_id


def test_io_timeout_mid_approach_is_a_fault_the_effector_still_retracts(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_io_fault("no_answer", None))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "cannot read the inputs", "robot", "no answer to GETIO")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)
    with pytest.raises(ResetRefusedError, match="cannot read the inputs"):
        rig.executor.reset()  # the board still silent: no job may start blind to the E-stop input


def test_io_garbled_answers_mid_approach_are_a_fault_then_a_retract(rig):
    twin = rig.lab.twins["robot"]
    attempts = 1 + rig.lab.robot.retries
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_io_fault("garbage", attempts))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "cannot read the inputs", "garbled answer to GETIO")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_io_cable_pulled_as_the_pads_switch_at_the_stand_is_a_fault_in_place(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, start(rig), lambda: twin.inject_drop(at_request="SETIO"))
    assert job["state"] == "fault", job["reason"]
    # the safety monitor's GETIO (every 20 ms) finds the dead board before the pads' SETIO has used up its
    # retries: either names the robot controller's I/O and the silence
    assert_event_names(rig, ("fault",), "robot", "no answer to")
    assert any(e.get("step") == "pads_on" for e in rig.events("step_started"))
    assert not any(e.get("step") == "pads_on" for e in rig.events("step_done"))  # it never ended
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert {c["state"] for c in job["cups"]} == {"on_stand"}, job["cups"]  # no pad ever switched on
    assert_console_answers(rig, latched=True)


def test_io_board_alarm_mid_approach_faults_the_controller_then_a_retract(rig):
    """The board's field supply trips: the controller faults (code IO, a hard stop) and refuses I/O until
    RESET, which the executor's recovery sends; then the effector retracts."""
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, _mid_approach(rig), lambda: twin.inject_io_fault("alarm"))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "robot", "I/O board alarm")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_io_reconnected_after_the_cable_pulled_runs_the_next_job_to_done(rig):
    twin = rig.lab.twins["robot"]
    job = inject_and_finish(rig, start(rig), lambda: twin.inject_drop(at_request="SETIO"))
    assert job["state"] == "fault" and job["retracted"] is False, job["reason"]
    restore(rig)  # restore_link: the cable back in
    run_to_done(rig)
