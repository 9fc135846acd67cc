"""Device-fault matrix, the linear axes (issue 18, docs/device_faults.md): each fault of the grblHAL
controller's line (drivers/sim/linear_twin.py) while the axes unfold the arms in the positioning.

Without an answering linear controller no retract is safe (folding the arms needs it, and leaving with
them unfolded could sweep the legs): the executor stops everything and latches a fault."""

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


def _mid_positioning(rig) -> str:
    twin = rig.lab.twins["linear"]
    job_id = start(rig)
    wait_in_use(rig, job_id, lambda: twin.state == "Run", "the linear axes moving in the positioning")
    return job_id


def test_linear_timeout_mid_move_is_a_fault_that_stops_everything_in_place(rig):
    twin = rig.lab.twins["linear"]
    job = inject_and_finish(rig, _mid_positioning(rig), lambda: twin.inject_fault("no_answer", count=None))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "linear", "timeout")
    assert_stopped_in_place(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)
    with pytest.raises(ResetRefusedError, match="linear"):
        rig.executor.reset()  # still silent: refused, naming the device


def test_linear_garbage_mid_move_is_a_fault_named_for_the_axes(rig):
    """Noise on every attempt of one status report (the driver's retries used up): a protocol error naming
    the controller; the line is fine after the burst, so the axes are brought back and the arms fold."""
    twin = rig.lab.twins["linear"]
    attempts = 1 + rig.lab.linear.retries
    job = inject_and_finish(rig, _mid_positioning(rig), lambda: twin.inject_fault("garbage", count=attempts))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "linear", "unreadable")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_linear_link_dropped_mid_move_is_a_fault_that_stops_everything_in_place(rig):
    twin = rig.lab.twins["linear"]
    job = inject_and_finish(rig, _mid_positioning(rig), lambda: twin.inject_fault("drop"))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "linear", "timeout")
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)
    # The controller never heard the feed hold: the axes finished their move unheard. Nothing else moved.
    assert_stopped_in_place(rig, job)


def test_linear_limit_switch_mid_move_is_alarm_1_then_a_retract(rig):
    twin = rig.lab.twins["linear"]
    job = inject_and_finish(rig, _mid_positioning(rig), lambda: twin.inject_fault("limit_hit", axis=1))
    assert job["state"] == "fault", job["reason"]
    assert_event_names(rig, ("fault",), "linear", "alarm 1", "hard limit")
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=True)


def test_linear_reconnected_after_a_drop_runs_the_next_job_to_done(rig):
    twin = rig.lab.twins["linear"]
    job = inject_and_finish(rig, _mid_positioning(rig), lambda: twin.inject_fault("drop"))
    assert job["state"] == "fault" and job["retracted"] is False, job["reason"]
    restore(rig)  # clear_faults: the cable back in
    run_to_done(rig)
