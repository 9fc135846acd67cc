"""E-stop (API, input) mid-move: every device stopped, nothing moves after, latched until reset; device
fault and timeout mid-move: stop, retract if the devices come back, latch as a fault."""

import threading

import numpy as np
import pytest

from core.planning.mothership import neutral_pose
from server.executor import EstopLatchedError, JobBusyError, ResetRefusedError
from tests.server.executor.conftest import frozen, movel_count, wait_until

DEVICES = {"robot", "linear", "servo1", "servo2", "servo3", "servo4"}


def wait_until_moving(lab, timeout_s=5.0):
    wait_until(lab, lambda: lab.twins["robot"].physics.is_moving(lab.clock.now_s()), timeout_s, "the robot moving")


def test_api_estop_mid_move_stops_everything_and_latches_until_reset(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    wait_until_moving(lab)
    report = executor.estop("api")
    assert set(report["devices"]) >= DEVICES and not report["errors"], report
    assert report["latency_ms"] is not None and report["latency_ms"] >= 0
    sent = movel_count(lab)
    job = executor.wait(job_id, 10.0)
    assert job["state"] == "aborted" and job["reason"] == "E-stop (api)"
    assert job["retracted"] is False
    lab.clock.sleep_s(0.5)  # the stop ramps (≤ 0.2 s of clock time) have ended
    robot_mm, linear_mm, servo_rad = frozen(lab)
    assert robot_mm < 1e-6 and linear_mm < 1e-6 and servo_rad < 1e-9
    assert movel_count(lab) == sent  # nothing was commanded after the E-stop
    assert executor.state()["state"] == "estopped"
    with pytest.raises(EstopLatchedError):
        executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert {c["state"] for c in job["cups"]} == {"held"}
    recorder.check_cups_always_accounted()
    assert recorder.of("estop")[0]["source"] == "api"

    state = executor.reset()
    assert state["state"] == "idle" and state["latched_by"] is None
    # the devices take commands again
    lab.robot.move_linear(neutral_pose(executor.limits), speed=250.0, wait=True, timeout_s=5.0)
    lab.linear.move_to_mm([0.0, 0.0, 0.0, 0.0], feed_mm_min=3000.0, wait=True, timeout_s=5.0)
    lab.servos[0].move_to_angle_rad(0.0, wait=True, timeout_s=5.0)


def test_estop_input_trips_the_latch_and_reset_waits_for_its_release(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    lab.twins["robot"].physics.set_input("estop", True)
    job = executor.wait(job_id, 10.0)
    assert job["state"] == "aborted" and "estop input" in job["reason"]
    lab.clock.sleep_s(0.5)  # the stop ramps have ended
    assert max(frozen(lab)) < 1e-6
    with pytest.raises(ResetRefusedError, match="still active"):
        executor.reset()
    lab.twins["robot"].physics.set_input("estop", False)
    assert executor.reset()["state"] == "idle"
    assert lab.robot.refresh_status() == "IDLE"


def test_robot_fault_mid_move_stops_retracts_and_latches_as_a_fault(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    wait_until_moving(lab)
    lab.twins["robot"].inject_fault()
    job = executor.wait(job_id, 20.0)
    assert job["state"] == "fault" and "approach" in job["reason"] and "FAULT" in job["reason"], job["reason"]
    assert job["retracted"] is True  # the controller came back after RESET, so the effector came out
    np.testing.assert_allclose(lab.robot.pose()[:3, 3], neutral_pose(executor.limits)[:3, 3], atol=0.5)
    assert executor.state()["state"] == "fault"
    with pytest.raises(EstopLatchedError):
        executor.start_job(teats_robot_mm=lab.world.true_tips_robot())
    assert {c["state"] for c in job["cups"]} == {"held"}
    recorder.check_cups_always_accounted()
    assert executor.reset()["state"] == "idle"


def test_servo_drive_fault_mid_positioning_is_a_fault(rig):
    lab, executor, recorder = rig
    fired = threading.Event()

    def on_event(event):
        recorder(event)
        if event["type"] == "step_started" and event["step"] == "position_servos" and not fired.is_set():
            fired.set()
            lab.clock.start_thread(lambda: (lab.clock.sleep_s(0.1), lab.twins["servo_2"].drive_fault()),
                                   name="fault-servo2")

    executor.on_event = on_event
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot(), schedule="sequential")
    job = executor.wait(job_id, 30.0)
    assert fired.is_set()
    assert job["state"] == "fault" and "position_servos" in job["reason"], job["reason"]
    assert job["retracted"] is True  # fault reset + enable brought servo 2 back; the arms folded and came out
    np.testing.assert_allclose(lab.robot.pose()[:3, 3], neutral_pose(executor.limits)[:3, 3], atol=0.5)
    recorder.check_cups_always_accounted()
    assert executor.reset()["state"] == "idle"


def test_linear_axes_going_silent_mid_move_time_out_and_nothing_moves_after(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job(teats_robot_mm=lab.world.true_tips_robot(), schedule="overlapped")
    assert executor.wait_for_state(job_id, "approaching", 10.0) == "approaching"
    lab.twins["linear"].inject_fault("no_answer", count=None)
    job = executor.wait(job_id, 30.0)
    assert job["state"] == "fault" and "linear" in job["reason"] and "timeout" in job["reason"].lower(), job["reason"]
    assert job["retracted"] is False  # the linear axes do not answer: retracting could unfold into the legs
    assert executor.state()["state"] == "fault"
    lab.clock.sleep_s(0.5)  # the stop ramps have ended
    assert max(frozen(lab)) < 1e-6
    with pytest.raises(ResetRefusedError):
        executor.reset()  # still silent
    lab.twins["linear"].clear_faults()
    assert executor.reset()["state"] == "idle"
    recorder.check_cups_always_accounted()


def test_reset_while_running_without_a_latch_is_refused(rig):
    lab, executor, recorder = rig
    job_id = executor.start_job()
    assert executor.wait_for_state(job_id, "waiting_for_teats", 10.0) == "waiting_for_teats"
    with pytest.raises(JobBusyError):
        executor.reset()
    executor.estop("api")
    assert executor.wait(job_id, 10.0)["state"] == "aborted"
    assert executor.reset()["state"] == "idle"
