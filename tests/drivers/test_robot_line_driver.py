"""RobotLineDriver against RobotTwin over a real pty: every command, moves, stops, I/O, E-stop."""

import math
import threading
import time

import numpy as np
import pytest
import serial

from core.frames import transform_from_xyz_rpy, xyz_rpy_from_transform
from drivers.errors import DeviceNotConnectedError
from drivers.robot import RobotBusyError, RobotFaultError, RobotMoveError, RobotWorkspaceError
from drivers.sim.clock import RealTimeClock
from drivers.sim.robot_physics import DEFAULT_T_ROBOT_FLANGE_HOME, RobotPhysics
from drivers.sim.robot_twin import RobotTwin, make_standalone_twin
from drivers.sim.transport import TwinEndpoint
from tests.drivers.robot_rig import robot_rig
from tests.waiting import inside, wait_for

HOME = DEFAULT_T_ROBOT_FLANGE_HOME


def offset(dx=0.0, dy=0.0, dz=0.0, rpy=(0.0, 0.0, 0.0)):
    return transform_from_xyz_rpy(HOME[:3, 3] + [dx, dy, dz], rpy)


def test_commands_need_a_connection():
    with robot_rig(connect=False) as rig:
        with pytest.raises(DeviceNotConnectedError, match="robot"):
            rig.driver.ping()


def test_ping_pose_and_status():
    with robot_rig() as rig:
        round_trip_s = rig.driver.ping()
        assert 0.0 < round_trip_s < 2.0 and math.isfinite(round_trip_s)  # a real round trip, not a timeout
        np.testing.assert_allclose(rig.driver.pose(), HOME, atol=1e-3)
        assert rig.driver.refresh_status() == "IDLE"
        assert rig.received_verbs()[:3] == ["STATUS", "PING", "GETPOSE"]


def test_movel_then_done_reaches_the_pose_with_table_5_4_error():
    with robot_rig() as rig:
        goal = offset(dx=100.0, dy=-50.0, dz=20.0, rpy=(0.0, 0.0, np.radians(10.0)))
        move_id = rig.driver.move_linear(goal, speed="fast", wait=True, timeout_s=5.0)
        assert move_id >= 1 and not rig.driver.is_moving
        np.testing.assert_allclose(rig.driver.pose(), goal, atol=1e-3)  # what the controller believes
        true = rig.physics.flange_pose(rig.now_s())
        error = true[:3, 3] - goal[:3, 3]
        assert 0 < np.linalg.norm(error) < 3.0  # Table 5.4: sub-millimetre, never exact
        line = [line for _, line in rig.twin.received if line.startswith(b"MOVEL")][0]
        assert line.split()[-1] == b"500.000"  # "fast" resolved to the configured 500 mm/s


def test_wait_idle_returns_when_the_move_ends_and_times_out_while_it_runs():
    with robot_rig() as rig:
        goal = offset(dx=150.0)
        move_id = rig.driver.move_linear(goal, speed="slow", wait=False)
        assert rig.driver.wait_idle(0.01) is False and rig.driver.is_moving  # 150 mm at 50 mm/s: 3 s
        assert rig.driver.wait_idle(10.0) is True and not rig.driver.is_moving
        rig.driver.wait_done(move_id, 0.1)  # ended at its target: no error
        np.testing.assert_allclose(rig.driver.pose(), goal, atol=1e-3)
        assert rig.driver.wait_idle(0.0) is True  # nothing in progress


def test_move_linear_accepts_xyz_and_rpy():
    with robot_rig() as rig:
        xyz, rpy = xyz_rpy_from_transform(offset(dz=-30.0, rpy=(0.05, -0.05, 0.2)))
        rig.driver.move_linear((xyz, rpy), speed=400.0, wait=True, timeout_s=5.0)
        got_xyz, got_rpy = xyz_rpy_from_transform(rig.driver.pose())
        np.testing.assert_allclose(got_xyz, xyz, atol=1e-3)
        np.testing.assert_allclose(got_rpy, rpy, atol=1e-5)


def test_stop_mid_move_aborts_it_and_the_pose_stops_changing():
    with robot_rig() as rig:
        move_id = rig.driver.move_linear(offset(dx=800.0), speed="slow")  # 8 s simulated, 0.8 s here
        wait_for(lambda: rig.physics.flange_pose(rig.now_s())[0, 3] - HOME[0, 3] > 10.0, 10.0,
                 "the arm 10 mm into its move")
        assert rig.driver.is_moving and rig.physics.is_moving(rig.now_s())
        rig.driver.stop()
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=2.0)
        assert caught.value.code == "STOPPED" and caught.value.move_id == move_id
        assert not rig.driver.is_moving
        first = rig.driver.pose()
        stopped_s = rig.now_s()
        wait_for(lambda: rig.now_s() >= stopped_s + 1.0, 10.0, "1 s of robot time after the stop")
        np.testing.assert_allclose(rig.driver.pose(), first, atol=1e-9)
        assert 0 < first[0, 3] - HOME[0, 3] < 800.0


def test_stop_from_another_thread_releases_a_blocked_wait_done_promptly():
    with robot_rig() as rig:
        move_id = rig.driver.move_linear(offset(dx=1000.0), speed="slow")  # ~1 s of wall time
        outcome = {}

        def waiter():
            try:
                rig.driver.wait_done(move_id, timeout_s=10.0)
                outcome["result"] = "done"
            except RobotMoveError as error:
                outcome["result"] = error.code
            outcome["at"] = time.monotonic()

        thread = threading.Thread(target=waiter)
        thread.start()
        wait_for(lambda: inside(thread, "wait_done"), 10.0, "the waiter blocked in wait_done")
        called = time.monotonic()
        rig.driver.stop()
        stop_returned = time.monotonic()
        thread.join(timeout=2.0)
        assert not thread.is_alive()
        assert outcome["result"] == "STOPPED"
        # "promptly": neither stop() nor the released waiter sat out wait_done's 10 s timeout (or the 1 s move);
        # slow speed: 100 mm/s stops at 2000 mm/s² in 0.05 s simulated, so nominally a few ms of wall time
        assert stop_returned - called < 2.0
        assert outcome["at"] - called < 2.0


def test_stop_is_not_blocked_behind_a_request_the_controller_never_answers():
    with robot_rig(timeout_s=5.0, retries=0) as rig:
        move_id = rig.driver.move_linear(offset(dx=1000.0), speed="slow")
        rig.twin.inject_no_answer(1)
        heard = len(rig.twin.received)
        pending = threading.Thread(target=lambda: pytest.raises(Exception, rig.driver.pose))
        pending.start()
        # GETPOSE is now outstanding for up to 5 s: the twin swallowed a request and pose() waits for it
        wait_for(lambda: len(rig.twin.received) > heard and inside(pending, "pose"), 10.0,
                 "a swallowed request with pose() waiting for its answer")
        called = time.monotonic()
        rig.driver.stop()
        # queued behind the unanswered GETPOSE, stop() would take its full 5 s timeout; it takes a round trip
        # (STOP's reply then releases pose() too: the answer before it was evidently lost)
        assert time.monotonic() - called < 2.0
        with pytest.raises(RobotMoveError, match="STOPPED"):
            rig.driver.wait_done(move_id, timeout_s=2.0)
        pending.join()


def test_workspace_refusal_happens_before_anything_is_sent():
    with robot_rig() as rig:
        sent_before = len(rig.twin.received)
        with pytest.raises(RobotWorkspaceError, match=r"z = -500.0 mm is below .* z_min_mm = 100.0") as caught:
            rig.driver.move_linear(offset(dz=-1100.0))
        assert (caught.value.axis, caught.value.limit_mm) == ("z", 100.0)
        with pytest.raises(RobotWorkspaceError, match="x_max_mm"):
            rig.driver.move_linear(offset(dx=5000.0))
        with pytest.raises(ValueError, match="NaN"):
            rig.driver.move_linear(offset(dx=np.nan))
        with pytest.raises(ValueError, match="NaN"):
            rig.driver.move_linear(([np.nan, 0, 0], [0, 0, 0]))
        with pytest.raises(ValueError, match="speed"):
            rig.driver.move_linear(offset(dx=10.0), speed=5000.0)
        with pytest.raises(ValueError, match="speed"):
            rig.driver.move_linear(offset(dx=10.0), speed=float("nan"))
        with pytest.raises(ValueError, match="speed"):
            rig.driver.move_linear(offset(dx=10.0), speed=0.0)
        with pytest.raises(ValueError, match="speed"):
            rig.driver.move_linear(offset(dx=10.0), speed="medium")
        assert len(rig.twin.received) == sent_before
        assert not rig.driver.is_moving


def test_a_second_move_while_one_runs_is_refused_locally():
    with robot_rig() as rig:
        first = rig.driver.move_linear(offset(dx=500.0), speed="slow")
        with pytest.raises(RobotBusyError, match=str(first)):
            rig.driver.move_linear(offset(dx=10.0))
        rig.driver.stop()


def test_malformed_lines_get_err_replies_on_the_wire():
    with robot_rig(connect=False) as rig:
        port = serial.serial_for_url(rig.endpoint.url, timeout=0.5)
        try:
            for line, code in [(b"FLY\r\n", b"SYNTAX"), (b"MOVEL 1 2\r\n", b"SYNTAX"),
                               (b"MOVEL 1 nan 0 0 0 0 0 100\r\n", b"RANGE"), (b"SETIO 1 7\r\n", b"RANGE"),
                               (b"SETIO 9 1\r\n", b"RANGE"), (b"\xff\xfe\r\n", b"SYNTAX"),
                               (b"MOVEL 1 9000 0 0 0 0 0 100\r\n", b"WORKSPACE")]:
                port.write(line)
                reply = port.read_until(b"\r\n")
                assert reply.startswith(b"ERR " + code + b" "), (line, reply)
            port.write(b"ping\n")  # a bare LF and lower case are accepted
            assert port.read_until(b"\r\n") == b"PONG\r\n"
        finally:
            port.close()


def test_outputs_set_and_read_back_by_name_and_bit():
    with robot_rig() as rig:
        assert not any(rig.driver.outputs().values())
        rig.driver.set_output("vacuum_pad_1", True)
        rig.driver.set_output(4, True)  # milking_vacuum is bit 4
        assert rig.physics.outputs["vacuum_pad_1"] and rig.physics.outputs["milking_vacuum"]
        outputs = rig.driver.outputs()
        assert outputs == {"vacuum_pad_1": True, "vacuum_pad_2": False, "vacuum_pad_3": False,
                           "vacuum_pad_4": False, "milking_vacuum": True}
        rig.driver.set_output("vacuum_pad_1", False)
        assert not rig.physics.outputs["vacuum_pad_1"]
        with pytest.raises(ValueError, match="unknown"):
            rig.driver.set_output("vacuum_pad_9", True)


def test_input_changes_are_read():
    with robot_rig() as rig:
        assert rig.driver.inputs() == {"cow_movement": False, "estop": False}
        rig.physics.set_input("cow_movement", True)
        assert rig.driver.inputs() == {"cow_movement": True, "estop": False}
        rig.physics.set_input("cow_movement", False)
        assert rig.driver.inputs()["cow_movement"] is False


def test_estop_input_aborts_the_move_and_latches_until_released_and_reset():
    with robot_rig() as rig:
        move_id = rig.driver.move_linear(offset(dx=800.0), speed="slow")
        wait_for(lambda: rig.physics.is_moving(rig.now_s()), 10.0, "the arm moving")
        rig.physics.set_input("estop", True)
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=2.0)
        assert caught.value.code == "ESTOP"
        assert rig.driver.refresh_status() == "ESTOP"
        with pytest.raises(RobotFaultError, match="ESTOP"):
            rig.driver.move_linear(offset(dx=10.0))
        with pytest.raises(RobotFaultError, match="release"):
            rig.driver.reset()
        rig.physics.set_input("estop", False)
        rig.driver.reset()
        assert rig.driver.refresh_status() == "IDLE"
        rig.driver.move_linear(offset(dx=10.0), speed="fast", wait=True, timeout_s=5.0)


def test_a_new_driver_continues_move_ids_after_the_controllers_last():
    with robot_rig() as rig:
        first = rig.driver.move_linear(offset(dx=10.0), speed="fast", wait=True, timeout_s=5.0)
        rig.driver.disconnect()
        port = serial.serial_for_url(rig.endpoint.url, timeout=0.02)
        from drivers.robot_line.driver import RobotLineDriver

        with RobotLineDriver(port, timeout_s=0.1) as again:
            second = again.move_linear(offset(dx=20.0), speed="fast", wait=True, timeout_s=5.0)
        assert second > first


def test_standalone_twin_serves_a_socket():
    twin = make_standalone_twin(seed=5, clock=RealTimeClock(10.0))
    assert isinstance(twin, RobotTwin) and isinstance(twin.physics, RobotPhysics)
    with TwinEndpoint(twin, listen="socket://127.0.0.1:0") as endpoint:
        from drivers.robot_line.driver import RobotLineDriver

        with RobotLineDriver(serial.serial_for_url(endpoint.url, timeout=0.02), timeout_s=0.2) as driver:
            driver.move_linear(offset(dy=50.0), speed="fast", wait=True, timeout_s=5.0)
            np.testing.assert_allclose(driver.pose()[:3, 3], HOME[:3, 3] + [0, 50.0, 0], atol=1e-3)


def test_events_arriving_between_replies_are_routed_to_the_move_not_to_requests():
    with robot_rig() as rig:
        move_id = rig.driver.move_linear(offset(dx=600.0), speed="slow")  # 6 s simulated, ~0.6 s of wall time
        poses = []
        deadline = time.monotonic() + 10.0
        while rig.driver.is_moving and time.monotonic() < deadline:
            poses.append(rig.driver.pose()[0, 3])  # GETPOSE replies interleave with EVT DONE
        rig.driver.wait_done(move_id, timeout_s=5.0)
        # how many round trips fit in the move is the host's speed (5 under a load of 10 on 2 cores);
        # what matters is that replies kept coming during it, in order, and no line went astray
        assert len(poses) >= 2 and poses == sorted(poses)
        assert rig.driver.stray_lines == 0


def test_a_driver_connecting_while_the_arm_moves_knows_it_is_moving():
    with robot_rig() as rig:
        # 1000 mm at 100 mm/s: 10 s simulated, ~1 s of wall time to disconnect, reconnect and say hello in
        move_id = rig.driver.move_linear(offset(dx=1000.0), speed="slow")
        rig.driver.disconnect()  # e.g. the console restarted mid-move
        from drivers.robot_line.driver import RobotLineDriver

        with RobotLineDriver(serial.serial_for_url(rig.endpoint.url, timeout=0.02), timeout_s=0.1) as second:
            assert second.is_moving
            with pytest.raises(RobotBusyError):
                second.move_linear(offset(dx=10.0))
            second.wait_done(move_id, timeout_s=10.0)  # it hears the EVT DONE of a move it did not start
            assert not second.is_moving
