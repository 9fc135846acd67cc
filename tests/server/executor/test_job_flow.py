"""A full job against the twins: the state machine, cups accounted, placement errors, one job at a time."""

import numpy as np
import pytest

from core.effector import folded_joints
from core.planning.mothership import park_pose
from server.executor import JobBusyError, JobNotFoundError, JobStateError
from tests.server.executor.conftest import Recorder

OVERLAPPED_STATES = ["retrieving", "approaching", "positioning", "applying", "releasing", "retracting", "done"]
SEQUENTIAL_STATES = ["waiting_for_teats", "retrieving", "approaching", "positioning", "applying", "releasing",
                     "retracting", "done"]


def check_cups_match_ground_truth(job):
    """Every cup is accounted for, and a cup is on a teat exactly when it was placed within the capture radius."""
    cups = {c["cup"]: c for c in job["cups"]}
    assert set(cups) == {1, 2, 3, 4}
    assert {c["state"] for c in cups.values()} <= {"attached", "dropped"}
    errors = {e["cup"]: e["horizontal_mm"] for e in job["placement_error_mm"]}
    for n in (1, 2, 3, 4):
        if errors[n] < 4.5:
            assert cups[n]["state"] == "attached" and cups[n]["teat"] == n, (n, errors[n], cups[n])
        elif errors[n] > 5.5:
            assert cups[n]["state"] == "dropped", (n, errors[n], cups[n])


def test_full_overlapped_job_runs_the_state_machine_and_puts_the_cups_on(rig):
    lab, executor, recorder = rig
    drawn = []
    executor.on_plan = lambda plan, kind: drawn.append((kind, len(plan.steps)))
    tips = lab.world.true_tips_robot()
    job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped")
    with pytest.raises(JobBusyError):
        executor.start_job(teats_robot_mm=tips)
    job = executor.wait(job_id, 30.0)
    assert job["state"] == "done", job["reason"]
    assert [s["state"] for s in job["states"]] == OVERLAPPED_STATES
    assert [e["state"] for e in recorder.of("state")] == OVERLAPPED_STATES

    check_cups_match_ground_truth(job)
    attached = sum(c["state"] == "attached" for c in job["cups"])
    # With the actuator correction (config/calibration/actuators.toml) Table 5.2's -3.4° on axis 3 is
    # compensated: all four cups go on the still rig.
    assert attached == 4, job["cups"]
    assert all(e["horizontal_mm"] < 5.0 for e in job["placement_error_mm"])
    # the 3D view is told each plan as it starts (retrieval, application, then the move to the park pose)
    assert [kind for kind, _ in drawn] == ["retrieval", "application", "park"] and all(n > 0 for _, n in drawn)
    recorder.check_cups_always_accounted()

    # cycle time is measured and no shorter than the plan (devices cannot beat their profiles)
    assert job["cups_on_time_s"] >= job["planned"]["application_to_release_s"] - 0.05
    # parked below the stand (every cup left its pad) with the arms folded
    assert job["planned"]["park"] == "parked"
    np.testing.assert_allclose(lab.robot.pose()[:3, 3], park_pose(executor.limits)[:3, 3], atol=0.5)
    state = executor.device_state()
    x_home, th_home = folded_joints(lab.effector)
    np.testing.assert_allclose(state.x_L_mm, x_home, atol=0.05)
    np.testing.assert_allclose(state.theta_rad, th_home, atol=0.01)
    assert executor.state()["state"] == "idle"
    steps = {s["name"] for s in job["steps"]}
    assert {"to_stand", "pads_on", "approach", "rise", "release", "retract_out", "to_park"} <= steps

    # the next job starts from the park pose: no move to the stand, the rise into contact comes first
    from server.executor import return_cups_to_stand  # noqa: PLC0415

    return_cups_to_stand(lab)
    job_id = executor.start_job(teats_robot_mm=tips, schedule="overlapped")
    job = executor.wait(job_id, 30.0)
    assert job["state"] == "done", job["reason"]
    names = [s["name"] for s in job["steps"]]
    assert "to_stand" not in names and names[0] == "stand_contact", names
    assert sum(c["state"] == "attached" for c in job["cups"]) == 4, job["cups"]


def test_sequential_job_waits_for_teats_before_retrieving(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(schedule="sequential")
    assert executor.wait_for_state(job_id, "waiting_for_teats", 5.0) == "waiting_for_teats"
    with pytest.raises(JobNotFoundError):
        executor.provide_teats(job_id + "x", lab.world.true_tips_robot())
    summary = executor.provide_teats(job_id, lab.world.true_tips_robot())
    assert summary["application_s"] > 0
    job = executor.wait(job_id, 30.0)
    assert job["state"] == "done", job["reason"]
    assert [s["state"] for s in job["states"]] == SEQUENTIAL_STATES
    check_cups_match_ground_truth(job)
    recorder.check_cups_always_accounted()
    assert len(executor.jobs()) == 1 and executor.job(job_id)["job_id"] == job_id
    with pytest.raises(JobStateError):
        executor.provide_teats(job_id, lab.world.true_tips_robot())  # the job is over
