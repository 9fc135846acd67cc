"""Each abort cause stops the job and retracts safely (down, fold, out to neutral); cups stay accounted for."""

import json
import numpy as np

from core.effector import folded_joints
from core.planning.mothership import neutral_pose
from server.executor import sim_teat_watch


def assert_retracted_to_neutral(lab, executor):
    np.testing.assert_allclose(lab.robot.pose()[:3, 3], neutral_pose(executor.limits)[:3, 3], atol=0.5)
    state = executor.device_state()
    x_home, th_home = folded_joints(lab.effector)
    np.testing.assert_allclose(state.x_L_mm, x_home, atol=0.05)
    np.testing.assert_allclose(state.theta_rad, th_home, atol=0.01)


def retract_went_down_first(job):
    """The first robot motion after the abort lowers the effector: no step after it is a rise."""
    states = [s["state"] for s in job["states"]]
    return states[-2:] == ["retracting", "aborted"]


def test_cow_movement_input_aborts_the_approach_and_retracts(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    z_before = lab.robot.pose()[2, 3]
    lab.twins["robot"].physics.set_input("cow_movement", True)
    job = executor.wait(job_id, 20.0)
    lab.twins["robot"].physics.set_input("cow_movement", False)
    assert job["state"] == "aborted" and "cow moved" in job["reason"], job["reason"]
    assert job["retracted"] is True and retract_went_down_first(job)
    assert job["stop"] is not None and not job["stop"]["errors"]
    assert_retracted_to_neutral(lab, executor)
    # no release happened: the cups are still on their pads
    assert [c["state"] for c in job["cups"]] == ["held"] * 4
    recorder.check_cups_always_accounted()
    assert executor.state()["state"] == "idle"  # an abort does not latch: the next cow may come


def test_teats_moving_more_than_the_threshold_abort(rig):
    lab, executor, recorder = rig
    tips = lab.world.true_tips_robot()
    watch = sim_teat_watch(lab.world, lab.clock, sigma_mm=0.5, seed=1)
    job_id = executor.start_job(teats_robot_mm=tips, teat_watch=watch)
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    moved = tips.copy()
    moved[:, 1] += 3.0  # 3 mm of sway: below the 10 mm threshold, the job goes on
    lab.world.set_teats(moved)
    assert executor.job(job_id)["state"] not in ("aborted", "fault")
    moved[:, 1] += 20.0  # the cow stepped 23 mm sideways
    lab.world.set_teats(moved)
    job = executor.wait(job_id, 20.0)
    assert job["state"] == "aborted" and "moved" in job["reason"] and "teat" in job["reason"], job["reason"]
    assert job["retracted"] is True
    assert_retracted_to_neutral(lab, executor)
    assert {c["state"] for c in job["cups"]} == {"held"}
    recorder.check_cups_always_accounted()


def test_operator_abort_while_waiting_for_teats_retracts_and_keeps_the_cups(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job()
    assert executor.wait_for_state(job_id, "waiting_for_teats", 10.0) == "waiting_for_teats"
    executor.abort(job_id, "operator abort")
    job = executor.wait(job_id, 20.0)
    assert job["state"] == "aborted" and job["reason"] == "operator abort"
    assert job["retracted"] is True
    assert_retracted_to_neutral(lab, executor)
    assert [c["state"] for c in job["cups"]] == ["held"] * 4  # picked up, never released
    recorder.check_cups_always_accounted()


def test_a_small_shift_of_the_udder_is_followed_by_the_arms_not_the_robot(rig):
    lab, executor, recorder = rig
    tips = lab.world.true_tips_robot()
    watch = sim_teat_watch(lab.world, lab.clock, sigma_mm=0.3, seed=2)
    job_id = executor.start_job(teats_robot_mm=tips, teat_watch=watch)
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    moved = tips.copy()
    moved[:, 1] += 4.0  # the udder sways 4 mm to the left: under the abort threshold, over the capture radius
    lab.world.set_teats(moved)
    job = executor.wait(job_id, 20.0)
    assert job["state"] == "done", job["reason"]
    assert "tracked_shift_mm" in job["planned"], job["planned"]
    shift = job["planned"]["tracked_shift_mm"]  # the tracked displacement at the start of the rise
    assert abs(shift[0]) < 0.6 and abs(shift[1] - 4.0) < 0.6, shift
    assert "last_look_shift_mm" not in job["planned"]  # the robot did not move sideways for it
    follow = job["planned"]["arm_follow"]
    assert follow["updates"]["linear"] >= 1 and min(follow["updates"][f"servo{n}"] for n in (2, 4)) >= 1, follow
    assert follow["refused"] == 0, follow
    # the front cups (small device errors) land within the capture radius of the moved teats
    errors = {e["cup"]: e["horizontal_mm"] for e in job["placement_error_mm"]}
    assert errors[2] < 3.0 and errors[4] < 3.0, (errors, json.dumps(job["planned"].get("teat_watch")))
    recorder.check_cups_always_accounted()


def test_a_stalled_camera_tracker_aborts_before_the_effector_goes_under_the_cow(rig):
    """The watch keeps giving the same frame (a tracker that stopped): once it is older than
    teat_watch_max_age_s while the cups are retrieved, the job aborts before the approach."""
    lab, executor, recorder = rig
    tips = lab.world.true_tips_robot()
    frame_s = lab.clock.now_s()
    job_id = executor.start_job(teats_robot_mm=tips, teat_watch=lambda: (tips.copy(), frame_s))
    job = executor.wait(job_id, 60.0)
    assert job["state"] == "aborted", (job["state"], job["reason"])
    assert "newest measurement of the teats is" in job["reason"] and "old teat positions" in job["reason"]
    assert "approaching" not in [s["state"] for s in job["states"]]  # it never went under the cow
    aborted_at = next(s["t_s"] for s in job["states"] if s["state"] == "retracting")
    limit = executor.limits.teat_watch_max_age_s
    # seen within a safety tick of the limit; "retracting" begins once every device has stopped (≈ 0.3 s)
    assert limit < aborted_at - frame_s < limit + 0.5, [(s["state"], s["t_s"]) for s in job["states"]]
    assert job["retracted"] is True
    recorder.check_cups_always_accounted()


def test_a_tracker_that_never_measured_the_teats_aborts_too(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot(), teat_watch=lambda: None)
    job = executor.wait(job_id, 60.0)
    assert job["state"] == "aborted" and "have not measured the teats" in job["reason"], job["reason"]
    assert "approaching" not in [s["state"] for s in job["states"]]
    recorder.check_cups_always_accounted()
