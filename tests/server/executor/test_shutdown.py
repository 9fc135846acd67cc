"""Shutting the console down mid-job (SIGTERM, Ctrl-C: the executor's close, server/app.py): the job is aborted
and retracted as an operator's abort is, never left E-stopped under the cow; a last job that did not end
retracted is recorded for a confirmed recovery at the next start (server/crash_recovery.py). On the twins, on
a virtual clock; the real `mothership serve` with SIGTERM is in tests/server/test_crash_recovery.py."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from server.crash_recovery import CrashRecovery, entry_and_band
from server.executor import JobExecutor
from server.executor.executor import SHUTDOWN_REASON
from server.executor.restart_recovery import under_the_cow
from server.job_journal import interrupted_job, needing_recovery
from server.recording import Recorder
from server.storage.recording import open_database
from tests.server.executor.conftest import Recorder as Events, virtual_lab


def _under_the_cow_then(lab, executor, tips) -> str:
    job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped")
    assert executor.wait_for_state(job_id, "applying", 60.0) == "applying"
    lab.clock.sleep_s(0.3)  # the cups rising toward the teats
    entry, band = entry_and_band(lab, tips)
    assert under_the_cow(lab.robot.pose(), entry, band)
    return job_id


def test_a_job_running_at_shutdown_is_aborted_and_retracted_out_from_under_the_cow():
    with virtual_lab() as lab:
        tips = lab.world.true_tips_robot()
        events = Events()
        executor = JobExecutor(lab, on_event=events)
        job_id = _under_the_cow_then(lab, executor, tips)
        last = executor.close()
        assert last["job_id"] == job_id and last["state"] == "aborted" and last["reason"] == SHUTDOWN_REASON, last
        assert last["retracted"] is True
        assert not executor.latch.is_latched  # not an E-stop: the retract ran to its end
        entry, band = entry_and_band(lab, tips)
        assert not under_the_cow(lab.robot.pose(), entry, band)
        assert [e["reason"] for e in events.of("abort")] == [SHUTDOWN_REASON]
        assert not events.of("estop")
        events.check_cups_always_accounted()
        pose = np.asarray(lab.robot.pose())
        lab.clock.sleep_s(0.5)
        np.testing.assert_array_equal(lab.robot.pose(), pose)  # and nothing moves after


def test_a_job_left_unretracted_at_shutdown_needs_a_confirmed_recovery_at_the_next_start(tmp_path):
    db = open_database(tmp_path / "mothership.sqlite")
    services = SimpleNamespace(recorder=Recorder(db, mode="sim"), db=db)
    recovery = CrashRecovery(services)
    with virtual_lab() as lab:
        tips = lab.world.true_tips_robot()
        executor = JobExecutor(lab)
        job_id = _under_the_cow_then(lab, executor, tips)
        executor.estop("operator")  # E-stopped under the cow, then the console is stopped
        executor.wait(job_id, 10.0)
        last = executor.close()
        entry, band = entry_and_band(lab, tips)
        assert under_the_cow(lab.robot.pose(), entry, band)  # the E-stop left the arms where they were
    assert last["state"] == "aborted" and last["retracted"] is False, last
    assert recovery.record_at_shutdown(last) is True
    assert needing_recovery(db) == [job_id]  # the next start latches "recovery needed" (check_at_start)
    recorded = interrupted_job(db, job_id)
    assert recorded["state"] == "interrupted" and recorded["interrupted"]["at_shutdown"] is True
    assert recorded["interrupted"]["in_state"] == "applying" and recorded["teats_robot_mm"] == last["teats_robot_mm"]
    assert "without retracting" in recorded["reason"]
    # a job that ended done or retracted, a recovery run, or none at all: nothing to record
    fresh = CrashRecovery(SimpleNamespace(recorder=services.recorder, db=db))
    for job in (None, {**last, "job_id": "d", "state": "done"}, {**last, "job_id": "r", "retracted": True},
                {**last, "job_id": "x", "schedule": "recovery"}):
        assert fresh.record_at_shutdown(job) is False
    assert needing_recovery(db) == [job_id]
    db.close()
