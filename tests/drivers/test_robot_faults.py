"""Each fault the robot twin injects: the driver retries within bounds, times out instead of
hanging, raises a domain error naming the device, and keeps a true idea of the arm's state."""

import time

import numpy as np
import pytest

from core.frames import transform_from_xyz_rpy
from drivers.errors import DeviceError, DeviceNotConnectedError, DeviceProtocolError, DeviceTimeoutError
from drivers.robot import RobotFaultError, RobotMoveError, RobotWorkspaceError
from drivers.sim.robot_physics import DEFAULT_T_ROBOT_FLANGE_HOME
from tests.drivers.robot_rig import robot_rig
from tests.waiting import wait_for

HOME = DEFAULT_T_ROBOT_FLANGE_HOME


def offset(dx=0.0, dy=0.0, dz=0.0):
    return transform_from_xyz_rpy(HOME[:3, 3] + [dx, dy, dz], [0.0, 0.0, 0.0])


def movel_lines(rig):
    return [line for _, line in rig.twin.received if line.startswith(b"MOVEL")]


def test_one_lost_answer_is_retried():
    with robot_rig(retries=1) as rig:
        rig.twin.inject_no_answer(1)
        rig.driver.ping()
        assert rig.received_verbs()[-2:] == ["PING", "PING"]


def test_no_answer_times_out_within_bounds_and_names_the_device():
    with robot_rig(timeout_s=0.1, retries=1) as rig:
        rig.twin.inject_no_answer(2)
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match=r"^robot: no answer to GETPOSE after 2 attempts.*cable"):
            rig.driver.pose()
        assert time.monotonic() - started < 2 * 0.1 + 1.0  # 2 attempts × 0.1 s, plus slack: bounded, not hung
        rig.driver.ping()  # the link is usable again


def test_a_failed_hello_leaves_no_open_port_and_close_closes_it_unconnected():
    with robot_rig(connect=False, timeout_s=0.1, retries=1) as rig:
        port = rig.driver.port
        assert port.is_open  # opened by serial_for_url, as RobotLineConfig.build does
        rig.driver.close()  # never connected: the doctor's way to release it
        assert not port.is_open
        rig.twin.inject_no_answer(2)  # STATUS and its one retry
        with pytest.raises(DeviceTimeoutError, match=r"^robot: no answer to STATUS after 2 attempts"):
            rig.driver.connect()
        assert not rig.driver.is_connected and not port.is_open
        rig.driver.connect()  # the controller answers again: the port opens again
        assert port.is_open and rig.driver.refresh_status() == "IDLE"
        rig.driver.close()
        assert not rig.driver.is_connected and not port.is_open


def test_garbage_once_is_retried_and_garbage_always_is_a_protocol_error():
    with robot_rig(retries=1) as rig:
        rig.twin.inject_garbage(1)
        np.testing.assert_allclose(rig.driver.pose(), HOME, atol=1e-3)
        rig.twin.inject_garbage(2)
        with pytest.raises(DeviceProtocolError, match=r"^robot: garbled answer to GETIO.*baud rate"):
            rig.driver.io_state()
        assert rig.driver.inputs() == {"cow_movement": False, "estop": False}


def test_a_movel_whose_ok_was_garbled_is_retried_without_moving_twice():
    with robot_rig(retries=1) as rig:
        rig.twin.inject_garbage(1)
        move_id = rig.driver.move_linear(offset(dx=60.0), speed="fast")
        rig.driver.wait_done(move_id, timeout_s=3.0)
        lines = movel_lines(rig)
        assert len(lines) == 2 and lines[0] == lines[1]  # the same id twice; the controller moved once
        np.testing.assert_allclose(rig.driver.pose(), offset(dx=60.0), atol=1e-3)


def test_a_movel_lost_on_the_way_is_resent_and_executed_once():
    with robot_rig(retries=1) as rig:
        rig.twin.inject_no_answer(1)
        move_id = rig.driver.move_linear(offset(dy=40.0), speed="fast")
        rig.driver.wait_done(move_id, timeout_s=3.0)
        assert len(movel_lines(rig)) == 2
        np.testing.assert_allclose(rig.driver.pose(), offset(dy=40.0), atol=1e-3)


def test_a_movel_never_answered_asks_status_and_raises_if_the_link_is_dead():
    with robot_rig(timeout_s=0.1, retries=0) as rig:
        rig.twin.inject_drop()
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="may be moving") as caught:
            rig.driver.move_linear(offset(dx=30.0))
        assert caught.value.device == "robot"
        assert time.monotonic() - started < 2 * 0.1 + 1.0  # MOVEL then STATUS, 0.1 s each, plus slack
        assert rig.driver.is_moving  # unknown is treated as possibly moving
        rig.twin.restore_link()
        assert rig.driver.refresh_status() == "IDLE"  # never reached the controller
        assert not rig.driver.is_moving


def test_a_dropped_line_mid_move_times_out_wait_done_instead_of_hanging():
    with robot_rig(timeout_s=0.1, retries=1, heartbeat_s=0.1) as rig:
        move_id = rig.driver.move_linear(offset(dx=1000.0), speed="slow")
        wait_for(lambda: rig.physics.is_moving(rig.now_s()), 10.0, "the arm moving")
        rig.twin.inject_drop()
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="stopped answering while move .* may still be moving"):
            rig.driver.wait_done(move_id, timeout_s=10.0)
        assert time.monotonic() - started < 0.4 + 1.0  # nominally ~0.3–0.4 s, plus slack; far below the 10 s
        assert rig.driver.is_moving  # the driver does not pretend to know it stopped
        # The arm finished its move while nobody could hear; the line comes back; STATUS settles it.
        wait_for(lambda: not rig.physics.is_moving(rig.now_s()), 30.0, "the arm to finish its move unheard")
        # ...and the controller's program to notice it (its next poll; on a busy host that can lag the physics)
        wait_for(lambda: not rig.twin.move_in_progress(), 10.0, "the controller to count the move as ended")
        rig.twin.restore_link()
        assert rig.driver.refresh_status() == "IDLE"
        assert not rig.driver.is_moving
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=1.0)
        assert caught.value.code == "UNKNOWN"


def test_a_closed_socket_mid_move_is_a_lost_connection():
    with robot_rig(listen="socket://127.0.0.1:0", timeout_s=0.2) as rig:
        move_id = rig.driver.move_linear(offset(dx=1000.0), speed="slow")
        rig.endpoint.drop_requested.set()
        started = time.monotonic()
        with pytest.raises(DeviceNotConnectedError, match="connection lost"):
            rig.driver.wait_done(move_id, timeout_s=10.0)
        assert time.monotonic() - started < 1.0
        with pytest.raises(DeviceNotConnectedError, match="robot: connection lost"):
            rig.driver.ping()


def test_a_controller_fault_aborts_the_move_and_refuses_moves_until_reset():
    with robot_rig() as rig:
        move_id = rig.driver.move_linear(offset(dx=800.0), speed="slow")
        wait_for(lambda: rig.physics.is_moving(rig.now_s()), 10.0, "the arm moving")
        rig.twin.inject_fault("SERVO")
        with pytest.raises(RobotMoveError, match=r"robot: move \d+ aborted \(SERVO\)") as caught:
            rig.driver.wait_done(move_id, timeout_s=2.0)
        assert caught.value.code == "SERVO"
        assert rig.driver.refresh_status() == "FAULT"
        with pytest.raises(RobotFaultError, match="reset"):
            rig.driver.move_linear(offset(dx=10.0))
        assert not rig.driver.is_moving
        rig.driver.reset()
        rig.driver.move_linear(offset(dx=10.0), speed="fast", wait=True, timeout_s=3.0)


def test_a_workspace_violation_from_the_controller_is_a_workspace_error():
    with robot_rig() as rig:
        rig.twin.inject_workspace_violation(1)
        with pytest.raises(RobotWorkspaceError, match="robot: controller refused MOVEL"):
            rig.driver.move_linear(offset(dx=10.0))
        assert not rig.driver.is_moving
        rig.driver.move_linear(offset(dx=10.0), speed="fast", wait=True, timeout_s=3.0)


def test_random_faults_never_hang_and_never_give_a_wrong_answer():
    with robot_rig(seed=11, timeout_s=0.05, retries=3, random_fault_rate=0.3) as rig:
        rig.physics.set_input("cow_movement", True)
        outcomes = {"ok": 0, "error": 0}
        started = time.monotonic()
        for _ in range(40):
            try:
                assert rig.driver.inputs() == {"cow_movement": True, "estop": False}
                np.testing.assert_allclose(rig.driver.pose(), HOME, atol=1e-3)
                outcomes["ok"] += 1
            except (DeviceTimeoutError, DeviceProtocolError) as error:
                assert isinstance(error, DeviceError) and error.device == "robot"
                outcomes["error"] += 1
        assert outcomes["ok"] >= 30
        assert time.monotonic() - started < 15.0
