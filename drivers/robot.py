"""The robot arm device kind: an abstract `RobotArm`, its limits and its domain errors.

The arm is the Nachi SC35F of thesis §2.1.2 on its AX controller. Poses are those of the
toolplate centre (frame `flange`) in the robot's own base frame (frame `robot`, the
project's world frame): `T_robot_flange`, mm. The controller is sent a pose and moves there
in a straight line (thesis §2.2.3.3), at a fast or a slow speed ("AX Control Cycle -
fast/slow", thesis Table A.2).

Every implementation shares `move_linear`'s checks, done here BEFORE anything reaches the
wire: the pose must be finite, inside the configured workspace box, and the speed within
limits. A refused pose raises `RobotWorkspaceError` naming the axis and the limit.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import transform_from_xyz_rpy
from core.workspace import Workspace
from core.validation import as_array, as_transform
from drivers.base import Device
from drivers.errors import DeviceError, DeviceFaultError

SpeedArg = Literal["fast", "slow"] | float
PoseArg = ArrayLike | tuple[ArrayLike, ArrayLike]

AXES = ("x", "y", "z")
MIN_SPEED_MM_S = 1.0  # slower than this is a mistake, not a move


class RobotMoveError(DeviceError):
    """A move ended without reaching its target: the controller's `EVT ERR <id> <code>`.

    `code` is the controller's code: STOPPED (stop() was called), ESTOP (the E-stop input
    tripped), FAULT or a drive-specific code (the controller faulted: call reset()).
    """

    def __init__(self, device: str, move_id: int, code: str, message: str) -> None:
        super().__init__(device, message)
        self.move_id = move_id
        self.code = code


class RobotWorkspaceError(DeviceError, ValueError):
    """A pose outside the workspace box, refused before sending (or by the controller).

    `axis` is "x", "y" or "z" (None when the controller refused without saying), `limit_mm`
    the bound crossed, `value_mm` the value asked for.
    """

    def __init__(self, device: str, message: str, *, axis: str | None = None,
                 limit_mm: float | None = None, value_mm: float | None = None) -> None:
        super().__init__(device, message)
        self.axis = axis
        self.limit_mm = limit_mm
        self.value_mm = value_mm


class RobotBusyError(DeviceError):
    """A move was asked for while another is in progress: wait_done() or stop() it first."""


class RobotFaultError(DeviceFaultError):
    """The controller is in a fault or E-stop state and refuses moves: clear it, then reset()."""


class RobotTrackingError(DeviceError):
    """Tracking could not start or ended unexpectedly (no platform encoder, a fault while synchronising)."""


@dataclass(frozen=True)
class TrackingStatus:
    """The controller's tracking state at one STATUS reply.

    `state`: OFF, SYNC (catching up with the platform), ON (following it) or STOP (tracking ended,
    the arm decelerating from the platform's velocity). `angle_rad`: θ(t) − θ0, the platform's angle
    since TRACK ON; `encoder_rad`: the encoder's reading θ(t) (so θ0 = encoder_rad − angle_rad);
    both 0 when OFF. `host_time_s`: the driver's time source when the reply arrived.
    """

    state: str
    angle_rad: float
    encoder_rad: float
    host_time_s: float


@dataclass(frozen=True)
class PlatformEncoderReading:
    """The controller's platform encoder at one ENCODER reply: `angle_rad` θ, `rate_rad_s` dθ/dt (the
    platform's ω: positive anticlockwise seen from above), `host_time_s` when the reply arrived."""

    angle_rad: float
    rate_rad_s: float
    host_time_s: float


@dataclass(frozen=True)
class SpeedLimits:
    """The named speeds (thesis: "AX Control Cycle - fast/slow") and the highest allowed."""

    fast_mm_s: float = 500.0
    slow_mm_s: float = 100.0
    max_mm_s: float = 1000.0

    def __post_init__(self) -> None:
        if not (MIN_SPEED_MM_S <= self.slow_mm_s <= self.fast_mm_s <= self.max_mm_s and math.isfinite(self.max_mm_s)):
            raise ValueError(f"speeds: need 0 < slow ({self.slow_mm_s}) <= fast ({self.fast_mm_s}) "
                             f"<= max ({self.max_mm_s}) mm/s")

    def resolve(self, speed: SpeedArg) -> float:
        """mm/s for "fast", "slow" or a number in [1, max]."""
        if isinstance(speed, str):
            if speed == "fast":
                return self.fast_mm_s
            if speed == "slow":
                return self.slow_mm_s
            raise ValueError(f"speed: expected 'fast', 'slow' or a number of mm/s, got {speed!r}")
        if isinstance(speed, bool):
            raise ValueError(f"speed: expected 'fast', 'slow' or a number of mm/s, got {speed!r}")
        value = float(speed)
        if not (math.isfinite(value) and MIN_SPEED_MM_S <= value <= self.max_mm_s):
            raise ValueError(f"speed: must be in [{MIN_SPEED_MM_S:g}, {self.max_mm_s:g}] mm/s, got {speed!r}")
        return value


def pose_as_transform(pose: PoseArg) -> NDArray[np.float64]:
    """A (4, 4) T_robot_flange from a (4, 4) array or a pair (xyz_mm (3,), rpy_rad (3,))."""
    if isinstance(pose, tuple) and len(pose) == 2:
        xyz = as_array("pose xyz_mm", pose[0], (3,))
        rpy = as_array("pose rpy_rad", pose[1], (3,))
        return transform_from_xyz_rpy(xyz, rpy)
    T = as_transform("pose T_robot_flange", pose)
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("pose T_robot_flange: the rotation part is not a proper rotation matrix")
    return T


def T_robot_tracking(centre_xy_mm: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """(4, 4) T_robot_C: tracking frame C after the platform turned angle_rad about the vertical axis
    through centre_xy_mm (robot frame): Trans(c)·Rz(angle)·Trans(−c) (docs/protocols/robot.md "Tracking").

    A robot-frame pose T seen at platform angle θ − θ0 is `invert_transform(T_robot_tracking(c, θ − θ0)) @ T`
    in frame C, the frame MOVEL targets are in while tracking.
    """
    centre = as_array("centre_xy_mm", centre_xy_mm, (2,))
    angle = float(angle_rad)
    if not math.isfinite(angle):
        raise ValueError(f"angle_rad: must be finite, got {angle_rad!r}")
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = centre - T[:2, :2] @ centre
    return T


class RobotArm(Device):
    """A six-axis arm commanded by toolplate pose. Subclasses implement the `_`-methods.

    Thread safety: `stop()` may be called from any thread, at any time, including while
    another thread is blocked in `wait_done()` or in any other request; it must never wait
    behind them.
    """

    def __init__(self, name: str, *, workspace: Workspace, speeds: SpeedLimits) -> None:
        Device.__init__(self, name)
        self.workspace = workspace
        self.speeds = speeds

    # -- the public API --------------------------------------------------------------

    def move_linear(self, pose: PoseArg, *, speed: SpeedArg = "slow", wait: bool = False,
                    timeout_s: float | None = None) -> int:
        """Start a straight-line move of the flange to `pose`; returns the move id.

        `speed`: "fast", "slow" or mm/s. With `wait=True`, blocks until the move is done
        (raising RobotMoveError if it was aborted). Checks happen before sending: a pose
        outside the workspace raises RobotWorkspaceError, a bad speed ValueError.
        """
        T = self.check_pose(pose)
        speed_mm_s = self.speeds.resolve(speed)
        move_id = self._send_move(T, speed_mm_s)
        if wait:
            self.wait_done(move_id, timeout_s if timeout_s is not None else self.default_move_timeout_s(T, speed_mm_s))
        return move_id

    def check_pose(self, pose: PoseArg) -> NDArray[np.float64]:
        """The validated (4, 4) pose, or RobotWorkspaceError/ValueError saying what is wrong.

        While tracking, the pose is in frame C and this checks it against the box as it is: i.e.
        it checks the robot-frame target at the TRACK ON instant. Where the platform has carried
        frame C since, only the controller knows (its encoder): its robot-frame check of the
        target mapped with the current T_robot_C is the last line (ERR WORKSPACE).
        """
        try:
            T = pose_as_transform(pose)
        except ValueError as error:
            raise ValueError(f"{self.name}: {error}") from error
        out = self.workspace.violation(T[:3, 3])
        if out is not None:
            axis, side, limit, value = out
            raise RobotWorkspaceError(
                self.name,
                f"target {axis} = {value:.1f} mm is {'below' if side == 'min' else 'above'} the workspace limit "
                f"{axis}_{side}_mm = {limit:.1f} mm; nothing was sent (check the target or the workspace in config)",
                axis=axis, limit_mm=limit, value_mm=value)
        return T

    def default_move_timeout_s(self, T_target: NDArray[np.float64], speed_mm_s: float) -> float:
        """A generous bound for wait=True: 3× the cruise time from the last known pose + 5 s."""
        return 5.0 + 3.0 * 2500.0 / speed_mm_s  # 2.5 m covers any move inside a 2 m-reach arm

    # -- circular (conveyor) tracking of a rotary platform: docs/protocols/robot.md "Tracking" --

    @abc.abstractmethod
    def start_tracking(self, centre_xy_mm: ArrayLike, *, wait_synced: bool = True, timeout_s: float = 2.0) -> float:
        """Follow the platform about the vertical axis through centre_xy_mm (robot frame, mm).

        From the instant the controller accepts, move targets and pose() are in frame C: the
        robot frame at that instant, carried by the platform. Needs the arm at rest. With
        `wait_synced`, blocks until the controller reports tracking ON (the catch-up is over).
        Returns the host time at which the acceptance arrived.
        """

    @abc.abstractmethod
    def stop_tracking(self, *, wait: bool = True, timeout_s: float = 2.0) -> None:
        """Stop following (no move may be in progress); with `wait`, block until the arm is at rest
        in the robot frame (pose() is robot frame from then on)."""

    @abc.abstractmethod
    def tracking_state(self) -> tuple[str, float]:
        """(OFF|SYNC|ON|STOP, θ(t) − θ0 in rad) as the controller reports it now."""

    def platform_encoder(self) -> PlatformEncoderReading:
        """The platform encoder's angle and rate now (a rotary installation; the controller reads it).
        A controller without one raises RobotTrackingError."""
        raise RobotTrackingError(self.name, "this robot driver reads no platform encoder")

    @abc.abstractmethod
    def ping(self) -> float:
        """Round trip to the controller; returns the seconds it took."""

    @abc.abstractmethod
    def wait_done(self, move_id: int, timeout_s: float) -> None:
        """Block until move `move_id` ends: return if it reached its target, else RobotMoveError."""

    @abc.abstractmethod
    def pose(self) -> NDArray[np.float64]:
        """The controller's (4, 4) T_robot_flange now (its encoders' idea of the pose).

        While tracking (SYNC/ON) it is the pose in frame C (T_C_flange), the frame of the MOVEL
        targets; robot frame again from stop_tracking(), an E-stop or a fault on."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Decelerate and hold; the move in progress ends with RobotMoveError code STOPPED.

        While tracking, the arm keeps following the platform: it holds still in frame C (relative
        to the cow); stop_tracking() ends that. An E-stop input or a fault ends tracking instead."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Clear a fault state (after the cause, e.g. a pressed E-stop, is cleared)."""

    @property
    @abc.abstractmethod
    def is_moving(self) -> bool:
        """True while a move this driver started has not reported its end."""

    @abc.abstractmethod
    def wait_idle(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` (clock seconds) for the move in progress to report its end; True
        when no move is in progress (then wait_done(move_id) says how it ended), False on timeout.
        Wakes the moment the end is reported, so a caller need not poll `is_moving`."""

    @abc.abstractmethod
    def _send_move(self, T_robot_flange: NDArray[np.float64], speed_mm_s: float) -> int:
        """Send a checked pose and speed; return the move id once the controller accepted it."""
