"""Circular (conveyor) tracking: TRACK ON/OFF grammar, and the twin + driver over a real pty.

The twin runs on a ManualClock, so simulated time moves only when a test advances it: the
fake platform encoder is a plain function of that clock, and every figure below is exact.
Physics without Table 5.4's per-move error, so poses can be compared to 1e-6 mm.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from core.frames import transform_from_xyz_rpy
from drivers.errors import DeviceTimeoutError
from drivers.robot import (
    RobotBusyError,
    RobotFaultError,
    RobotMoveError,
    RobotTrackingError,
    RobotWorkspaceError,
    T_robot_tracking,
)
from drivers.robot_line import protocol as p
from drivers.robot_line.driver import RobotLineDriver
from drivers.sim.clock import ManualClock
from drivers.sim.robot_physics import DEFAULT_T_ROBOT_FLANGE_HOME, RobotPhysics, RobotPhysicsParams, TrackingRefused
from drivers.sim.robot_physics import ENCODER_RATE_WINDOW_S
from drivers.sim.robot_twin import RobotTwin
from drivers.sim.transport import TwinEndpoint
from tests.drivers.robot_rig import robot_rig
from tests.waiting import wait_for

HOME = DEFAULT_T_ROBOT_FLANGE_HOME
CENTRE = (3000.0, 0.0)                 # the platform's axis, 2200 mm ahead of the home pose
RADIUS_MM = CENTRE[0] - HOME[0, 3]     # the home flange's distance from the axis
STALL_SPEED_MM_S = 100.0               # 0.1 m/s at the flange's radius
OMEGA = STALL_SPEED_MM_S / RADIUS_MM   # rad/s
THETA_OFFSET = 0.7                     # the encoder's reading is absolute, not zero at TRACK ON
ACCEL, STOP_DECEL, ESTOP_DECEL = 1000.0, 2000.0, 5000.0
SYNC_S = (1.0 + math.sqrt(2.0)) * STALL_SPEED_MM_S / ACCEL   # documented: 0.2414 s at 0.1 m/s
WORST_LAG_MM = STALL_SPEED_MM_S ** 2 / (2.0 * ACCEL)         # documented: 5.0 mm


def encoder(t_s: float) -> float:
    return THETA_OFFSET + OMEGA * t_s


def T_robot_C(theta_rel: float, centre=CENTRE) -> np.ndarray:
    """Trans(c)·Rz(θ)·Trans(−c), built independently of the physics."""
    c = np.array([centre[0], centre[1], 0.0])
    T = np.eye(4)
    T[:3, :3] = [[math.cos(theta_rel), -math.sin(theta_rel), 0], [math.sin(theta_rel), math.cos(theta_rel), 0], [0, 0, 1]]
    T[:3, 3] = c - T[:3, :3] @ c
    return T


class Rig:
    def __init__(self, twin: RobotTwin, driver: RobotLineDriver, clock: ManualClock) -> None:
        self.twin, self.driver, self.clock = twin, driver, clock
        self.polls = 0   # the endpoint's poll() calls of the twin so far, counted by a wrapper on the instance
        inner_poll = twin.poll

        def poll() -> bytes:
            self.polls += 1
            return inner_poll()

        twin.poll = poll

    @property
    def physics(self) -> RobotPhysics:
        return self.twin.physics

    def advance(self, dt_s: float, *, settle: bool = True) -> None:
        """Advance simulated time, then (settle) wait until the endpoint's poll loop has acted on it (no
        request sent): two more polls begun means one whole poll began after the advance and wrote its output."""
        self.clock.advance_s(dt_s)
        if settle:
            target = self.polls + 2
            wait_for(lambda: self.polls >= target, 10.0, "two more polls of the twin after a clock advance")

    def wait_for_fault(self, timeout_s: float = 10.0) -> str:
        """The twin's fault once its poll loop (not a request) has found it."""
        return wait_for(lambda: self.twin._fault, timeout_s, "the twin's poll loop to find a fault")

    def true_xyz(self) -> np.ndarray:
        return self.physics.flange_pose(self.clock.now_s())[:3, 3]


@contextlib.contextmanager
def tracking_rig(*, with_encoder: bool = True, start_s: float = 10.0):
    clock = ManualClock(start_s)
    params = RobotPhysicsParams(error_mean_mm=(0.0, 0.0, 0.0), error_sigma_mm=(0.0, 0.0, 0.0))
    physics = RobotPhysics(seed=0, params=params)
    if with_encoder:
        physics.attach_platform_encoder(encoder)
    twin = RobotTwin(physics, clock)
    endpoint = TwinEndpoint(twin, listen="pty")
    port = serial.serial_for_url(endpoint.start(), baudrate=115200, timeout=0.02)
    driver = RobotLineDriver(port, name="robot", timeout_s=0.2, retries=1, heartbeat_s=0.2)
    driver.time_source = clock.now_s
    try:
        driver.connect()
        yield Rig(twin, driver, clock)
    finally:
        driver.disconnect()
        if port.is_open:
            port.close()
        endpoint.stop()


def start_synced(rig: Rig) -> float:
    t_on = rig.driver.start_tracking(CENTRE, wait_synced=False)
    assert rig.driver.tracking_state()[0] == "SYNC"
    rig.advance(SYNC_S + 0.01)
    assert rig.driver.tracking_state()[0] == "ON"
    return t_on


# -- grammar -------------------------------------------------------------------------------

finite = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False)


@given(finite, finite)
def test_track_on_round_trips_to_the_printed_precision(cx, cy):
    line = p.format_request(p.TrackOn((cx, cy)))
    assert line.startswith(b"TRACK ON ") and line.endswith(b"\r\n")
    parsed = p.parse_request(line[:-2])
    assert isinstance(parsed, p.TrackOn)
    # half the last printed digit (3 decimals), plus the float error of the subtraction: 0.0625 prints as
    # 0.062 (round half to even) and 0.0625 - 0.062 is 0.0005000000000000004 in binary floating point
    assert all(abs(a - b) <= 0.0005 + 1e-9 for a, b in zip(parsed.centre_xy_mm, (cx, cy)))


def test_track_lines_are_the_documented_text_and_refusals_name_the_problem():
    assert p.format_request(p.TrackOn((3000.0, -12.5))) == b"TRACK ON 3000.000 -12.500\r\n"
    assert p.format_request(p.TrackOff()) == b"TRACK OFF\r\n"
    assert p.parse_request(b"track off") == p.TrackOff()
    for bad, code in ((b"TRACK", "SYNTAX"), (b"TRACK ON 1", "SYNTAX"), (b"TRACK OFF 1", "SYNTAX"),
                      (b"TRACK SIDEWAYS", "SYNTAX"), (b"TRACK ON nan 0", "RANGE"), (b"TRACK ON 0 inf", "RANGE"),
                      (b"TRACK ON x 0", "RANGE")):
        with pytest.raises(p.ProtocolSyntaxError) as caught:
            p.parse_request(bad)
        assert caught.value.code == code, bad
    with pytest.raises(ValueError, match="not finite"):
        p.format_request(p.TrackOn((math.nan, 0.0)))


def test_status_with_tracking_round_trips_and_the_old_form_stays_when_off():
    on = p.StateReply("MOVING", 4, None, "ON", -1.2345, 40.0001)
    line = p.format_reply(on)
    assert line == b"STATE MOVING 4 - ON -1.2345 40.0001\r\n"
    assert p.parse_reply(line[:-2]) == on
    off = p.StateReply("IDLE", 3, None)
    assert p.format_reply(off) == b"STATE IDLE 3 -\r\n"  # what drivers without tracking parse
    assert p.parse_reply(b"STATE IDLE 3 -") == off and off.tracking == "OFF"
    assert p.parse_reply(b"STATE FAULT 3 WORKSPACE STOP 2.0000 3.0000").tracking == "STOP"
    with pytest.raises(p.ProtocolSyntaxError):
        p.parse_reply(b"STATE IDLE 3 - DRIFT 0.0 0.0")
    with pytest.raises(p.ProtocolSyntaxError):
        p.parse_reply(b"STATE IDLE 3 - ON nan 0.0")


# -- refusals -------------------------------------------------------------------------------


def test_no_encoder_is_refused_with_a_clear_code_and_text():
    with tracking_rig(with_encoder=False) as rig:
        with pytest.raises(RobotTrackingError, match="RANGE no platform encoder"):
            rig.driver.start_tracking(CENTRE)
        assert rig.driver.tracking_state() == ("OFF", 0.0)
        # the raw controller reply, as documented
        assert rig.twin.data_received(b"TRACK ON 3000 0\r\n") == b"ERR RANGE no platform encoder\r\n"


def test_bad_centres_are_refused_before_sending_and_non_finite_by_the_controller():
    with tracking_rig() as rig:
        for bad in ((math.nan, 0.0), (1.0, math.inf), (1.0, 2.0, 3.0), "3000,0", None):
            with pytest.raises(ValueError, match="centre_xy_mm"):
                rig.driver.start_tracking(bad)
        assert not any(line.startswith(b"TRACK") for _, line in rig.twin.received)
        assert rig.twin.data_received(b"TRACK ON nan 0\r\n").startswith(b"ERR RANGE")


def test_track_on_while_moving_is_busy_and_moves_while_synchronising_are_busy():
    with tracking_rig() as rig:
        move_id = rig.driver.move_linear(((900.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=100.0)
        with pytest.raises(RobotBusyError):
            rig.driver.start_tracking(CENTRE)  # the driver's own check
        with pytest.raises(RobotBusyError, match="BUSY move"):
            rig.driver._request(p.TrackOn(CENTRE), lambda r: isinstance(r, p.Ok), what="TRACK ON")  # the controller's
        rig.advance(2.0)
        rig.driver.wait_done(move_id, timeout_s=1.0)
        rig.driver.start_tracking(CENTRE, wait_synced=False)
        with pytest.raises(RobotBusyError, match="synchronising"):
            rig.driver.move_linear(((900.0, 10.0, 600.0), (0.0, 0.0, 0.0)), speed=100.0)
        with pytest.raises(RobotBusyError, match="another centre"):
            rig.driver.start_tracking((2500.0, 0.0), wait_synced=False)


def test_a_resent_track_on_is_acknowledged_without_re_zeroing_frame_c():
    with tracking_rig() as rig:
        start_synced(rig)
        rig.advance(0.5)
        angle_before = rig.driver.tracking_state()[1]
        rig.twin.inject_garbage(1)  # the OK is lost on the line; the driver resends TRACK ON
        rig.driver.start_tracking(CENTRE, wait_synced=False)
        assert sum(line.startswith(b"TRACK ON") for _, line in rig.twin.received) == 3
        state, angle = rig.driver.tracking_state()
        assert state == "ON" and angle == pytest.approx(angle_before, abs=2e-6) and angle > 0.0


# -- waiting for sync -------------------------------------------------------------------------


def test_start_tracking_waits_for_sync_on_a_running_clock():
    with robot_rig() as rig:  # the shared rig: RealTimeClock at 10×
        rig.physics.attach_platform_encoder(encoder)
        started = time.monotonic()
        rig.driver.start_tracking(CENTRE)  # wait_synced=True
        waited = time.monotonic() - started
        assert rig.driver.tracking_state()[0] == "ON"
        assert SYNC_S / 10.0 * 0.9 < waited < 3.0  # the sync's 0.24 s of clock time, polled, not skipped
        rig.driver.stop_tracking()  # wait=True: returns at rest, robot frame
        assert rig.driver.tracking_state()[0] == "OFF" and rig.driver.refresh_status() == "IDLE"


def test_start_tracking_times_out_or_raises_when_sync_never_completes():
    with tracking_rig() as rig:  # the ManualClock never moves: SYNC forever
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="tracking ON"):
            rig.driver.start_tracking(CENTRE, timeout_s=0.2)
        assert time.monotonic() - started < 0.2 + 3.0  # bounded by its timeout (plus slack), not hung
    with tracking_rig() as rig:
        threading.Timer(0.05, rig.twin.inject_fault, args=("SERVO",)).start()
        with pytest.raises(RobotFaultError, match="SERVO"):
            rig.driver.start_tracking(CENTRE, timeout_s=2.0)


# -- following ------------------------------------------------------------------------------


def test_after_sync_the_true_pose_is_the_rotated_frame_applied_to_P_C_and_getpose_reports_C():
    with tracking_rig() as rig:
        t_on = rig.driver.start_tracking(CENTRE, wait_synced=False)
        assert t_on == rig.clock.now_s()  # the driver's time source is the clock here
        theta0 = encoder(t_on)
        status = rig.driver.tracking_status()
        assert status.encoder_rad - status.angle_rad == pytest.approx(theta0, abs=2e-6)  # θ0 from STATUS
        rig.advance(SYNC_S + 0.001)
        P_C = HOME
        for _ in range(20):
            rig.advance(0.137, settle=False)
            t = rig.clock.now_s()
            expected = T_robot_C(encoder(t) - theta0) @ P_C
            np.testing.assert_allclose(rig.physics.flange_pose(t), expected, atol=1e-6)
        np.testing.assert_allclose(rig.driver.pose(), P_C, atol=1e-3)  # GETPOSE: frame C
        state, angle = rig.driver.tracking_state()
        assert state == "ON" and angle == pytest.approx(encoder(rig.clock.now_s()) - theta0, abs=2e-6)
        assert math.degrees(angle) > 7.0  # the platform has really turned (the true y moved by ~300 mm)


def test_a_movel_in_C_ends_at_the_C_target_carried_by_the_platform():
    with tracking_rig() as rig:
        t_on = start_synced(rig)
        theta0 = encoder(t_on)
        goal_C = transform_from_xyz_rpy([950.0, 40.0, 560.0], [0.0, 0.0, math.radians(15.0)])
        move_id = rig.driver.move_linear(goal_C, speed=200.0)
        rig.advance(2.0)
        rig.driver.wait_done(move_id, timeout_s=1.0)
        np.testing.assert_allclose(rig.driver.pose(), goal_C, atol=1e-3)
        for _ in range(3):
            rig.advance(0.25, settle=False)
            t = rig.clock.now_s()
            np.testing.assert_allclose(rig.physics.flange_pose(t), T_robot_C(encoder(t) - theta0) @ goal_C, atol=1e-6)
        # orientation turns with the platform: yaw in the robot frame = 15° + θ − θ0
        R = rig.physics.flange_pose(rig.clock.now_s())[:3, :3]
        assert math.degrees(math.atan2(R[1, 0], R[0, 0])) == pytest.approx(
            15.0 + math.degrees(encoder(rig.clock.now_s()) - theta0), abs=1e-6)


def test_sync_lag_and_acceleration_stay_within_the_documented_bounds():
    with tracking_rig() as rig:
        t_on = rig.driver.start_tracking(CENTRE, wait_synced=False)
        theta0 = encoder(t_on)
        dt, lags, positions = 0.001, [], []
        for k in range(int(0.4 / dt)):
            if k:
                rig.clock.advance_s(dt)
            t = rig.clock.now_s()
            fixed_in_C = (T_robot_C(encoder(t) - theta0) @ HOME)[:3, 3]
            true = rig.physics.flange_pose(t)[:3, 3]
            lags.append(float(np.linalg.norm(true - fixed_in_C)))
            positions.append(true)
            if t < t_on + SYNC_S - 1e-9:
                assert rig.physics.tracking_state(t) == "SYNC"
            elif t > t_on + SYNC_S + 1e-9:
                assert rig.physics.tracking_state(t) == "ON"
        assert max(lags) == pytest.approx(WORST_LAG_MM, rel=0.01)  # v²/2A
        assert max(lags[int((SYNC_S + 0.002) / dt):]) < 1e-6      # synchronised: no lag left
        accel = np.linalg.norm(np.diff(np.asarray(positions), 2, axis=0), axis=1) / dt ** 2
        assert accel.max() < ACCEL * 1.02                          # the controller's limit (+ finite-difference slack)
        speed = np.linalg.norm(np.diff(np.asarray(positions), axis=0), axis=1) / dt
        assert speed[0] < 1.5 and speed[-1] == pytest.approx(STALL_SPEED_MM_S, rel=1e-3)  # from rest to the stall


def test_track_off_coasts_to_rest_in_the_robot_frame_and_getpose_is_robot_frame_again():
    with tracking_rig() as rig:
        start_synced(rig)
        rig.advance(0.3)
        before = rig.true_xyz()
        rig.driver.stop_tracking(wait=False)
        assert rig.driver.refresh_status() == "MOVING"
        assert rig.driver.tracking_state()[0] == "STOP"
        with pytest.raises(RobotBusyError, match="decelerating"):
            rig.driver.move_linear(((900.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=100.0)
        assert not rig.driver.is_moving  # the coast is not a move: no move id was revived
        rig.advance(0.2)
        rest = rig.true_xyz()
        coast_mm = float(np.linalg.norm(rest - before))
        assert coast_mm == pytest.approx(STALL_SPEED_MM_S ** 2 / (2 * STOP_DECEL), rel=0.02)  # 2.5 mm
        rig.advance(1.0)
        np.testing.assert_allclose(rig.true_xyz(), rest, atol=1e-9)  # at rest in the robot frame
        rig.driver.stop_tracking(wait=True)  # already OFF: returns at once
        assert rig.driver.tracking_state() == ("OFF", 0.0) and rig.driver.refresh_status() == "IDLE"
        np.testing.assert_allclose(rig.driver.pose()[:3, 3], rest, atol=1e-3)  # GETPOSE: robot frame
        rig.driver.move_linear(((900.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=100.0)  # robot-frame moves again
        rig.advance(3.0)
        np.testing.assert_allclose(rig.true_xyz(), [900.0, 0.0, 600.0], atol=1e-6)


def test_track_off_during_a_move_is_busy():
    with tracking_rig() as rig:
        start_synced(rig)
        rig.driver.move_linear(((900.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=50.0)
        with pytest.raises(RobotBusyError):
            rig.driver.stop_tracking()
        with pytest.raises(RobotBusyError, match="BUSY move"):
            rig.driver._request(p.TrackOff(), lambda r: isinstance(r, p.Ok), what="TRACK OFF")


def test_estop_while_tracking_brings_the_arm_to_rest_in_the_robot_frame():
    with tracking_rig() as rig:
        start_synced(rig)
        move_id = rig.driver.move_linear(((1100.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=200.0)
        rig.advance(0.5)
        rig.physics.set_input("estop", True)
        rig.advance(0.0)
        rig.advance(0.5)
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=1.0)
        assert caught.value.code == "ESTOP"
        rest = rig.true_xyz()
        rig.advance(2.0)
        np.testing.assert_allclose(rig.true_xyz(), rest, atol=1e-9)
        assert rig.driver.tracking_state()[0] == "OFF"
        np.testing.assert_allclose(rig.driver.pose()[:3, 3], rest, atol=1e-3)
        assert rig.driver.refresh_status() == "ESTOP"


def test_stop_while_tracking_brakes_the_move_in_C_and_keeps_following():
    with tracking_rig() as rig:
        start_synced(rig)
        move_id = rig.driver.move_linear(((1100.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=200.0)
        rig.advance(0.5)
        rig.driver.stop()
        rig.advance(0.5)
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=1.0)
        assert caught.value.code == "STOPPED"
        assert rig.driver.tracking_state()[0] == "ON"
        held_C = rig.driver.pose()[:3, 3]
        moved_robot = rig.true_xyz()
        rig.advance(2.0)
        # still in C (relative to the platform), moving in the robot frame with the platform
        np.testing.assert_allclose(rig.driver.pose()[:3, 3], held_C, atol=1e-9)
        assert np.linalg.norm(rig.true_xyz() - moved_robot) > 1.0
        assert rig.driver.refresh_status() == "IDLE"
        rig.driver.stop_tracking(wait=False)
        rig.advance(0.2)   # the coast from the platform's velocity (≈ 0.05 s)
        rest = rig.true_xyz()
        rig.advance(1.0)
        np.testing.assert_allclose(rig.true_xyz(), rest, atol=1e-9)
        assert rig.driver.tracking_state()[0] == "OFF"


def test_stop_while_tracking_without_a_move_keeps_following():
    with tracking_rig() as rig:
        start_synced(rig)
        before = rig.true_xyz()
        rig.driver.stop()
        rig.advance(1.0)
        assert np.linalg.norm(rig.true_xyz() - before) > 1.0   # carried by the platform
        assert rig.driver.tracking_state()[0] == "ON" and rig.driver.refresh_status() == "IDLE"


# -- safety ---------------------------------------------------------------------------------


def test_a_C_target_that_the_platform_has_carried_outside_is_refused_by_the_controller():
    with tracking_rig() as rig:
        start_synced(rig)
        rig.advance(9.0)  # θ − θ0 ≈ 0.41 rad: a C point at y = −1100 is now at y ≈ −1650 in the robot frame
        goal_C = ((1400.0, -1100.0, 600.0), (0.0, 0.0, 0.0))  # inside the driver's box as given (C)
        rig.driver.check_pose(goal_C)
        with pytest.raises(RobotWorkspaceError, match="WORKSPACE.*mapped with the platform"):
            rig.driver.move_linear(goal_C, speed=100.0)


def test_the_platform_carrying_the_arm_out_faults_with_workspace_at_the_crossing_in_clock_time():
    with tracking_rig() as rig:
        start_synced(rig)
        move_id = rig.driver.move_linear(((800.0, 0.0, 620.0), (0.0, 0.0, 0.0)), speed=1.0)  # a 20 s crawl in C
        # the home flange crosses y_min = −1300 mm after ≈ 0.66 rad ≈ 14.5 s of platform; jump 40 s at once:
        # no request arrives meanwhile, the endpoint's poll finds the crossing in clock time
        rig.advance(40.0, settle=False)
        assert rig.wait_for_fault() == "WORKSPACE"
        with pytest.raises(RobotMoveError) as caught:
            rig.driver.wait_done(move_id, timeout_s=1.0)
        assert caught.value.code == "WORKSPACE"
        y_limit = rig.physics.params.workspace.y_min_mm
        overshoot = y_limit - rig.true_xyz()[1]
        assert 0.0 < overshoot < STALL_SPEED_MM_S ** 2 / (2 * ESTOP_DECEL) + 0.2  # stopped hard at the crossing
        rest = rig.true_xyz()
        rig.advance(5.0)
        np.testing.assert_allclose(rig.true_xyz(), rest, atol=1e-9)
        assert rig.driver.refresh_status() == "FAULT"
        reply = rig.twin.data_received(b"STATUS\r\n")
        assert reply == f"STATE FAULT {move_id} WORKSPACE\r\n".encode()
        with pytest.raises(RobotFaultError):
            rig.driver.move_linear(((800.0, 0.0, 600.0), (0.0, 0.0, 0.0)), speed=100.0)
        rig.driver.reset()
        assert rig.driver.refresh_status() == "IDLE"


def test_an_encoder_jump_faults_instead_of_jumping_the_arm():
    jump = {"at": math.inf}

    def jumpy(t_s: float) -> float:
        return encoder(t_s) + (0.5 if t_s >= jump["at"] else 0.0)

    with tracking_rig() as rig:
        rig.physics.attach_platform_encoder(jumpy)
        start_synced(rig)
        jump["at"] = rig.clock.now_s() + 0.1
        before = rig.true_xyz()
        rig.advance(1.0, settle=False)
        assert rig.wait_for_fault() == "ENCODER"
        assert float(np.linalg.norm(rig.true_xyz() - before)) < 20.0  # never the 0.5 rad (≈ 1 m) jump
        assert rig.driver.tracking_state()[0] == "OFF"


# -- the physics alone (no protocol): the sync model for other platform motions ----------------


def exact_physics(angle_rad_of_t=None) -> RobotPhysics:
    physics = RobotPhysics(seed=0, params=RobotPhysicsParams(error_mean_mm=(0.0, 0.0, 0.0),
                                                             error_sigma_mm=(0.0, 0.0, 0.0)))
    if angle_rad_of_t is not None:
        physics.attach_platform_encoder(angle_rad_of_t)
    return physics


def test_physics_refuses_tracking_without_encoder_while_moving_and_for_a_bad_centre():
    with pytest.raises(TrackingRefused, match="no platform encoder"):
        exact_physics().start_tracking(0.0, CENTRE)
    physics = exact_physics(encoder)
    physics.start_move(0.0, transform_from_xyz_rpy([900.0, 0.0, 600.0], [0.0, 0.0, 0.0]), 100.0)
    with pytest.raises(TrackingRefused, match="moving"):
        physics.start_tracking(0.5, CENTRE)
    with pytest.raises(TrackingRefused, match="centre_xy_mm"):
        physics.start_tracking(5.0, (math.nan, 0.0))


@given(st.floats(min_value=-0.1, max_value=0.1).filter(lambda w: abs(w) > 1e-4),
       st.floats(min_value=-0.002, max_value=0.002))
def test_sync_ends_exactly_on_the_platform_for_any_rate_and_a_turning_up_platform(omega, beta):
    """θ(t) = ω t + β t² (speeding up or slowing down, either direction): after the documented sync
    time φ = θ − θ0 exactly, and the lag never exceeds the constant-rate bound by more than β's share."""
    physics = exact_physics(lambda t: omega * t + beta * t * t)
    t_on = 2.0
    sync_s = physics.start_tracking(t_on, CENTRE)
    r = RADIUS_MM
    # the flange's speed on the platform at TRACK ON, as the controller estimates it (encoder over 1 ms)
    v = abs(omega + beta * (2.0 * t_on - ENCODER_RATE_WINDOW_S)) * r
    assert sync_s == pytest.approx((1.0 + math.sqrt(2.0)) * v / ACCEL, rel=1e-3, abs=1e-6)
    theta0 = omega * t_on + beta * t_on ** 2
    for t in np.linspace(t_on + sync_s, t_on + sync_s + 1.0, 7):
        expected = T_robot_C(omega * t + beta * t * t - theta0) @ HOME
        np.testing.assert_allclose(physics.flange_pose(t), expected, atol=1e-6)
    worst = max(float(np.linalg.norm(physics.flange_pose(t)[:3, 3]
                                     - (T_robot_C(omega * t + beta * t * t - theta0) @ HOME)[:3, 3]))
                for t in np.linspace(t_on, t_on + sync_s, 50))
    assert worst <= v * v / (2.0 * ACCEL) + 2.0 * abs(beta) * r * sync_s ** 2 + 1e-6


def test_an_estop_during_a_track_off_coast_brakes_harder():
    soft, hard = exact_physics(encoder), exact_physics(encoder)
    for physics in (soft, hard):
        physics.start_tracking(0.0, CENTRE)
        physics.stop_tracking(1.0)
    hard.stop(1.01, deceleration_mm_s2=ESTOP_DECEL)
    def coast(physics):
        return float(np.linalg.norm(physics.flange_pose(3.0)[:3, 3] - physics.flange_pose(1.0)[:3, 3]))
    assert coast(soft) == pytest.approx(STALL_SPEED_MM_S ** 2 / (2 * STOP_DECEL), rel=0.01)
    # 10 ms at 2000 mm/s² (100 → 80 mm/s, 0.9 mm), then 80²/(2·5000) = 0.64 mm at the E-stop's rate
    assert coast(hard) == pytest.approx(0.9 + 0.64, rel=0.01)
    assert not hard.is_moving(1.01 + 0.1) and hard.tracking_state(1.2) == "OFF"


def test_the_drivers_frame_helper_is_the_controllers_frame():
    physics = exact_physics(encoder)
    physics.start_tracking(0.0, CENTRE)
    t = 3.0
    np.testing.assert_allclose(physics.tracking_frame(t), T_robot_tracking(CENTRE, physics.platform_angle_rad(t)),
                               atol=1e-12)
    np.testing.assert_allclose(T_robot_tracking(CENTRE, 0.3), T_robot_C(0.3), atol=1e-12)
    with pytest.raises(ValueError, match="centre_xy_mm"):
        T_robot_tracking((1.0, math.nan), 0.0)
    with pytest.raises(ValueError, match="angle_rad"):
        T_robot_tracking(CENTRE, math.inf)


# -- the platform encoder, tracking or not (the console's rotary prediction reads it) ----------------

@given(st.floats(-1e4, 1e4, allow_nan=False), st.floats(-100.0, 100.0, allow_nan=False))
def test_encoder_reply_round_trips_to_the_printed_precision(angle_deg, rate_deg_s):
    line = p.format_reply(p.EncoderReply(angle_deg, rate_deg_s))
    assert line.startswith(b"ENC ") and line.endswith(p.EOL)
    back = p.parse_reply(line[:-2])
    assert back.angle_deg == pytest.approx(angle_deg, abs=1e-6) and back.rate_deg_s == pytest.approx(rate_deg_s, abs=1e-6)
    assert p.parse_request(b"ENCODER") == p.Encoder() and p.format_request(p.Encoder()) == b"ENCODER\r\n"
    with pytest.raises(p.ProtocolSyntaxError):
        p.parse_reply(b"ENC 1.0 nan")


def test_the_encoder_is_read_at_rest_and_while_tracking_and_refused_without_one():
    with tracking_rig() as rig:
        reading = rig.driver.platform_encoder()           # tracking OFF: still read
        assert reading.angle_rad == pytest.approx(encoder(rig.clock.now_s()), abs=1e-7)
        assert reading.rate_rad_s == pytest.approx(OMEGA, rel=1e-5)
        start_synced(rig)
        rig.advance(0.5)
        reading = rig.driver.platform_encoder()
        assert reading.angle_rad == pytest.approx(encoder(rig.clock.now_s()), abs=1e-7)
        assert reading.host_time_s == pytest.approx(rig.clock.now_s())
    with tracking_rig(with_encoder=False) as rig:
        with pytest.raises(RobotTrackingError, match="no platform encoder"):
            rig.driver.platform_encoder()
        assert rig.twin.data_received(b"ENCODER\r\n") == b"ERR RANGE no platform encoder\r\n"
