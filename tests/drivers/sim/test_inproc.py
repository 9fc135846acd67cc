"""The in-process twin link on a virtual clock: real drivers, real bytes, clock-timed, the same run every time."""

from __future__ import annotations

import numpy as np
import pytest
import serial

from core.frames import transform_from_xyz_rpy
from drivers.errors import DeviceTimeoutError
from drivers.lab import build_lab
from drivers.robot_line.driver import RobotLineDriver
from drivers.sim.inproc import InProcessEndpoint
from drivers.sim.robot_twin import make_standalone_twin
from drivers.virtual_clock import VirtualClock
from server.executor.prepare import prepare_lab


def _bring_up_and_move(seed: int) -> list[tuple]:
    """Bring a whole simulated lab up and move the robot; the clock time and readings of each step."""
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=seed)
    log: list[tuple] = []
    with clock.participate("test"):
        with lab:
            prepare_lab(lab)
            log.append(("prepared", clock.now_s(), lab.robot.pose()[:3, 3].round(6).tolist()))
            target = lab.robot.pose().copy()
            target[:3, 3] += [50.0, -20.0, 30.0]
            lab.robot.move_linear(target, speed=200.0, wait=True, timeout_s=30.0)
            log.append(("moved", clock.now_s(), lab.robot.pose()[:3, 3].round(6).tolist()))
            log.append(("servos", clock.now_s(), [round(s.angle_rad(), 9) for s in lab.servos]))
            log.append(("linear", clock.now_s(), lab.linear.positions_mm().round(6).tolist()))
    return log


def test_a_virtual_clock_lab_talks_to_its_twins_in_process():
    clock = VirtualClock()
    lab = build_lab(clock=clock, seed=3)
    try:
        assert lab.endpoints and all(isinstance(e, InProcessEndpoint) for e in lab.endpoints)
        assert lab.robot.port.portstr.startswith("inproc://robot-")
        assert all(s.clock is clock for s in lab.servos) and lab.robot.clock is clock and lab.linear.clock is clock
    finally:
        lab.close()


def test_bring_up_and_a_move_give_the_same_times_and_readings_every_run():
    first = _bring_up_and_move(11)
    assert first == _bring_up_and_move(11)
    prepared_at = first[0][1]
    assert prepared_at > 1.0  # homing takes seconds of clock time (that clock time costs no wall time is
    # tests/drivers/test_virtual_clock.py's claim; how fast this host runs the lab is not a correctness check)
    moved_by = np.subtract(first[1][2], first[0][2])
    np.testing.assert_allclose(moved_by, [50.0, -20.0, 30.0], atol=1.0)  # Table 5.4's error is sub-mm


def test_a_move_ends_when_the_twins_physics_says_plus_the_bytes_time_on_the_wire():
    clock = VirtualClock()
    twin = make_standalone_twin(5, clock)
    endpoint = InProcessEndpoint(twin, clock, name="robot").__enter__()
    try:
        with clock.participate("test"):
            port = serial.serial_for_url(endpoint.url, baudrate=115200, timeout=0.02)
            driver = RobotLineDriver(port, clock=clock)
            with driver:
                start = driver.pose()
                target = start @ transform_from_xyz_rpy([100.0, 0.0, 0.0], [0.0, 0.0, 0.0])
                sent_at = clock.now_s()
                move_id = driver.move_linear(target, speed=100.0, wait=False)
                driver.wait_done(move_id, 10.0)
                done_at = clock.now_s()
                took = done_at - sent_at
                ends = twin.physics.move_end_s()
        # 100 mm at 100 mm/s with the twin's ramps: a little over a second, never a host-dependent amount
        assert 1.0 < took < 1.5
        assert 0.0 <= done_at - ends < 0.006  # the EVT DONE is collected within one poll of clock time
    finally:
        endpoint.stop()


def test_a_silent_twin_times_out_after_exactly_the_drivers_retries_in_clock_time():
    clock = VirtualClock()
    twin = make_standalone_twin(5, clock)
    with InProcessEndpoint(twin, clock, name="robot") as endpoint:
        with clock.participate("test"):
            port = serial.serial_for_url(endpoint.url, baudrate=115200, timeout=0.02)
            driver = RobotLineDriver(port, clock=clock, timeout_s=0.5, retries=2)
            with driver:
                endpoint.drop_requested.set()
                asked = clock.now_s()
                with pytest.raises(DeviceTimeoutError, match="3 attempts of 0.50 s"):
                    driver.refresh_status()
                assert clock.now_s() - asked == pytest.approx(1.5, abs=1e-9)


def test_an_unknown_in_process_port_is_refused_with_its_name():
    with pytest.raises(serial.SerialException, match="inproc://nobody-1"):
        serial.serial_for_url("inproc://nobody-1", baudrate=115200)
