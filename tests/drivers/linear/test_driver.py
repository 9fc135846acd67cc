"""GrblLinearAxes against the grbl twin over a real pty: every command, homing, limits, hold, reset."""

import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.errors import DeviceNotConnectedError
from drivers.linear import LinearAlarmError, LinearCommandError, TravelLimitError
from drivers.registry import config_from_table
from drivers.sim.clock import ManualClock, RealTimeClock
from tests.drivers.linear.rig import DEADLINE_S, open_rig
from tests.waiting import wait_for


@pytest.fixture
def rig():
    rig = open_rig()
    yield rig
    rig.close()


@pytest.fixture
def manual_rig():
    rig = open_rig(clock=ManualClock())
    yield rig
    rig.close()


def test_powers_up_in_alarm_until_homed(rig):
    # The power-up lines ("'$H'|'$X' to unlock", which is how the driver knows the alarm is 11) may
    # have gone out before the pty was opened, or come after the first status reply on a loaded host:
    # power the twin up again while the driver listens, and wait for the driver's picture to settle.
    rig.twin.power_cycle()
    status = wait_for(lambda: (s := rig.driver.status()).alarm_code == 11 and s, 10.0,
                      "the driver to see the power-up alarm (homing lock)", poll_s=0.02)
    assert status.state == "Alarm" and status.alarm_code == 11
    with pytest.raises(LinearAlarmError, match="linear-test.*error:9.*home"):
        rig.driver.move_to_mm([10, 10, 10, 10], feed_mm_min=1000)


def test_home_all_then_status_reports_zero_and_home_pins(rig):
    rig.driver.home(5.0)
    status = rig.driver.status()
    assert status.state == "Idle"
    np.testing.assert_allclose(status.positions_mm, 0.0)
    assert status.home_pins == (True,) * 4 and status.limit_pins == (False,) * 4
    # The true position is the switch edge within the homing repeatability.
    np.testing.assert_allclose(rig.twin.physics.positions_mm(rig.clock.now_s()), 0.0, atol=0.05)
    assert rig.twin.lines_received[-1] == "$H"


def test_home_one_axis_at_a_time(rig):
    rig.driver.unlock()
    rig.driver.move_to_mm([20, 30, 40, 50], feed_mm_min=3000, wait=True)
    rig.driver.home(5.0, axes=[2])
    assert rig.twin.lines_received[-1] == "$HZ"
    np.testing.assert_allclose(rig.driver.positions_mm(), [20, 30, 0, 50])
    rig.driver.home(5.0, axes=[0, 3])
    assert list(rig.twin.lines_received)[-2:] == ["$HX", "$HA"]
    np.testing.assert_allclose(rig.driver.positions_mm(), [0, 30, 0, 0])


def test_move_to_with_dict_and_sequence_sends_one_absolute_line(rig):
    rig.driver.home(5.0)
    rig.driver.move_to_mm({0: 15.0, 3: 150.0}, feed_mm_min=3000, wait=True)
    assert rig.twin.lines_received[-1] == "G90G1X15.000A150.000F3000.000"
    np.testing.assert_allclose(rig.driver.positions_mm(), [15, 0, 0, 150])
    rig.driver.move_to_mm(np.array([1.5, 2.5, 3.5, 4.5]), feed_mm_min=2000, wait=True)
    np.testing.assert_allclose(rig.driver.positions_mm(), [1.5, 2.5, 3.5, 4.5])
    # Table 5.1: the true positions differ from the counted ones by about the move error.
    true = rig.twin.physics.positions_mm(rig.clock.now_s())
    assert np.all(np.abs(true - [1.5, 2.5, 3.5, 4.5]) < 1.5)


def test_move_without_wait_reports_run_then_idle(manual_rig):
    rig = manual_rig
    rig.driver.unlock()
    rig.driver.move_to_mm([100, 100, 100, 100], feed_mm_min=3000)
    assert rig.driver.status().state == "Run"
    rig.clock.advance_s(10.0)
    status = rig.driver.wait_idle(5.0)
    assert status.is_idle
    np.testing.assert_allclose(status.positions_mm, 100.0)


@pytest.mark.parametrize("targets, match", [
    ({1: 160.5}, r"axis Y \(arm 2\): target 160.500 mm is outside the travel \[0, 160\]"),
    ([0, 0, -1, 0], r"axis Z \(arm 3\).*outside"),
    ({3: math.nan}, r"axis A \(arm 4\): target nan is not finite"),
    ([1, 2, 3], r"expected 4 values"),
    (np.zeros((2, 2)), r"expected 4 values"),
    ({4: 1.0}, r"axis 4 is not an index"),
])
def test_targets_are_checked_before_anything_is_sent(rig, targets, match):
    rig.driver.home(5.0)
    sent = len(rig.twin.lines_received)
    with pytest.raises(TravelLimitError, match=match):
        rig.driver.move_to_mm(targets, feed_mm_min=1000)
    with pytest.raises(TravelLimitError, match="feed_mm_min"):
        rig.driver.move_to_mm([1, 1, 1, 1], feed_mm_min=math.inf)
    assert len(rig.twin.lines_received) == sent


def test_soft_limit_alarm_2_when_the_controller_travel_is_shorter():
    # The driver believes in 200 mm of travel, the controller ($130) in 160: the controller refuses.
    rig = open_rig(travel_max_mm=200.0)
    try:
        rig.driver.home(5.0)
        with pytest.raises(LinearAlarmError, match=r"ALARM:2, soft limit") as caught:
            rig.driver.move_to_mm({0: 180.0}, feed_mm_min=3000)
        assert caught.value.code == 2
        assert rig.driver.needs_reset and rig.driver.state == "Alarm"
        np.testing.assert_allclose(rig.driver.positions_mm(), 0.0)    # position retained
        with pytest.raises(LinearAlarmError, match="soft_reset"):
            rig.driver.unlock()
        status = rig.driver.soft_reset()
        assert status.state == "Alarm" and not status.needs_reset
        rig.driver.unlock()
        assert rig.driver.status().state == "Idle"
    finally:
        rig.close()


def test_hard_limit_alarm_1_when_a_move_runs_into_the_switch():
    # Soft limits off ($20=0) and a driver allowing 200 mm: the arm meets its far switch at 163 mm.
    rig = open_rig(travel_max_mm=200.0, twin_options={"soft_limits": False})
    try:
        rig.driver.home(5.0)
        rig.driver.move_to_mm({1: 190.0}, feed_mm_min=3000)
        with pytest.raises(LinearAlarmError, match=r"ALARM:1, hard limit") as caught:
            rig.driver.wait_idle(5.0)
        assert caught.value.code == 1
        status = rig.driver.status()
        assert status.state == "Alarm" and status.needs_reset and status.limit_pins == (False, True, False, False)
        true_y = rig.twin.physics.positions_mm(rig.clock.now_s())[1]
        assert true_y == pytest.approx(163.0, abs=0.01)      # stopped on the switch, not at 190
        with pytest.raises(LinearAlarmError, match="soft_reset"):
            rig.driver.move_to_mm({1: 100.0}, feed_mm_min=1000)
        rig.driver.soft_reset()
        rig.driver.unlock()
        rig.driver.move_to_mm({1: 100.0}, feed_mm_min=3000, wait=True)   # back off the switch
        assert rig.driver.status().limit_pins == (False,) * 4
    finally:
        rig.close()


def test_unlock_without_homing_keeps_the_power_up_offset(rig):
    rig.driver.unlock()
    assert rig.driver.status().state == "Idle"
    rig.driver.move_to_mm({0: 10.0}, feed_mm_min=3000, wait=True)
    # The controller counts 10 mm from wherever it powered up (40 mm from home in the default physics).
    assert rig.twin.physics.positions_mm(rig.clock.now_s())[0] == pytest.approx(50.0, abs=1.0)


def test_feed_hold_and_resume_mid_move(manual_rig):
    rig = manual_rig
    rig.driver.unlock()
    rig.driver.move_to_mm({0: 100.0}, feed_mm_min=1200)      # 20 mm/s
    rig.advance(1.0)
    rig.driver.feed_hold()
    rig.settle()                                            # the twin has the hold byte
    held = rig.driver.status()
    assert held.state == "Hold" and held.substate == 1      # decelerating
    rig.advance(1.0)
    stopped = rig.driver.status()
    assert stopped.state == "Hold" and stopped.substate == 0
    assert 10.0 < stopped.positions_mm[0] < 30.0
    rig.advance(1.0)
    np.testing.assert_allclose(rig.driver.positions_mm(), stopped.positions_mm)   # holds still
    rig.driver.resume()
    rig.settle()                                            # the twin has the cycle-start byte
    assert rig.driver.status().state == "Run"
    rig.advance(10.0)
    final = rig.driver.status()
    assert final.state == "Idle"
    assert final.positions_mm[0] == pytest.approx(100.0)


def test_soft_reset_mid_move_gives_alarm_3_and_keeps_state_true(manual_rig):
    rig = manual_rig
    rig.driver.unlock()
    rig.driver.move_to_mm({2: 100.0}, feed_mm_min=1200)
    rig.advance(1.0)
    status = rig.driver.soft_reset()
    assert status.state == "Alarm" and status.alarm_code == 3
    assert rig.driver.state == "Alarm"
    z = status.positions_mm[2]
    rig.advance(5.0)
    assert rig.driver.positions_mm()[2] == pytest.approx(z)     # stopped at once, stays
    with pytest.raises(LinearAlarmError):
        rig.driver.move_to_mm({2: 10.0}, feed_mm_min=1000)


def test_soft_reset_while_idle_is_no_alarm(rig):
    rig.driver.home(5.0)
    status = rig.driver.soft_reset()
    assert status.state == "Idle" and status.alarm_code is None


def test_reset_during_homing_is_alarm_6(manual_rig):
    rig = manual_rig
    rig.driver.home_timeout_s = 0.05
    with pytest.raises(Exception):
        rig.driver.home()          # the clock does not move: the cycle cannot finish
    status = rig.driver.soft_reset()
    assert status.alarm_code == 6


def test_alarm_pushed_while_nobody_asks_is_noticed(rig):
    rig.driver.home(5.0)
    rig.twin.inject_fault("limit_hit", axis=3)
    wait_for(lambda: rig.port.in_waiting, DEADLINE_S, "the pushed ALARM:1 to reach the driver's port")
    assert rig.driver.status().state == "Alarm"
    assert rig.driver.alarm_code == 1 and rig.driver.needs_reset


def test_error_codes_become_command_errors(rig):
    rig.driver.home(5.0)
    with pytest.raises(LinearCommandError, match=r"error:20, unsupported") as caught:
        rig.driver._command("G2 X1", timeout_s=0.2, idempotent=False, what="arc")
    assert caught.value.code == 20
    assert rig.driver.status().state == "Idle"     # a refused line changes nothing


def test_commands_need_a_connection():
    rig = open_rig(connect=False)
    try:
        with pytest.raises(DeviceNotConnectedError, match="linear-test"):
            rig.driver.status()
        rig.driver.connect()
        assert rig.driver.is_connected
        rig.driver.disconnect()
        with pytest.raises(DeviceNotConnectedError):
            rig.driver.move_to_mm([0, 0, 0, 0], feed_mm_min=100)
    finally:
        rig.endpoint.stop()


def test_config_builds_a_driver_on_the_twin_port():
    rig = open_rig(connect=False)
    try:
        config = config_from_table("linear", {"type": "grbl", "port": rig.endpoint.url, "status_timeout_s": 0.2},
                                   where="devices.linear")
        with config.build() as axes:
            assert axes.status().state == "Alarm"
            axes.home(5.0)
            assert axes.status().state == "Idle"
        with pytest.raises(Exception, match="devices.linear: unknown key"):
            config_from_table("linear", {"type": "grbl", "port": "x", "baud": 9600}, where="devices.linear")
    finally:
        rig.endpoint.stop()


def test_realtime_bytes_do_not_wait_behind_a_pending_homing(manual_rig):
    rig = manual_rig
    failures = []

    def homing():
        try:
            rig.driver.home(5.0)      # the manual clock stands still: the cycle never ends by itself
        except LinearAlarmError as error:
            failures.append(error)

    worker = threading.Thread(target=homing)
    worker.start()
    deadline = time.monotonic() + 2.0
    while rig.twin.state != "Home" and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rig.twin.state == "Home"
    started = time.monotonic()
    status = rig.driver.soft_reset()
    assert time.monotonic() - started < rig.driver.reset_timeout_s + 1.0  # not behind the homing's 5 s
    worker.join(2.0)
    assert status.state == "Alarm" and status.alarm_code == 6
    assert failures and failures[0].code == 6 and "homing all axes failed" in str(failures[0])


@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4, max_size=4))
def test_any_target_outside_travel_or_not_finite_is_refused_before_the_wire(values):
    rig = _shared_homed_rig()
    sent = len(rig.twin.lines_received)
    bad = [i for i, v in enumerate(values) if not (math.isfinite(v) and 0.0 <= v <= 160.0)]
    if bad:
        with pytest.raises(TravelLimitError, match=r"axis [XYZA] \(arm [1-4]\)"):
            rig.driver.move_to_mm(values, feed_mm_min=3000)
        assert len(rig.twin.lines_received) == sent
    else:
        rig.driver.move_to_mm(values, feed_mm_min=3000)
        assert rig.twin.lines_received[-1].startswith("G90G1X")


_RIG = []


def _shared_homed_rig():
    if not _RIG:
        rig = open_rig(clock=RealTimeClock(speed=1000.0))
        rig.driver.home(5.0)
        _RIG.append(rig)
    return _RIG[0]


def teardown_module(module):
    for rig in _RIG:
        rig.close()
