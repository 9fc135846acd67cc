"""Injected faults: the driver retries within bounds, times out instead of hanging, raises a
domain error naming the axis, and its view of the drive stays true afterwards."""

import time

import pytest
import serial

from drivers.epos import objects as od
from drivers.epos.driver import EposServo
from drivers.errors import DeviceFaultError, DeviceProtocolError, DeviceTimeoutError
from drivers.servo import ServoConnectionLostError, ServoState
from drivers.sim.epos_twin import TRANSIENT_FAULTS, EposFault

from tests.waiting import wait_for

from .conftest import READ_TIMEOUT_S, make_rig


@pytest.mark.parametrize("fault", TRANSIENT_FAULTS)
def test_each_transient_fault_is_recovered_by_a_retry(rig, fault):
    rig.twin.inject(fault, count=2)
    failures_before = rig.servo.link_failures
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED
    assert rig.twin.faults_injected[-2:] == [fault, fault]
    assert rig.servo.link_failures - failures_before == 2
    rig.servo.enable()  # and writes survive them too
    rig.twin.inject(fault)
    rig.servo.disable()
    assert rig.servo.state is ServoState.READY_TO_SWITCH_ON


def test_silence_becomes_a_timeout_error_within_bounds(rig):
    rig.twin.inject(EposFault.NO_ANSWER, count=rig.servo.retries + 1)
    started = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match=r"servo1: reading statusword: no answer from EPOS node 1 .* "
                       r"after 4 attempts; check the RS-232 cable"):
        rig.servo.is_target_reached()
    elapsed = time.monotonic() - started
    assert elapsed < (rig.servo.retries + 1) * (READ_TIMEOUT_S + rig.servo.resync_s) + 1.0
    assert rig.servo.last_known_state is ServoState.UNKNOWN
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED  # and the link is fine again


@pytest.mark.parametrize("fault", [EposFault.GARBAGE, EposFault.BAD_CRC, EposFault.NOT_READY])
def test_persistent_bad_bytes_become_a_protocol_error(rig, fault):
    rig.twin.inject(fault, count=rig.servo.retries + 1)
    with pytest.raises(DeviceProtocolError, match="servo1: reading position actual: 4 attempts failed"):
        rig.servo.angle_rad()
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED


def test_random_faults_during_moves_leave_driver_and_drive_agreeing():
    rig = make_rig(retries=6)
    try:
        with rig.servo as servo:
            rig.twin.random_faults(0.2, rng=11)
            servo.enable()
            servo.home(timeout_s=5)
            for target in (0.5, -1.0, 2.0, 0.25):
                servo.move_to_angle_rad(target, wait=True, timeout_s=3)
                assert servo.angle_rad() == pytest.approx(target, abs=1 / servo.counts_per_rad)
            rig.twin.random_faults(0.0)
            assert len(rig.twin.faults_injected) >= 5
            assert servo.state is rig.twin.state is ServoState.OPERATION_ENABLED
            assert round(rig.physics.drive_angle_rad(rig.now_s()) * servo.counts_per_rad) == round(
                0.25 * servo.counts_per_rad)
    finally:
        rig.endpoint.stop()


def test_drive_fault_mid_move_is_reported_and_cleared(slow_homed_rig):
    homed_rig = slow_homed_rig  # a move long enough (~0.2 s wall) to be seen moving on a loaded host
    servo, twin = homed_rig.servo, homed_rig.twin
    servo.move_to_angle_rad(3.0)
    wait_for(lambda: homed_rig.physics.is_moving(homed_rig.now_s()), 10.0, "the axis to be moving")
    twin.drive_fault(od.FAULT_FOLLOWING_ERROR)
    with pytest.raises(DeviceFaultError, match=r"servo1: the move to 171.89°: the drive is in fault: 0x8611 "
                       "following error"):
        servo.wait_target_reached(timeout_s=2)
    assert servo.state is ServoState.FAULT
    assert servo.drive_fault_code() == od.FAULT_FOLLOWING_ERROR
    with pytest.raises(DeviceFaultError, match="fault_reset"):
        servo.move_to_angle_rad(1.0)
    with pytest.raises(DeviceFaultError):
        servo.enable()
    servo.fault_reset()
    assert servo.state is ServoState.SWITCH_ON_DISABLED
    assert servo.drive_fault_code() == 0
    servo.enable()
    servo.move_to_angle_rad(1.0, wait=True, timeout_s=2)
    assert servo.angle_rad() == pytest.approx(1.0, abs=1e-4)
    servo.fault_reset()  # harmless on a healthy drive
    assert servo.state is ServoState.OPERATION_ENABLED


def test_dropped_socket_mid_move_raises_then_a_new_connection_sees_the_truth():
    rig = make_rig(listen="socket://127.0.0.1:0")
    try:
        servo = rig.servo
        servo.connect()
        servo.enable()
        servo.home(timeout_s=5)
        servo.move_to_angle_rad(2.5)
        rig.twin.inject(EposFault.DROP_CONNECTION)
        started = time.monotonic()
        with pytest.raises(ServoConnectionLostError, match="servo1: reading statusword: the link to EPOS node 1"):
            servo.wait_target_reached(timeout_s=3)
        assert time.monotonic() - started < 1.0
        assert servo.last_known_state is ServoState.UNKNOWN
        servo.disconnect()
        # the drive kept going; a fresh connection finds it enabled, at the target
        wait_for(lambda: not rig.physics.is_moving(rig.now_s()), 10.0, "the drive to end its move on its own")
        port = serial.serial_for_url(rig.endpoint.url, timeout=READ_TIMEOUT_S)
        again = EposServo(port, name="servo1")
        with again:
            again.wait_target_reached(timeout_s=2)
            assert again.state is ServoState.OPERATION_ENABLED
            assert again.is_homed()
            assert again.angle_rad() == pytest.approx(2.5, abs=1e-4)
    finally:
        rig.endpoint.stop()


def test_a_silent_pty_times_out_and_does_not_hang(homed_rig):
    homed_rig.endpoint.drop_requested.set()  # on a pty the twin goes silent
    with pytest.raises(DeviceTimeoutError, match="servo1"):
        homed_rig.servo.move_to_angle_rad(1.0)
    assert homed_rig.servo.last_known_state is ServoState.UNKNOWN
    homed_rig.endpoint.drop_requested.clear()
    assert homed_rig.servo.state is ServoState.OPERATION_ENABLED
