"""Device-fault matrix, the four revolute servos (issue 18, docs/device_faults.md): each fault of an EPOS
on its RS-232 line (drivers/sim/epos_twin.py) while that servo turns its arm in the positioning, for
each of the four.

A drive that does not answer cannot be told to stop or to fold: the executor stops the others, latches
a fault and retracts nothing (the drive finishes the move it has: its planned target, inside the band).
A drive that answers again (a noise burst past its retries, a limit switch's fault reset) is brought
back and the arms fold and come out."""

from __future__ import annotations

import pytest

from drivers.sim.epos_twin import EposFault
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

SERVOS = (1, 2, 3, 4)


def _mid_move(rig, n: int) -> str:
    lab = rig.lab
    physics = lab.twins[f"servo_{n}"].physics
    job_id = start(rig)
    wait_in_use(rig, job_id, lambda: physics.is_moving(lab.clock.now_s()), f"servo {n} turning in the positioning")
    return job_id


@pytest.mark.parametrize("n", SERVOS)
def test_servo_timeout_mid_move_is_a_fault_that_stops_everything_in_place(rig, n):
    twin = rig.lab.twins[f"servo_{n}"]
    job = inject_and_finish(rig, _mid_move(rig, n), lambda: twin.inject(EposFault.NO_ANSWER, 10**4))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), f"servo{n}", "no answer")
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


@pytest.mark.parametrize("n", SERVOS)
def test_servo_bad_crc_on_every_attempt_is_a_fault_then_a_retract(rig, n):
    """Every attempt of one exchange answered with a corrupted CRC (the driver's retries used up): a
    protocol error; the line is fine after the burst, so the drive is brought back and the arms fold."""
    twin = rig.lab.twins[f"servo_{n}"]
    attempts = 1 + rig.lab.servos[n - 1].retries
    job = inject_and_finish(rig, _mid_move(rig, n), lambda: twin.inject(EposFault.BAD_CRC, attempts))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), f"servo{n}", "attempts failed")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


@pytest.mark.parametrize("n", SERVOS)
def test_servo_link_dropped_mid_move_is_a_fault_that_stops_everything_in_place(rig, n):
    twin = rig.lab.twins[f"servo_{n}"]
    job = inject_and_finish(rig, _mid_move(rig, n), lambda: twin.inject(EposFault.DROP_CONNECTION))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), f"servo{n}")
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


@pytest.mark.parametrize("n", SERVOS)
def test_servo_limit_switch_mid_move_is_a_drive_fault_then_a_retract(rig, n):
    twin = rig.lab.twins[f"servo_{n}"]
    job = inject_and_finish(rig, _mid_move(rig, n), lambda: twin.hit_limit_switch(positive=True))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), f"servo{n}", "0xFF07", "limit switch")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


@pytest.mark.parametrize("n", SERVOS)
def test_servo_reconnected_after_a_drop_runs_the_next_job_to_done(rig, n):
    twin = rig.lab.twins[f"servo_{n}"]
    job = inject_and_finish(rig, _mid_move(rig, n), lambda: twin.inject(EposFault.DROP_CONNECTION))
    assert job["state"] == "fault" and job["retracted"] is False, job["reason"]
    restore(rig)  # restore_link: the cable back in
    run_to_done(rig)
