"""A console killed with kill -9 mid-job loses nothing and moves nothing on restart (issue 18, "Crashes").

- the journal (a real SQLite file): a job with no end is found, rebuilt with its steps and cups, ended
  "interrupted", and needs a recovery until one succeeds — also after a second crash;
- the simulated lab's physical state (drivers/sim/physical_state.py) on a virtual clock: a lab killed
  under the cow is restored into a fresh lab as it was (devices, homes, cups), the executor comes up
  latched "recovery needed" (no job, no reset), and the confirmed retract goes out through the entry
  point to neutral with every cup where it was;
- a real `mothership serve` killed -9 at two moments of jobs (the robot moving to the cow with the
  cups on its pads; mid-application while the arms follow the tracked teats), started again on the
  same data dir: integrity ok, the job interrupted with its steps, nothing moving over 2 s of the
  console's clock, Apply and reset refused until the recovery, the recovery's retract outside the
  legs band, every cup where it was.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.planning.limits import MotionLimits
from core.planning.mothership import neutral_pose
from drivers.config_files import load_toml
from drivers.lab import build_lab
from drivers.sim.physical_state import STATE_FILE_NAME, SimStateKeeper, restore, snapshot
from drivers.virtual_clock import VirtualClock
from server.crash_recovery import entry_and_band
from server.executor import EstopLatchedError, JobExecutor, ResetRefusedError
from server.executor.restart_recovery import recovery_source, under_the_cow
from server.job_journal import (interrupted_job, mark_interrupted, mark_recovered, needing_recovery, reconstruct,
                                unfinished_jobs)
from server.recording import Recorder
from server.storage.recording import open_database
from tests.server.executor.conftest import virtual_lab


def _event(recorder: Recorder, kind: str, record_kind: str, job_id: str, **fields) -> None:
    recorder.record(record_kind, {"type": kind, "job_id": job_id, "t_s": fields.pop("t_s", 1.0), **fields},
                    job_id=job_id)


def test_the_journal_finds_a_job_with_no_end_and_keeps_it_needing_a_recovery(tmp_path):
    db = open_database(tmp_path / "mothership.sqlite")
    first = Recorder(db, mode="sim")
    cups = [{"cup": n, "state": "held", "teat": None} for n in (1, 2, 3, 4)]
    for job_id, finished in (("done1", True), ("cut1", False)):
        _event(first, "job_started", "job", job_id, schedule="overlapped", teats_known=True, t_s=0.5)
        _event(first, "state", "job", job_id, state="retrieving")
        _event(first, "step_started", "command", job_id, step="to_stand", phase="retrieving", t_s=0.6)
        _event(first, "step_done", "command", job_id, step="to_stand", phase="retrieving", started_s=0.6, ended_s=2.0)
        _event(first, "step_started", "command", job_id, step="rise", phase="retrieving", t_s=2.0)
        _event(first, "cups", "job", job_id, cups=cups)
        _event(first, "teats", "plan", job_id, tips_robot_mm=[[1000.0, 0.0, 700.0]] * 4, application_s=9.0)
        _event(first, "state", "job", job_id, state="approaching")
        if finished:
            _event(first, "job_finished", "outcome", job_id, result="done")
    assert unfinished_jobs(db) == ["cut1"]

    job = reconstruct(db, "cut1")
    assert job["state"] == "interrupted" and job["schedule"] == "overlapped" and job["created_s"] == 0.5
    assert [(s["name"], s["status"]) for s in job["steps"]] == [("to_stand", "done"), ("rise", "started")]
    assert job["cups"] == cups and job["teats_robot_mm"] == [[1000.0, 0.0, 700.0]] * 4
    assert [s["state"] for s in job["states"]] == ["retrieving", "approaching", "interrupted"]
    assert job["interrupted"]["in_state"] == "approaching" and job["interrupted"]["steps_running"] == ["rise"]
    assert "approaching" in job["reason"]

    # the next start ends it in the record; killed again before the recovery, it still needs one
    second = Recorder(db, mode="sim")
    mark_interrupted(second, job)
    assert unfinished_jobs(db) == [] and needing_recovery(db) == ["cut1"]
    assert interrupted_job(db, "cut1")["steps"] == job["steps"]
    mark_recovered(second, ["cut1"], {"ok": False, "reason": "E-stop"}, actor="op")
    assert needing_recovery(db) == ["cut1"]  # a failed recovery does not count
    mark_recovered(second, ["cut1"], {"ok": True}, actor="op")
    assert needing_recovery(db) == []
    db.close()


def test_a_state_file_that_cannot_be_read_is_reported_and_a_fresh_world_starts(tmp_path, caplog):
    (tmp_path / STATE_FILE_NAME).write_text('{"version": 1, "robot": ')  # cut short
    assert SimStateKeeper(None, tmp_path).restore() is None
    assert STATE_FILE_NAME in caplog.text and "fresh world" in caplog.text
    assert SimStateKeeper(None, tmp_path / "fresh").restore() is None  # no file: a fresh data dir, as before


def test_a_lab_killed_under_the_cow_restarts_where_it_was_and_retracts_only_when_confirmed():
    with virtual_lab() as lab:
        tips = lab.world.true_tips_robot()
        executor = JobExecutor(lab)
        job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped")
        assert executor.wait_for_state(job_id, "applying", 60.0) == "applying"
        lab.clock.sleep_s(0.3)  # the cups rising toward the teats
        kept = json.loads(json.dumps(snapshot(lab)))  # the state file's content, through JSON
        pose_at_kill = np.asarray(lab.robot.pose(), float)
        executor.close()
    assert kept["robot"]["outputs"]["vacuum_pad_1"] and kept["linear"]["homed"]
    assert all(s["homed"] and s["power"] == "OPERATION_ENABLED" for s in kept["servos"])

    clock = VirtualClock()
    fresh = build_lab(clock=clock, seed=0)
    with clock.participate("test"):
        restore(fresh, kept)
        fresh.connect()
        try:
            # the devices report where the killed lab left them, and kept their homes: no bring-up
            np.testing.assert_allclose(fresh.robot.pose()[:3, 3], np.asarray(kept["robot"]["T_robot_flange"])[:3, 3],
                                       atol=0.01)
            np.testing.assert_allclose(fresh.robot.pose()[:3, 3], pose_at_kill[:3, 3], atol=30.0)
            np.testing.assert_allclose(fresh.linear.positions_mm(), kept["linear"]["machine_mm"], atol=0.01)
            assert fresh.linear.status().state == "Idle"
            assert all(servo.is_homed() for servo in fresh.servos)
            cups_before = kept["cups"]["states"]
            assert [c.state.value for c in fresh.world.state().cups] == cups_before

            executor = JobExecutor(fresh)
            executor.latch.latch(recovery_source([job_id]))
            assert executor.state()["state"] == "recovery_needed"
            with pytest.raises(ResetRefusedError, match="recovery"):
                executor.reset()
            with pytest.raises(EstopLatchedError):
                executor.start_job(teats_robot_mm=tips)
            still = np.asarray(fresh.robot.pose(), float)
            clock.sleep_s(2.0)
            np.testing.assert_array_equal(fresh.robot.pose(), still)  # nothing moved while latched

            entry, band = entry_and_band(fresh, tips)
            at_stand = np.eye(4)
            at_stand[:3, 3] = load_toml("world.toml")["world"]["cup_stand"]["flange_xyz_mm"]
            assert not under_the_cow(at_stand, entry, band)  # the cup stand is beside her, not between her legs
            result = executor.recover_after_restart(job_id, entry_pose=entry, band=band)
            assert result["ok"], result
            assert result["under_cow"] is True and result["way_out"] == "through the entry point"
            limits = MotionLimits.from_mapping(fresh.motion_table)
            np.testing.assert_allclose(fresh.robot.pose()[:3, 3], neutral_pose(limits)[:3, 3], atol=1.0)
            assert not executor.latch.is_latched
            # every cup accounted for, where the kill left it (held cups stay on their pads, on teats stay on)
            assert [c["state"] for c in result["cups"]] == cups_before
            executor.close()
        finally:
            fresh.close()


@pytest.mark.slow
def test_mothership_serve_killed_mid_job_loses_nothing_and_moves_nothing(tmp_path):
    from server.bench.crash_cycle import CrashLab  # noqa: PLC0415

    with CrashLab(tmp_path) as lab:
        lab.start()
        for moment in ("to_cow", "tracking"):
            job_id = lab.start_job()
            at_kill = lab.wait_for(moment, job_id)
            found = lab.kill_and_restart(job_id, at_kill)
            summary = {k: v for k, v in found.items() if k != "recovery_cups"}
            assert found["integrity"] == "ok", summary
            assert found["job_state"] == "interrupted" and found["steps"] >= 1, summary
            assert found["recovery_needed"] and found["executor_state"] == "recovery_needed", summary
            assert not found["moved_before_recovery"] and found["still_window_s"] >= 2.0, summary
            assert found["apply_refused"] and found["reset_refused"], summary
            assert found["cups_kept"], summary
            assert found["recovery_ok"] and not found["still_needed_after"], summary
            assert not found["entered_legs_band"] and found["recovery_samples"] > 3, summary
            assert found["cups_unaccounted"] == 0, summary
            if moment == "to_cow":
                assert found["kill_cups"] == ["held"] * 4, summary  # the cups were on the pads
            else:
                assert found["under_cow"] is True, summary
        # the interrupted jobs stay in the record; the recoveries are audited
        jobs = lab.get("/jobs")["jobs"]
        assert sum(job["state"] == "interrupted" for job in jobs) >= 1
        audit = lab.call("GET", "/audit?limit=100", role="admin").json()["entries"]
        assert any(entry["action"] == "recovery" for entry in audit)


@pytest.mark.slow
def test_mothership_serve_stopped_mid_job_retracts_first_and_starts_again_without_a_recovery(tmp_path):
    """SIGTERM while the arms rise under the cow: the console aborts the job and retracts before it exits (not
    the E-stop that left them between her legs); the next start on the same data dir needs no recovery and
    brings the lab up, the effector outside the legs band."""
    import sqlite3
    from contextlib import closing

    from server.bench.crash_cycle import CrashLab, _device_sample, legs_band_excess_mm  # noqa: PLC0415
    from server.executor.executor import SHUTDOWN_REASON

    with CrashLab(tmp_path) as lab:
        lab.start()
        job_id = lab.start_job()
        at_stop = lab.wait_for("tracking", job_id)
        teats = at_stop["teats_robot_mm"]
        code, _ = lab.terminate()
        # uvicorn shuts down gracefully (the lifespan's end ran), then raises the captured signal again, so the
        # exit status says SIGTERM ended it, as a shell or systemd expects
        assert code in (0, -15), code
        db = lab.console.data_dir / "mothership.sqlite"
        with closing(sqlite3.connect(db)) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            rows = {kind: json.loads(data) for kind, data in conn.execute(
                "SELECT kind, data_json FROM session_records WHERE job_id = ? ORDER BY id", (job_id,))}
        assert rows["outcome"]["result"] == "aborted" and rows["outcome"]["reason"] == SHUTDOWN_REASON, rows["outcome"]
        assert "interrupted" not in rows and "estop" not in rows  # retracted: nothing to recover
        lab.start()  # waits for the bring-up to be done: no "recovery needed" latch held it back
        state = lab.get("/state")
        assert not (state.get("recovery") or {}).get("needed") and (state.get("executor") or {}).get("state") == "idle"
        excess = legs_band_excess_mm(teats, [_device_sample(state)])
        assert not excess or max(excess) <= 1e-6, excess  # not between her legs
