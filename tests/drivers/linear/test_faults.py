"""Each fault the grbl twin injects: the driver retries within bounds, times out instead of hanging,
raises a domain error naming the device, and keeps a true idea of the machine's state."""

import time

import numpy as np
import pytest

from drivers.errors import DeviceError, DeviceProtocolError, DeviceTimeoutError
from drivers.linear import LinearAlarmError, LinkLostError
from tests.drivers.linear.rig import DEADLINE_S, open_rig
from tests.waiting import inside, wait_for


@pytest.fixture
def rig():
    rig = open_rig()
    rig.driver.home(5.0)
    yield rig
    rig.close()


def test_one_lost_answer_is_retried(rig):
    rig.twin.inject_fault("no_answer", count=1)
    rig.driver.move_to_mm({0: 30.0}, feed_mm_min=3000, wait=True)
    assert rig.driver.positions_mm()[0] == pytest.approx(30.0)
    assert list(rig.twin.lines_received).count("G90G1X30.000F3000.000") == 2   # sent twice, moved once


def test_silent_controller_times_out_with_bounded_retries(rig):
    rig.twin.inject_fault("no_answer", count=None)
    started = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match=r"linear-test: move .*no answer within 0.25 s after 2 attempt\(s\); check the cable"):
        rig.driver.move_to_mm({0: 30.0}, feed_mm_min=3000)
    assert time.monotonic() - started < 1.5
    assert rig.driver.state == "Unknown"
    with pytest.raises(DeviceTimeoutError, match=r"linear-test: no status report .*check the port"):
        rig.driver.status()
    rig.twin.clear_faults()
    assert rig.driver.status().state in ("Run", "Idle")     # the truth comes back with the first answer


def test_a_failed_hello_leaves_no_open_port_and_close_closes_it_unconnected():
    rig = open_rig(connect=False)
    try:
        assert rig.port.is_open  # opened by serial_for_url, as GrblLinearConfig.build does
        rig.driver.close()  # never connected: the doctor's way to release it
        assert not rig.port.is_open
        rig.twin.inject_fault("no_answer", count=None)
        with pytest.raises(DeviceTimeoutError, match=r"linear-test: no status report .*check the port"):
            rig.driver.connect()
        assert not rig.driver.is_connected and not rig.port.is_open
        rig.twin.clear_faults()
        rig.driver.connect()  # the controller answers again: the port opens again
        assert rig.port.is_open and rig.driver.state != "Unknown"
        rig.driver.close()
        assert not rig.driver.is_connected and not rig.port.is_open
    finally:
        rig.close()


def test_garbage_answer_is_retried_then_a_protocol_error(rig):
    rig.twin.inject_fault("garbage", count=1)
    assert rig.driver.status().state == "Idle"              # one garbled report, retried
    rig.twin.inject_fault("garbage", count=None)
    with pytest.raises(DeviceProtocolError, match=r"linear-test: .*unreadable.*baud rate"):
        rig.driver.status()
    with pytest.raises(DeviceProtocolError, match=r"linear-test: move .*unreadable bytes"):
        rig.driver.move_to_mm({1: 10.0}, feed_mm_min=3000)


def test_random_faults_are_survived_by_retries(rig):
    rig.twin.random_faults(0.15, seed=7)
    failures = 0
    for i in range(24):
        try:
            rig.driver.move_to_mm({i % 4: float(i)}, feed_mm_min=3000)
            rig.driver.status()
        except (DeviceTimeoutError, DeviceProtocolError):
            failures += 1
    rig.twin.clear_faults()
    assert failures <= 3      # two attempts each: a double fault (p ≈ 0.02) is the only way to fail
    status = rig.driver.wait_idle(5.0)
    assert status.positions_mm[3] == pytest.approx(23.0)


def test_connection_dropped_mid_move_on_a_pty_times_out(rig):
    rig.driver.move_to_mm({2: 150.0}, feed_mm_min=600)      # 15 s simulated, ~0.4 s here
    rig.twin.inject_fault("drop")
    with pytest.raises(DeviceTimeoutError, match="linear-test"):
        rig.driver.wait_idle(2.0)
    assert rig.driver.state == "Unknown"
    # The controller went on moving while we could not hear it.
    rig.twin.clear_faults()
    assert rig.driver.wait_idle(5.0).positions_mm[2] == pytest.approx(150.0)


def test_connection_dropped_mid_move_on_a_socket_is_a_domain_error():
    rig = open_rig(listen="socket://127.0.0.1:0")
    try:
        rig.driver.home(5.0)
        rig.driver.move_to_mm({2: 150.0}, feed_mm_min=600)
        rig.twin.inject_fault("drop")
        wait_for(lambda: rig.traffic.lost >= 1, DEADLINE_S, "the twin's endpoint to close the dropped connection")
        with pytest.raises(DeviceError, match="linear-test") as caught:
            rig.driver.wait_idle(2.0)
        assert isinstance(caught.value, (LinkLostError, DeviceTimeoutError))
        assert rig.driver.state == "Unknown"
        # Reconnecting finds the controller as it is: it went on moving without us.
        rig.driver.disconnect()
        wait_for(lambda: not inside(rig.endpoint._thread, "_serve_client"), DEADLINE_S,
                 "the twin's endpoint to wait for a new connection")
        rig.driver.connect()
        assert rig.driver.state in ("Run", "Idle")
        assert rig.driver.wait_idle(5.0).positions_mm[2] == pytest.approx(150.0)
    finally:
        rig.close()


def test_limit_switch_hit_mid_move_is_alarm_1(rig):
    rig.driver.move_to_mm({0: 150.0}, feed_mm_min=600)
    wait_for(lambda: rig.twin.physics.machine_positions_mm(rig.clock.now_s())[0] > 1.0, DEADLINE_S,
             "axis X moving")
    rig.twin.inject_fault("limit_hit", axis=0)
    with pytest.raises(LinearAlarmError, match=r"linear-test: .*ALARM:1, hard limit.*limit switch wiring") as caught:
        rig.driver.wait_idle(5.0)
    assert caught.value.code == 1
    status = rig.driver.status()
    assert status.limit_pins[0] and status.needs_reset
    x = status.positions_mm[0]
    assert 0.0 < x < 150.0
    since = rig.clock.now_s()
    wait_for(lambda: rig.clock.now_s() > since + 1.0, DEADLINE_S, "1 s of device time (10 mm at the feed)")
    assert rig.driver.positions_mm()[0] == pytest.approx(x)      # steps stopped at once
    rig.driver.soft_reset()
    assert rig.driver.status().limit_pins == (False,) * 4


@pytest.mark.parametrize("fault, code, what", [
    ("home_sensor_dead", 9, "not found"),
    ("home_sensor_stuck", 8, "could not clear"),
])
def test_broken_home_sensor_fails_homing_naming_the_axis(rig, fault, code, what):
    rig.driver.move_to_mm([20, 20, 20, 20], feed_mm_min=3000, wait=True)
    rig.twin.inject_fault(fault, axis=1)
    with pytest.raises(LinearAlarmError, match=rf"linear-test: homing axis Y \(arm 2\) failed.*ALARM:{code}.*{what}") as caught:
        rig.driver.home(5.0, axes=[1])
    assert caught.value.code == code
    assert rig.driver.state == "Alarm" and not rig.driver.needs_reset
    rig.twin.clear_faults()
    rig.driver.home(5.0, axes=[1])          # a homing alarm is left by homing again
    assert rig.driver.status().state == "Idle"
    assert rig.driver.positions_mm()[1] == 0.0


def test_dead_home_sensor_with_home_all_runs_onto_the_min_limit(rig):
    rig.twin.inject_fault("home_sensor_dead", axis=3)
    with pytest.raises(LinearAlarmError, match=r"homing all axes failed on axis A \(arm 4\): ALARM:9, homing failed") as caught:
        rig.driver.home(5.0)
    assert caught.value.code == 9
    # The seek ended on the min limit switch (at -3 mm), not beyond it.
    assert rig.twin.physics.positions_mm(rig.clock.now_s())[3] == pytest.approx(-3.0, abs=0.01)
    assert rig.driver.status().limit_pins[3]


def test_driver_state_follows_an_external_reset(rig):
    rig.driver.move_to_mm({0: 150.0}, feed_mm_min=600)
    rig.twin.external_reset()     # someone presses the controller's reset button mid-move
    wait_for(lambda: rig.port.in_waiting, DEADLINE_S, "the reset's ALARM:3 and banner to reach the driver's port")
    status = rig.driver.status()
    assert status.state == "Alarm" and status.alarm_code == 3
    np.testing.assert_array_less(status.positions_mm[0], 150.0)
