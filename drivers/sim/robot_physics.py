"""Ground truth of the simulated Nachi SC35F: where the toolplate really is at time t.

Motion is a function of clock time, never a thread: a move started at t0 is at p(t).
Moves are straight lines in position with the orientation slerped along, both following
one trapezoidal profile in an "equivalent length" L = max(|Δp| mm, |Δθ| rad × 250 mm),
so a pure rotation is paced as if the tool tip 250 mm from the flange moved at the speed.

Realistic values for a 35 kg-payload industrial arm slowed near an animal (the thesis
gives no numbers beyond "fast" and "slow", Table A.2):
- fast 500 mm/s (transfers between home, cup stand and the stall, clear of the cow),
  slow 100 mm/s (the final approach under the udder), at most 1000 mm/s;
- acceleration 1000 mm/s² (≈ 0.1 g: gentle for a 35 kg payload and for the cups on
  their vacuum pads), controlled stop 2000 mm/s², E-stop / fault stop 5000 mm/s².

Accuracy (thesis Table 5.4, §5.1): each move's end pose is off the commanded one by an
error drawn once per move from N(mean, σ) per axis — x −0.44 ± 0.25, y −0.45 ± 0.186,
z 0.02 ± 0.34 mm (seeded). The thesis measured that error over points spread through the
workspace, so a fresh draw per move reproduces its statistics; orientation error was not
measured and is not modelled. During a move the error blends linearly from the last
move's error to the new one, so the true pose is continuous. `commanded_pose` is what the
controller believes (its encoders; what GETPOSE reports); `flange_pose` is the truth the
world poses the effector from.

Digital I/O state lives here too (the controller's I/O board): `outputs` and `inputs` are
plain dicts the world reads; tests and the world call `set_input`.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from core.motion_profile import TrapezoidalProfile
from core.validation import as_finite_scalar, as_transform
from drivers.digital_io import INPUT_NAMES, OUTPUT_NAMES
from core.workspace import Workspace

TABLE_5_4_MEAN_MM = (-0.44, -0.45, 0.02)
TABLE_5_4_SIGMA_MM = (0.25, 0.186, 0.34)


@dataclass(frozen=True)
class RobotPhysicsParams:
    fast_speed_mm_s: float = 500.0
    slow_speed_mm_s: float = 100.0
    max_speed_mm_s: float = 1000.0
    acceleration_mm_s2: float = 1000.0
    stop_deceleration_mm_s2: float = 2000.0
    estop_deceleration_mm_s2: float = 5000.0
    rotation_radius_mm: float = 250.0
    error_mean_mm: tuple[float, float, float] = TABLE_5_4_MEAN_MM
    error_sigma_mm: tuple[float, float, float] = TABLE_5_4_SIGMA_MM
    # The controller's own limits: a little larger than the driver's default box, so that
    # the driver's check is what normally refuses a pose and this is the last line.
    workspace: Workspace = Workspace(150.0, 2000.0, -1300.0, 1300.0, 50.0, 1600.0)


DEFAULT_T_ROBOT_FLANGE_HOME = np.array([[1.0, 0, 0, 800.0], [0, 1.0, 0, 0.0], [0, 0, 1.0, 600.0], [0, 0, 0, 1.0]])


class WorkspaceViolation(ValueError):
    """The controller refuses a target outside its workspace; the text names the axis."""


class _Motion:
    """One straight-line move: nominal path, its profile in u ∈ [0, 1], and an optional brake."""

    def __init__(self, t0: float, T_from: NDArray, T_to: NDArray, speed_mm_s: float,
                 params: RobotPhysicsParams, error_from: NDArray, error_to: NDArray) -> None:
        self.t0 = t0
        self.p_from, self.p_to = T_from[:3, 3].copy(), T_to[:3, 3].copy()
        rotations = Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]]))
        self.slerp = Slerp([0.0, 1.0], rotations)
        angle_rad = (rotations[0].inv() * rotations[1]).magnitude()
        self.length = max(float(np.linalg.norm(self.p_to - self.p_from)), angle_rad * params.rotation_radius_mm)
        self.profile = TrapezoidalProfile(self.length, speed_mm_s, params.acceleration_mm_s2)
        self.error_from, self.error_to = error_from, error_to
        # A brake, once applied: from time tb at position sb (mm-equivalent) and speed vb, decelerate at db.
        self.brake: tuple[float, float, float, float] | None = None

    def _s_v(self, t: float) -> tuple[float, float]:
        """Path position (mm-equivalent) and speed at time t."""
        if self.brake is not None and t >= self.brake[0]:
            tb, sb, vb, db = self.brake
            dt = min(t - tb, vb / db)
            return sb + vb * dt - 0.5 * db * dt * dt, vb - db * dt
        local = t - self.t0
        return self.profile.position_at(local), self.profile.speed_at(local)

    @property
    def end_s(self) -> float:
        if self.brake is not None:
            tb, _, vb, db = self.brake
            return tb + vb / db
        return self.t0 + self.profile.duration_s

    def u(self, t: float) -> float:
        if self.length <= 0.0:
            return 1.0
        return min(1.0, max(0.0, self._s_v(t)[0] / self.length))

    def apply_brake(self, t: float, deceleration: float) -> None:
        if t >= self.end_s:
            return
        s, v = self._s_v(max(t, self.t0))
        if self.brake is not None and v / deceleration >= self.end_s - t:
            return  # already braking at least as hard
        self.brake = (max(t, self.t0), s, max(v, 0.0), deceleration)

    def nominal(self, t: float) -> NDArray:
        u = self.u(t)
        T = np.eye(4)
        T[:3, :3] = self.slerp([u]).as_matrix()[0]
        T[:3, 3] = self.p_from + u * (self.p_to - self.p_from)
        return T

    def error(self, t: float) -> NDArray:
        u = self.u(t)
        return self.error_from + u * (self.error_to - self.error_from)


class RobotPhysics:
    """True toolplate pose over time, straight-line moves, stops, and the I/O board state.

    Thread safe: the twin commands it from its endpoint thread while the world reads it.
    """

    OUTPUT_NAMES = OUTPUT_NAMES
    INPUT_NAMES = INPUT_NAMES

    def __init__(self, *, seed: int = 0, params: RobotPhysicsParams | None = None,
                 T_robot_flange_start: ArrayLike | None = None) -> None:
        self.params = params or RobotPhysicsParams()
        self._rng = np.random.default_rng(seed)
        T0 = DEFAULT_T_ROBOT_FLANGE_HOME if T_robot_flange_start is None else T_robot_flange_start
        self._T_rest = as_transform("T_robot_flange_start", T0).copy()
        if not self.params.workspace.contains(self._T_rest[:3, 3]):
            raise ValueError(f"T_robot_flange_start: {self._T_rest[:3, 3]} is outside the workspace")
        self._error_rest = self._draw_error()
        self._motion: _Motion | None = None
        self._lock = threading.Lock()
        self.outputs: dict[str, bool] = {name: False for name in OUTPUT_NAMES}
        self.inputs: dict[str, bool] = {name: False for name in INPUT_NAMES}

    def _draw_error(self) -> NDArray:
        return self._rng.normal(self.params.error_mean_mm, self.params.error_sigma_mm)

    # -- poses ------------------------------------------------------------------------

    def commanded_pose(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) T_robot_flange as the controller believes it (what GETPOSE reports)."""
        with self._lock:
            return self._motion.nominal(t_s) if self._motion is not None else self._T_rest.copy()

    def flange_pose(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) true T_robot_flange at clock time t_s, Table 5.4's error included."""
        with self._lock:
            if self._motion is None:
                T, error = self._T_rest.copy(), self._error_rest
            else:
                T, error = self._motion.nominal(t_s), self._motion.error(t_s)
        T[:3, 3] += error
        return T

    def is_moving(self, t_s: float) -> bool:
        with self._lock:
            return self._motion is not None and t_s < self._motion.end_s

    def move_end_s(self) -> float | None:
        """Clock time the current (or last) move comes to rest, None if none was made."""
        with self._lock:
            return None if self._motion is None else self._motion.end_s

    # -- commands ---------------------------------------------------------------------

    def speed_mm_s(self, speed: float | str) -> float:
        """A numeric speed (clamped to the maximum) or the FAST/SLOW presets."""
        if speed == "FAST":
            return self.params.fast_speed_mm_s
        if speed == "SLOW":
            return self.params.slow_speed_mm_s
        return min(as_finite_scalar("speed_mm_s", speed, positive=True), self.params.max_speed_mm_s)

    def start_move(self, t_s: float, T_target: ArrayLike, speed: float | str) -> float:
        """Start a straight-line move from wherever the arm is at t_s; returns its duration (s).

        Raises WorkspaceViolation (nothing moves) if the target is outside the workspace.
        A move started while another is still running begins from the current pose at zero
        speed (the controller program refuses that case anyway: ERR BUSY).
        """
        T_target = as_transform("T_target", T_target)
        out = self.params.workspace.violation(T_target[:3, 3])
        if out is not None:
            axis, side, limit, value = out
            raise WorkspaceViolation(f"{axis} {value:.1f} mm beyond {axis}_{side} {limit:.1f} mm")
        speed_mm_s = self.speed_mm_s(speed)
        with self._lock:
            self._settle(t_s)
            motion = _Motion(t_s, self._T_rest, T_target, speed_mm_s, self.params, self._error_rest, self._draw_error())
            self._motion = motion
            return motion.end_s - t_s

    def stop(self, t_s: float, *, deceleration_mm_s2: float | None = None) -> None:
        """Decelerate along the path from t_s and hold (an E-stop passes a harder deceleration)."""
        deceleration = deceleration_mm_s2 or self.params.stop_deceleration_mm_s2
        with self._lock:
            if self._motion is not None:
                self._motion.apply_brake(t_s, deceleration)

    def _settle(self, t_s: float) -> None:
        """Fold the motion into the rest pose (called before a new move starts)."""
        if self._motion is not None:
            self._T_rest = self._motion.nominal(t_s)
            self._error_rest = self._motion.error(t_s)
            self._motion = None

    # -- I/O ----------------------------------------------------------------------------

    def set_output(self, name: str, value: bool) -> None:
        if name not in self.outputs:
            raise ValueError(f"output {name!r} is unknown; choose one of {list(self.outputs)}")
        self.outputs[name] = bool(value)

    def set_input(self, name: str, value: bool) -> None:
        """The world (or a test) drives a sensor: cow_movement, or estop (True = pressed)."""
        if name not in self.inputs:
            raise ValueError(f"input {name!r} is unknown; choose one of {list(self.inputs)}")
        self.inputs[name] = bool(value)


def rotation_angle_deg(T_a: ArrayLike, T_b: ArrayLike) -> float:
    """Angle (degrees) of the rotation between two poses' orientations."""
    Ra, Rb = np.asarray(T_a)[:3, :3], np.asarray(T_b)[:3, :3]
    return math.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude())
