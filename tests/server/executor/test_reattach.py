"""A cup no teat went into is tried again before its pad lets go (server/executor/reattach.py).

The teats given to the job are the true tips with teat 2's moved along the cameras' line of
sight, as a click's depth error would put it, beyond the 5 mm capture radius: the first rise
misses that cup. On a virtual clock: the outcome of each rise depends on the arms keeping up with the
sway, which is then the same on every host."""

from dataclasses import replace

import numpy as np
import pytest

from core.planning.limits import MotionLimits
from core.planning.mothership import neutral_pose
from core.planning.reattach import line_of_sight_xy, stereo_centre_robot_mm
from server.executor import JobExecutor, return_cups_to_stand
from server.executor.teat_watch import sim_teat_watch

from .conftest import Recorder, frozen, movel_count, virtual_lab, wait_until

COW = 5
TEAT = 1  # index of teat 2 (front left, furthest from the cameras)
# The injected error along the line of sight: beyond the 5 mm capture radius, and 3 mm from the
# first retry's aim (config/motion.toml reattach_offset_mm = 3), so one retry on the right side
# brings the cup well inside it.
ERROR_MM = 6.0


@pytest.fixture
def lab():
    with virtual_lab() as lab:
        yield lab


def _job(lab, error_along_mm: float, limits: MotionLimits | None = None):
    recorder = Recorder()
    executor = JobExecutor(lab, limits, on_event=recorder)
    try:
        world = lab.world
        world.new_cow(COW)
        return_cups_to_stand(lab)
        now = lab.clock.now_s()
        tips = world.true_tips_robot(now).copy()
        direction = line_of_sight_xy(tips, stereo_centre_robot_mm(lab.rig))[TEAT]
        tips[TEAT, :2] += error_along_mm * direction
        watch = sim_teat_watch(world, lab.clock, sigma_mm=0.5, latency_s=0.08, seed=COW)
        job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped", teat_watch=watch)
        job = executor.wait(job_id, 90.0)
    finally:
        executor.close()
    recorder.check_cups_always_accounted()
    return job, recorder


def lab_limits(lab) -> MotionLimits:
    return MotionLimits.from_mapping(lab.motion_table)


def _states(job):
    return [c["state"] for c in job["cups"]]


def test_a_cup_aimed_short_of_the_teat_goes_on_at_the_first_retry_beyond_it(lab):
    job, recorder = _job(lab, -ERROR_MM)  # the click 6 mm nearer the cameras than the tip
    assert job["state"] == "done", job["reason"]
    record = job["planned"]["reattach"]
    assert record["first_missed_cups"] == [2]
    assert len(record["attempts"]) == 1 and record["all_engaged"], record
    offset = np.asarray(record["attempts"][0]["aim_offsets_mm"])
    assert np.allclose(np.delete(offset, TEAT, axis=0), 0.0)           # only the missed cup re-aims
    assert np.isclose(np.linalg.norm(offset[TEAT]), lab_limits(lab).reattach_offset_mm, atol=2e-3)     # by the configured step (rounded to µm)
    assert _states(job) == ["attached"] * 4
    assert [e["attempt"] for e in recorder.of("reattach")] == [1]


def test_aimed_beyond_the_teat_the_second_retry_searches_the_near_side(lab):
    job, _ = _job(lab, +ERROR_MM)  # the first retry (3 mm further out) misses too
    assert job["state"] == "done", job["reason"]
    attempts = job["planned"]["reattach"]["attempts"]
    assert len(attempts) == 2, attempts
    first, second = (np.asarray(a["aim_offsets_mm"])[TEAT] for a in attempts)
    assert np.allclose(first, -second)                                  # +d, then −d along the line of sight
    assert attempts[0]["engaged_after"][TEAT] is False and attempts[1]["engaged_after"] == [True] * 4
    assert _states(job) == ["attached"] * 4


def test_without_retries_the_missed_cup_is_dropped_as_planned(lab):
    limits = replace(MotionLimits.from_mapping(lab.motion_table), reattach_attempts=0)
    job, recorder = _job(lab, +ERROR_MM, limits)
    assert job["state"] == "done", job["reason"]
    assert "reattach" not in job["planned"] and not recorder.of("reattach")
    # the mis-aimed cup is dropped; the others, aimed at the truth, go on (under heavy load one of them
    # may miss too — nothing retries it here — so they are not the point of this test)
    assert _states(job)[TEAT] == "dropped" and _states(job).count("attached") >= 2, _states(job)


def _start(lab, error_along_mm: float):
    recorder = Recorder()
    executor = JobExecutor(lab, on_event=recorder)
    world = lab.world
    world.new_cow(COW)
    return_cups_to_stand(lab)
    tips = world.true_tips_robot(lab.clock.now_s()).copy()
    tips[TEAT, :2] += error_along_mm * line_of_sight_xy(tips, stereo_centre_robot_mm(lab.rig))[TEAT]
    watch = sim_teat_watch(world, lab.clock, sigma_mm=0.5, latency_s=0.08, seed=COW)
    job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped", teat_watch=watch)
    return executor, recorder, job_id


def _wait_for_reattach(lab, recorder, timeout_s: float = 60.0) -> None:
    wait_until(lab, lambda: bool(recorder.of("reattach")), timeout_s, "a reattach event")


def test_an_estop_during_a_retry_stops_everything_and_latches(lab):
    executor, recorder, job_id = _start(lab, +ERROR_MM)
    try:
        _wait_for_reattach(lab, recorder)
        lab.clock.sleep_s(0.15)  # the robot is on its way down
        report = executor.estop("api")
        assert not report["errors"], report
        sent = movel_count(lab)
        job = executor.wait(job_id, 20.0)
        assert job["state"] == "aborted" and job["reason"] == "E-stop (api)", job["reason"]
        lab.clock.sleep_s(0.5)  # the stop ramps have ended
        assert max(frozen(lab)) < 1e-6
        assert movel_count(lab) == sent
        assert executor.state()["state"] == "estopped"
        assert {c["state"] for c in job["cups"]} <= {"held"}  # nothing released: every cup still on its pad
        recorder.check_cups_always_accounted()
        assert executor.reset()["state"] == "idle"
    finally:
        executor.close()


def test_the_cow_movement_input_during_a_retry_aborts_and_retracts(lab):
    executor, recorder, job_id = _start(lab, +ERROR_MM)
    try:
        _wait_for_reattach(lab, recorder)
        lab.twins["robot"].physics.set_input("cow_movement", True)
        job = executor.wait(job_id, 30.0)
        assert job["state"] == "aborted" and "cow" in job["reason"], job["reason"]
        assert job["retracted"] is True
        np.testing.assert_allclose(lab.robot.pose()[:3, 3], neutral_pose(executor.limits)[:3, 3], atol=0.5)
        assert [c["state"] for c in job["cups"]] == ["held"] * 4  # no release: the cups came out on their pads
        recorder.check_cups_always_accounted()
    finally:
        lab.twins["robot"].physics.set_input("cow_movement", False)
        executor.close()


def test_most_cups_missing_together_abort_the_job_instead_of_releasing(lab):
    """The whole udder 12 mm from where the job was told (no watch to follow her, so no retries): every
    cup misses at the top of the rise, and the job aborts and retracts with the cups on their pads."""
    recorder = Recorder()
    executor = JobExecutor(lab, on_event=recorder)
    try:
        lab.world.new_cow(COW)
        return_cups_to_stand(lab)
        tips = lab.world.true_tips_robot(lab.clock.now_s()) + [12.0, 0.0, 0.0]
        job = executor.wait(executor.start_job(teats_robot_mm=tips, schedule="overlapped"), 90.0)
    finally:
        executor.close()
    recorder.check_cups_always_accounted()
    assert job["state"] == "aborted", (job["state"], job["reason"])
    assert "missed together at the top of the rise" in job["reason"] and "cups 1, 2, 3, 4" in job["reason"], job["reason"]
    assert job["planned"]["top_engaged"] == [False] * 4
    assert "reattach" not in job["planned"] and not recorder.of("reattach")
    assert job["retracted"] is True
    assert job["outcome"]["cups_on"] == 0 and [m["cup"] for m in job["outcome"]["missed"]] == [1, 2, 3, 4]


def test_the_missed_together_limit_is_checked_at_the_boundary():
    table = {"application": {"abort_when_cups_missed": 5}}
    with pytest.raises(ValueError, match="application.abort_when_cups_missed"):
        MotionLimits.from_mapping(table)
