"""Every EposServo command against the twin over a real pty: state machine, homing, moves, limits."""

import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.epos import objects as od
from drivers.epos.driver import EposCommandError
from drivers.errors import ConfigError, DeviceNotConnectedError, DeviceTimeoutError
from drivers.registry import config_from_table
from drivers.servo import ServoLimitError, ServoNotReadyError, ServoState

from tests.waiting import wait_for

from .conftest import make_rig


def test_enable_walks_the_cia402_state_machine_and_disable_switches_off(rig):
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED
    rig.servo.enable()
    assert rig.servo.state is ServoState.OPERATION_ENABLED is rig.twin.state
    assert rig.servo.read_object(*od.MODES_OF_OPERATION) == od.MODE_PROFILE_POSITION
    # the profile the driver wrote is in the drive's units (motor rpm)
    assert rig.servo.read_object(*od.PROFILE_VELOCITY) == round(180 / 360 * 60 * 84)
    rig.servo.disable()
    assert rig.servo.state is ServoState.READY_TO_SWITCH_ON
    rig.servo.enable()
    assert rig.servo.state is ServoState.OPERATION_ENABLED


def test_drive_refuses_a_move_when_not_enabled(rig):
    # through the driver: refused after one statusword read, no target or controlword sent
    rig.settle()
    rig.recorder.clear()
    with pytest.raises(ServoNotReadyError, match="servo1.*call enable"):
        rig.servo.move_to_angle_rad(0.5)
    rig.settle()
    assert bytes(rig.recorder.from_driver[:1]) == b"\x10" and b"\x11" not in bytes(rig.recorder.from_driver)
    # raw frames: the twin itself refuses the rising edge of bit 4 outside OPERATION_ENABLED
    rig.servo.write_object(*od.TARGET_POSITION, 20000)
    with pytest.raises(EposCommandError) as refused:
        rig.servo.write_object(*od.CONTROLWORD, od.CMD_START_MOVE)
    assert refused.value.code == od.ERR_DEVICE_STATE
    assert not rig.physics.is_moving(rig.now_s())
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED


def test_move_refused_until_homed(rig):
    rig.servo.enable()
    assert not rig.servo.is_homed()
    with pytest.raises(ServoNotReadyError, match="not homed"):
        rig.servo.move_to_angle_rad(0.5)


@pytest.mark.parametrize(("method", "initial_angle_rad"), [(23, -0.3), (27, 0.3), (23, 0.2)])
def test_homing_finds_the_sensor_and_sets_zero_there(method, initial_angle_rad):
    rig = make_rig(initial_angle_rad=initial_angle_rad, homing_method=method)
    try:
        with rig.servo as servo:
            servo.enable()
            servo.home(timeout_s=5)  # (23, +0.2) goes almost a full turn round to the sensor
            assert servo.is_homed()
            assert servo.angle_rad() == 0.0
            assert rig.physics.angle_rad(rig.now_s()) == pytest.approx(0.0, abs=1e-9)
            assert servo.read_object(*od.MODES_OF_OPERATION) == od.MODE_PROFILE_POSITION
            assert rig.twin.physics.homed
    finally:
        rig.endpoint.stop()


def test_homing_times_out_instead_of_hanging():
    rig = make_rig(initial_angle_rad=-0.3, homing_speed_rad_s=0.01)  # 30 s of simulated search
    try:
        with rig.servo as servo:
            servo.enable()
            started = time.monotonic()
            with pytest.raises(DeviceTimeoutError, match="servo1: homing did not find the home sensor"):
                servo.home(timeout_s=0.15)
            assert time.monotonic() - started < 1.0
    finally:
        rig.endpoint.stop()


def test_move_reaches_target_and_reports_the_drives_position(slow_homed_rig):
    homed_rig = slow_homed_rig  # a 1.2 rad move long enough (~0.1 s wall) to be seen moving on a loaded host
    servo, physics = homed_rig.servo, homed_rig.physics
    servo.move_to_angle_rad(1.2)
    assert not servo.is_target_reached()
    assert physics.is_moving(homed_rig.now_s())
    servo.wait_target_reached(timeout_s=5)
    assert servo.is_target_reached()
    assert servo.angle_rad() == pytest.approx(1.2, abs=1 / servo.counts_per_rad)
    # the arm itself carries Table 5.2's error (axis 1: within a few σ of 0.282° ± 1.051°)
    true_error_deg = math.degrees(physics.angle_rad(homed_rig.now_s()) - 1.2)
    assert abs(true_error_deg - 0.282) < 5 * 1.051
    servo.move_to_angle_rad(-0.4, wait=True, timeout_s=5)
    assert servo.angle_rad() == pytest.approx(-0.4, abs=1 / servo.counts_per_rad)


def test_move_is_not_instant_finite_speed(slow_homed_rig):
    servo = slow_homed_rig.servo
    servo.move_to_angle_rad(3.0)
    # the first angle off 0 the driver reads: at 0.3 rad/s the arm cannot be at 3 rad yet
    first = wait_for(lambda: (angle := servo.angle_rad()) > 0.0 and angle, 10.0, "the arm to leave 0 rad")
    assert 0.0 < first < 3.0
    servo.wait_target_reached(timeout_s=3)


def test_wait_target_reached_times_out(slow_homed_rig):
    servo = slow_homed_rig.servo
    servo.move_to_angle_rad(3.0)
    with pytest.raises(DeviceTimeoutError, match=r"servo1: 171.89° not reached within 0.02 s"):
        servo.wait_target_reached(timeout_s=0.02)
    servo.wait_target_reached(timeout_s=3)


def test_quick_stop_decelerates_holds_and_enable_resumes(slow_homed_rig):
    homed_rig = slow_homed_rig
    servo, physics = homed_rig.servo, homed_rig.physics
    servo.move_to_angle_rad(3.0)
    wait_for(lambda: servo.angle_rad() > 0.0, 10.0, "the arm to be moving (off 0 rad)")
    servo.quick_stop()
    assert servo.state is ServoState.QUICK_STOP_ACTIVE
    with pytest.raises(ServoNotReadyError, match="interrupted.*quick stop active"):
        servo.wait_target_reached(timeout_s=1)
    wait_for(lambda: not physics.is_moving(homed_rig.now_s()), 10.0, "the axis to come to rest after quick stop")
    stopped_at = servo.angle_rad()
    assert 0.0 < stopped_at < 3.0
    rested_s = homed_rig.now_s()
    wait_for(lambda: homed_rig.now_s() >= rested_s + 0.5, 10.0, "0.5 s of drive time at rest")
    assert servo.angle_rad() == stopped_at  # holds
    servo.enable()
    servo.move_to_angle_rad(0.0, wait=True, timeout_s=3)
    assert servo.angle_rad() == 0.0


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True).filter(lambda a: not -math.pi <= a <= math.pi),
                 st.just(float("nan"))))
def test_out_of_limit_or_nan_targets_never_reach_the_wire(angle):
    # (no pty needed: a refused target must not touch the port at all — a closed port proves it)
    import serial

    port = serial.serial_for_url("loop://", timeout=0.01)
    from drivers.epos.driver import EposServo

    servo = EposServo(port, name="servo3", min_angle_rad=-math.pi, max_angle_rad=math.pi)
    servo._connected = True  # pretend, so only the limit check stands between us and the port
    port.close()
    with pytest.raises(ServoLimitError, match="servo3: target angle") as refused:
        servo.move_to_angle_rad(angle)
    assert isinstance(refused.value, ValueError)


def test_limit_refusal_sends_nothing_on_the_pty(homed_rig):
    homed_rig.settle()
    homed_rig.recorder.clear()
    for bad in (float("nan"), float("inf"), math.pi + 1e-6, -4.0):
        with pytest.raises(ServoLimitError, match="servo1"):
            homed_rig.servo.move_to_angle_rad(bad)
    homed_rig.settle()
    assert homed_rig.recorder.from_driver == b""


def test_epos_error_codes_come_back_as_domain_errors(rig):
    with pytest.raises(EposCommandError, match=r"servo1: reading object 0x1234:00.*0x06020000 \(object does not"):
        rig.servo.read_object(0x1234)
    with pytest.raises(EposCommandError) as subindex:
        rig.servo.read_object(0x6041, 5)
    assert subindex.value.code == od.ERR_SUBINDEX_DOES_NOT_EXIST
    with pytest.raises(EposCommandError) as read_only:
        rig.servo.write_object(*od.STATUSWORD, 0)
    assert read_only.value.code == od.ERR_READ_ONLY
    with pytest.raises(EposCommandError) as bad_mode:
        rig.servo.write_object(*od.MODES_OF_OPERATION, 3)
    assert bad_mode.value.code == od.ERR_VALUE_RANGE


def test_commands_need_a_connection_and_reconnect_works(rig):
    rig.servo.disconnect()
    with pytest.raises(DeviceNotConnectedError, match="servo1"):
        rig.servo.enable()
    with pytest.raises(DeviceNotConnectedError):
        rig.servo.move_to_angle_rad(0.1)
    assert rig.servo.state is ServoState.UNKNOWN
    rig.servo.connect()
    assert rig.servo.state is ServoState.SWITCH_ON_DISABLED


def test_config_builds_a_working_driver_from_a_toml_table(rig):
    table = {"type": "epos", "port": rig.endpoint.url, "name": "servo2", "node_id": 1, "timeout_s": 0.1,
             "min_angle_deg": -90, "max_angle_deg": 90.0}
    config = config_from_table("servo", table, where="devices.servo.arm2")
    assert config.counts_per_rev == 500 * 4 * 84
    rig.servo.disconnect()  # one client on the pty at a time
    servo = config.build()
    with servo:
        assert servo.name == "servo2"
        assert servo.state is ServoState.SWITCH_ON_DISABLED
        with pytest.raises(ServoLimitError, match="servo2"):
            servo.move_to_angle_rad(math.radians(91))
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_table("servo", {**table, "baud": 9600}, where="devices.servo.arm2")
    with pytest.raises(ConfigError, match="homing_method"):
        config_from_table("servo", {**table, "homing_method": 7}, where="devices.servo.arm2")
