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

Circular (conveyor) tracking of a rotary platform (docs/protocols/robot.md, "Tracking"): with
a platform encoder attached (`attach_platform_encoder(angle_rad_of_t)`), `start_tracking(t, c)`
makes the moves' frame C turn with the platform about the vertical axis through c: the pose is
T_robot_C(t) @ P_C(t), T_robot_C = Trans(c)·Rz(φ(t))·Trans(−c), where φ is the applied angle.
The arm starts at rest, so φ catches up with the platform's θ(t) − θ0 in a minimum-time,
acceleration-bounded blend (SYNC, `_Tracking`), then follows it exactly (ON). Ending (TRACK OFF,
STOP, E-stop, a fault) decelerates φ' to zero at the stop deceleration (STOP phase), after which
the arm is at rest in the robot frame. While following, the tracked pose is checked against the
workspace (and the encoder for jumps) in clock time: `take_tracking_fault` reports the first
crossing, and the arm brakes from that instant, however late the check runs.

Digital I/O state lives here too (the controller's I/O board): `outputs` and `inputs` are
plain dicts the world reads; tests and the world call `set_input`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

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


class TrackingRefused(ValueError):
    """start_tracking refused: no platform encoder, the arm is moving, or the encoder reads non-finite."""


# The controller differentiates its platform encoder over 1 ms (its servo interval) for the rate.
ENCODER_RATE_WINDOW_S = 0.001
# While following, the tracked robot-frame pose is sampled at this step (then bisected to the crossing).
TRACKING_CHECK_STEP_S = 0.005
SQRT2 = math.sqrt(2.0)


class _Tracking:
    """The applied platform angle φ(t) of one TRACK ON: SYNC blend, ON (φ = θ − θ0), then a STOP coast.

    Sync: the arm is at rest when tracking starts while the platform turns at ω0 (the encoder's
    rate at t_on). The lag λ = (θ − θ0) − φ starts at 0 with λ' = ω0 and must end at 0 with
    λ' = 0 under |λ''| ≤ α (α = the controller's acceleration over the flange's radius about the
    axis, at least rotation_radius_mm): the minimum-time bang-bang profile — λ'' = −α·sgn ω0 for
    t1 = (1 + 1/√2)|ω0|/α, then +α for t2 = |ω0|/(√2 α). So the sync lasts (1 + √2)|ω0|/α, the
    worst lag is ω0²/(2α) at τ = |ω0|/α (v²/2A at the flange: 5.0 mm at 100 mm/s, 1000 mm/s²),
    and the arm peaks at (1 + 1/√2)|ω0| while catching up. For a constant-rate platform φ'' = ±α
    exactly; otherwise the platform's own acceleration adds to it.
    """

    def __init__(self, t_on: float, centre_xy_mm: tuple[float, float], encoder: Callable[[float], float],
                 radius_mm: float, params: RobotPhysicsParams) -> None:
        self.t_on = float(t_on)
        self.centre = np.array([float(centre_xy_mm[0]), float(centre_xy_mm[1]), 0.0])
        self.encoder = encoder
        self.params = params
        self.theta0 = float(encoder(self.t_on))
        self.omega0 = self.rate(self.t_on)
        if not (math.isfinite(self.theta0) and math.isfinite(self.omega0)):
            raise TrackingRefused(f"platform encoder reads {self.theta0} rad (rate {self.omega0} rad/s), not finite")
        self.radius_mm = max(float(radius_mm), params.rotation_radius_mm)
        self.alpha = params.acceleration_mm_s2 / self.radius_mm
        w = abs(self.omega0)
        self.sign = 1.0 if self.omega0 >= 0.0 else -1.0
        self.t1 = (1.0 + 1.0 / SQRT2) * w / self.alpha
        self.t2 = w / (SQRT2 * self.alpha)
        self.sync_s = self.t1 + self.t2
        # Set when following ends: (t_end, φ(t_end), φ'(t_end), angular deceleration).
        self.end: tuple[float, float, float, float] | None = None

    def theta_rel(self, t: float) -> float:
        return float(self.encoder(t)) - self.theta0

    def rate(self, t: float) -> float:
        return (float(self.encoder(t)) - float(self.encoder(t - ENCODER_RATE_WINDOW_S))) / ENCODER_RATE_WINDOW_S

    def lag(self, t: float) -> tuple[float, float]:
        """(λ, λ') of the sync blend at time t (0, 0 once synchronised)."""
        tau = t - self.t_on
        w, a, s = abs(self.omega0), self.alpha, self.sign
        if tau <= 0.0:
            return 0.0, s * w
        if tau <= self.t1:
            return s * (w * tau - 0.5 * a * tau * tau), s * (w - a * tau)
        if tau < self.sync_s:
            lag1, rate1 = s * (w * self.t1 - 0.5 * a * self.t1 ** 2), s * (w - a * self.t1)
            tau2 = tau - self.t1
            return lag1 + rate1 * tau2 + 0.5 * s * a * tau2 * tau2, rate1 + s * a * tau2
        return 0.0, 0.0

    def following(self, t: float) -> bool:
        return self.end is None or t < self.end[0]

    def state(self, t: float) -> str:
        """SYNC, ON, STOP (decelerating from the platform) or DONE (at rest, tracking over)."""
        if self.following(t):
            return "SYNC" if t < self.t_on + self.sync_s else "ON"
        t_end, _, rate, decel = self.end  # type: ignore[misc]
        return "STOP" if t < t_end + abs(rate) / decel else "DONE"

    def stop_end_s(self) -> float | None:
        if self.end is None:
            return None
        t_end, _, rate, decel = self.end
        return t_end + abs(rate) / decel

    def phi(self, t: float) -> float:
        """The applied angle φ(t) (rad): what T_robot_C turns by at time t."""
        if self.end is not None and t >= self.end[0]:
            t_end, phi_end, rate, decel = self.end
            tau = min(t - t_end, abs(rate) / decel)
            return phi_end + rate * tau - 0.5 * math.copysign(decel, rate) * tau * tau
        if t <= self.t_on:
            return 0.0
        return self.theta_rel(t) - self.lag(t)[0]

    def phi_rate(self, t: float) -> float:
        if self.end is not None and t >= self.end[0]:
            t_end, _, rate, decel = self.end
            tau = min(t - t_end, abs(rate) / decel)
            return rate - math.copysign(decel, rate) * tau
        if t <= self.t_on:
            return 0.0
        return self.rate(t) - self.lag(t)[1]

    def finish(self, t: float, deceleration_mm_s2: float, radius_mm: float) -> None:
        """Stop following at t: φ' decelerates to 0 at deceleration_mm_s2 at the flange's radius.

        Already decelerating: only a harder deceleration (an E-stop during a TRACK OFF coast)
        takes over, from the state at t."""
        t = max(t, self.t_on)
        decel = deceleration_mm_s2 / max(float(radius_mm), self.params.rotation_radius_mm)
        if not self.following(t):
            stop_end = self.stop_end_s()
            if stop_end is None or t >= stop_end or decel <= self.end[3]:  # type: ignore[index]
                return
        self.end = (t, self.phi(t), self.phi_rate(t), decel)

    def frame(self, t: float) -> NDArray:
        """T_robot_C at time t: Trans(c)·Rz(φ)·Trans(−c)."""
        return self.frame_at_angle(self.phi(t))

    def frame_at_angle(self, phi: float) -> NDArray:
        c, s = math.cos(phi), math.sin(phi)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.centre - T[:3, :3] @ self.centre
        return T

    def map_point(self, phi: float, p: NDArray) -> NDArray:
        c, s = math.cos(phi), math.sin(phi)
        d = p - self.centre
        return self.centre + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])


class _Motion:
    """One straight-line move: nominal path, its profile in u ∈ [0, 1], and an optional brake."""

    def __init__(self, t0: float, T_from: NDArray, T_to: NDArray, speed_mm_s: float,
                 params: RobotPhysicsParams, error_from: NDArray, error_to: NDArray) -> None:
        self.t0 = t0
        self.p_from, self.p_to = T_from[:3, 3].copy(), T_to[:3, 3].copy()
        rotations = Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]]))
        # the ends of the path (orthonormalised): most samples are of an arm at rest (u = 0 or 1)
        self._R_ends = rotations.as_matrix()
        # Slerp R(u) = R0 · exp(u·[θ a]×), written out (Rodrigues) once per move: the world samples
        # the flange thousands of times per job and scipy's Slerp object costs ~50 µs a call.
        rotvec = (rotations[0].inv() * rotations[1]).as_rotvec()
        angle_rad = float(np.linalg.norm(rotvec))
        axis = rotvec / angle_rad if angle_rad > 0.0 else np.zeros(3)
        self._K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        self._K2 = self._K @ self._K
        self._angle_rad = angle_rad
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

    def position(self, t: float) -> NDArray:
        return self.p_from + self.u(t) * (self.p_to - self.p_from)

    def nominal(self, t: float) -> NDArray:
        u = self.u(t)
        T = np.eye(4)
        if u <= 0.0:
            T[:3, :3] = self._R_ends[0]
        elif u >= 1.0:
            T[:3, :3] = self._R_ends[1]
        else:
            theta = u * self._angle_rad
            T[:3, :3] = self._R_ends[0] @ (np.eye(3) + math.sin(theta) * self._K + (1.0 - math.cos(theta)) * self._K2)
        T[:3, 3] = self.p_from + u * (self.p_to - self.p_from)
        return T

    def error(self, t: float) -> NDArray:
        u = self.u(t)
        return self.error_from + u * (self.error_to - self.error_from)


class RobotPhysics:
    """True toolplate pose over time, straight-line moves, stops, tracking, and the I/O board state.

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
        # While tracking, _T_rest and _motion are in frame C (see the module docstring).
        self._motion: _Motion | None = None
        self._track: _Tracking | None = None
        self._encoder: Callable[[float], float] | None = None
        self._checked_until = -math.inf           # the tracked pose was checked up to this time
        self._tracking_fault: tuple[float, str, str] | None = None  # (t, code, text), not yet taken
        self._lock = threading.RLock()
        self.outputs: dict[str, bool] = {name: False for name in OUTPUT_NAMES}
        self.inputs: dict[str, bool] = {name: False for name in INPUT_NAMES}

    def _draw_error(self) -> NDArray:
        return self._rng.normal(self.params.error_mean_mm, self.params.error_sigma_mm)

    # -- poses ------------------------------------------------------------------------

    def _path_pose(self, t_s: float) -> NDArray:
        """The moves' pose at t_s: in frame C while tracking, else in the robot frame."""
        return self._motion.nominal(t_s) if self._motion is not None else self._T_rest.copy()

    def _path_position(self, t_s: float) -> NDArray:
        return self._motion.position(t_s) if self._motion is not None else self._T_rest[:3, 3]

    def commanded_pose(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) pose as the controller believes it (what GETPOSE reports).

        While tracking follows the platform (SYNC, ON) this is P_C, the pose in frame C; else
        the robot frame (also while the arm decelerates from the platform after tracking ends).
        """
        with self._lock:
            self._check_tracking(t_s)
            if self._track is not None and self._track.following(t_s):
                return self._path_pose(t_s)
            return self._robot_pose(t_s)

    def robot_frame_pose(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) nominal T_robot_flange (robot frame, T_robot_C @ P_C while tracking), no Table 5.4 error."""
        with self._lock:
            self._check_tracking(t_s)
            return self._robot_pose(t_s)

    def _robot_pose(self, t_s: float) -> NDArray:
        T = self._path_pose(t_s)
        return T if self._track is None else self._track.frame(t_s) @ T

    def flange_pose(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) true T_robot_flange at clock time t_s, Table 5.4's error included.

        The error is the arm's own positioning error, so it is added in the robot frame.
        """
        with self._lock:
            self._check_tracking(t_s)
            T = self._robot_pose(t_s)
            error = self._error_rest if self._motion is None else self._motion.error(t_s)
        T[:3, 3] += error
        return T

    def is_moving(self, t_s: float) -> bool:
        """A move is in progress, or the arm is still decelerating from the platform (tracking STOP)."""
        with self._lock:
            self._check_tracking(t_s)
            if self._motion is not None and t_s < self._motion.end_s:
                return True
            return self._track is not None and self._track.state(t_s) == "STOP"

    def move_end_s(self) -> float | None:
        """Clock time the current (or last) move comes to rest, None if none was made."""
        with self._lock:
            return None if self._motion is None else self._motion.end_s

    # -- tracking ---------------------------------------------------------------------

    def attach_platform_encoder(self, angle_rad_of_t: Callable[[float], float] | None) -> None:
        """The platform encoder the controller reads: clock time (s) → platform angle (rad). None detaches."""
        if angle_rad_of_t is not None and not callable(angle_rad_of_t):
            raise ValueError("angle_rad_of_t: expected a function of clock time (s) returning radians, or None")
        with self._lock:
            self._encoder = angle_rad_of_t

    @property
    def has_platform_encoder(self) -> bool:
        return self._encoder is not None

    def encoder_reading(self, t_s: float) -> tuple[float, float] | None:
        """(θ, dθ/dt) of the platform encoder at t_s (rad, rad/s; the rate over ENCODER_RATE_WINDOW_S, as
        the controller differentiates it), None without an encoder."""
        encoder = self._encoder
        if encoder is None:
            return None
        angle = float(encoder(t_s))
        return angle, (angle - float(encoder(t_s - ENCODER_RATE_WINDOW_S))) / ENCODER_RATE_WINDOW_S

    def encoder_angle_rad(self, t_s: float) -> float | None:
        """The platform encoder's reading θ(t_s) (rad), None without an encoder."""
        encoder = self._encoder
        return None if encoder is None else float(encoder(t_s))

    def start_tracking(self, t_s: float, centre_xy_mm: ArrayLike) -> float:
        """Start following the platform about the vertical axis through centre_xy_mm; returns the sync time (s).

        Frame C is the robot frame at t_s. Raises TrackingRefused (nothing changes) without an
        encoder, while a move or a stop coast is in progress, or if the arm is outside the workspace.
        """
        centre = np.asarray(centre_xy_mm, float).reshape(-1)
        if centre.shape != (2,) or not np.all(np.isfinite(centre)):
            raise TrackingRefused(f"centre_xy_mm: need 2 finite numbers (mm), got {centre_xy_mm!r}")
        with self._lock:
            self._check_tracking(t_s)
            if self._encoder is None:
                raise TrackingRefused("no platform encoder")
            if self.is_moving(t_s):
                raise TrackingRefused("the arm is moving")
            self._fold(t_s)
            T = self._T_rest
            out = self.params.workspace.violation(T[:3, 3])
            if out is not None:
                raise TrackingRefused(f"the arm is outside the workspace ({out[0]} = {out[3]:.1f} mm)")
            radius = float(np.hypot(*(T[:2, 3] - centre)))
            self._track = _Tracking(t_s, (float(centre[0]), float(centre[1])), self._encoder, radius, self.params)
            self._checked_until = t_s
            return self._track.sync_s

    def stop_tracking(self, t_s: float, *, deceleration_mm_s2: float | None = None) -> None:
        """Stop following at t_s: the arm decelerates from the platform's velocity to rest in the robot frame."""
        with self._lock:
            self._check_tracking(t_s)
            self._finish_tracking(t_s, deceleration_mm_s2 or self.params.stop_deceleration_mm_s2)

    def _finish_tracking(self, t_s: float, deceleration_mm_s2: float) -> None:
        track = self._track
        if track is None or track.state(t_s) == "DONE":
            return
        p = track.map_point(track.phi(t_s), self._path_position(t_s))
        track.finish(t_s, deceleration_mm_s2, float(np.hypot(*(p[:2] - track.centre[:2]))))

    def tracking_state(self, t_s: float) -> str:
        """OFF, SYNC (catching up with the platform), ON (following it) or STOP (decelerating from it)."""
        with self._lock:
            self._check_tracking(t_s)
            if self._track is None:
                return "OFF"
            state = self._track.state(t_s)
            return "OFF" if state == "DONE" else state

    def platform_angle_rad(self, t_s: float) -> float:
        """θ(t_s) − θ0: the platform's angle since TRACK ON (0 when not tracking)."""
        with self._lock:
            return 0.0 if self._track is None else self._track.theta_rel(t_s)

    def tracking_frame(self, t_s: float) -> NDArray[np.float64]:
        """(4, 4) T_robot_C at t_s (the applied angle φ: lagging in SYNC, θ − θ0 when ON); identity if none."""
        with self._lock:
            self._check_tracking(t_s)
            return np.eye(4) if self._track is None else self._track.frame(t_s)

    def sync_duration_s(self) -> float | None:
        with self._lock:
            return None if self._track is None else self._track.sync_s

    def take_tracking_fault(self, t_s: float) -> tuple[float, str, str] | None:
        """(t, code, text) once, if the tracked pose left the workspace (WORKSPACE) or the encoder jumped
        (ENCODER) by t_s; the arm has been braking since t. None otherwise."""
        with self._lock:
            self._check_tracking(t_s)
            fault, self._tracking_fault = self._tracking_fault, None
            return fault

    def _check_tracking(self, t_s: float) -> None:
        """Scan the tracked pose from the last check to t_s; on the first violation brake from its instant.

        Called by every query, so nothing is ever observed past a violation without its stop.
        """
        track = self._track
        if track is None or track.end is not None or t_s <= self._checked_until:
            return
        t_prev = self._checked_until
        theta_prev = float(track.encoder(t_prev))
        max_step_rad = self.params.max_speed_mm_s * TRACKING_CHECK_STEP_S / track.radius_mm
        workspace = self.params.workspace
        n = max(1, math.ceil((t_s - t_prev) / TRACKING_CHECK_STEP_S))
        for k in range(1, n + 1):
            t = t_prev + (t_s - t_prev) * k / n
            theta = float(track.encoder(t))
            step = (t - t_prev) / TRACKING_CHECK_STEP_S
            if not math.isfinite(theta) or abs(theta - theta_prev) > max_step_rad * max(step, 1e-9) * 2.0:
                # A jump no platform makes (or a dead encoder): stop from the last plausible reading.
                self._tracking_fault_at(t_prev, "ENCODER", f"platform encoder jumped from {theta_prev:.4f} to "
                                                           f"{theta:.4f} rad within {t - t_prev:.4f} s")
                return
            if workspace.violation(self._tracked_position(t)) is not None:
                low, high = t_prev, t
                for _ in range(40):
                    mid = 0.5 * (low + high)
                    if workspace.violation(self._tracked_position(mid)) is None:
                        low = mid
                    else:
                        high = mid
                axis, side, limit, value = workspace.violation(self._tracked_position(high))  # type: ignore[misc]
                self._tracking_fault_at(high, "WORKSPACE", f"the platform carried the arm to {axis} = {value:.1f} mm, "
                                                            f"beyond {axis}_{side} {limit:.1f} mm")
                return
            t_prev, theta_prev = t, theta
        self._checked_until = t_s

    def _tracked_position(self, t_s: float) -> NDArray:
        track = self._track
        assert track is not None
        return track.map_point(track.phi(t_s), self._path_position(t_s))

    def _tracking_fault_at(self, t_s: float, code: str, text: str) -> None:
        decel = self.params.estop_deceleration_mm_s2
        if self._motion is not None:
            self._motion.apply_brake(t_s, decel)
        self._finish_tracking(t_s, decel)
        self._tracking_fault = (t_s, code, text)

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

        While tracking follows the platform the target is in frame C; it is checked against the
        (robot-frame) workspace mapped with T_robot_C(t_s). Raises WorkspaceViolation (nothing
        moves) if the target is outside the workspace. A move started while another is still
        running begins from the current pose at zero speed (the controller program refuses that
        case anyway: ERR BUSY).
        """
        T_target = as_transform("T_target", T_target)
        speed_mm_s = self.speed_mm_s(speed)
        with self._lock:
            self._check_tracking(t_s)
            tracking = self._track is not None and self._track.following(t_s)
            T_check = self._track.frame(t_s) @ T_target if tracking else T_target  # type: ignore[union-attr]
            out = self.params.workspace.violation(T_check[:3, 3])
            if out is not None:
                axis, side, limit, value = out
                where = " (the frame-C target mapped with the platform's current angle)" if tracking else ""
                raise WorkspaceViolation(f"{axis} {value:.1f} mm beyond {axis}_{side} {limit:.1f} mm{where}")
            self._fold(t_s)
            motion = _Motion(t_s, self._T_rest, T_target, speed_mm_s, self.params, self._error_rest, self._draw_error())
            self._motion = motion
            return motion.end_s - t_s

    def stop(self, t_s: float, *, deceleration_mm_s2: float | None = None, end_tracking: bool = True) -> None:
        """Decelerate along the path from t_s and hold (an E-stop passes a harder deceleration).

        end_tracking (E-stop, faults): following ends too — the platform's velocity decelerates at
        the same rate, so the arm comes to rest in the robot frame (the two decelerations add: at
        most twice it). Without it (the STOP request) only the move in C brakes and the arm keeps
        following the platform: it holds still relative to the cow, whose legs are around it.
        """
        deceleration = deceleration_mm_s2 or self.params.stop_deceleration_mm_s2
        with self._lock:
            self._check_tracking(t_s)
            if self._motion is not None:
                self._motion.apply_brake(t_s, deceleration)
            if end_tracking:
                self._finish_tracking(t_s, deceleration)

    def _fold(self, t_s: float) -> None:
        """Fold the motion into the rest pose (before a new move or tracking starts); a finished
        tracking folds into the robot frame."""
        if self._motion is not None:
            self._T_rest = self._motion.nominal(t_s)
            self._error_rest = self._motion.error(t_s)
            self._motion = None
        if self._track is not None and not self._track.following(t_s):
            self._T_rest = self._track.frame(t_s) @ self._T_rest
            self._track = None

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
