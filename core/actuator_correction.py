"""Per-axis correction of the end-effector's actuators from a measured sweep (thesis §5.1, §6.1, §6.3.1).

Why: Table 5.2's revolute error (axis 3: mean −3.403°, σ 2.568°; 3.9 mm bias and 2.9 mm spread
at a 65 mm cup, Table 6.1's 5.88 mm 2σ for teat 3, more than the 5 mm capture radius of §1.5.5)
was measured by ONE sweep through 360° in 36° steps, with the gear slack always taken out the
same way. A geared servo's error is mostly a repeatable function of the output angle
(transmission error, shaft/coupling eccentricity) plus a small random repeatability, and its
backlash (Table 5.3) depends on the direction of the last motion. So: measure the sweep once,
fit the repeatable part, command the inverse, and always finish a servo move in the direction
the sweep was taken in. Linear axes (Table 5.1: "a mean offset", §6.1) get an offset (and,
optionally, a scale).

Models (all angles in the drive's frame: 0 at the home sensor, as `core.effector.
actuator_targets_from_joints` returns them; lengths in mm from the linear home):

- servo:  true(c) = c + e(c),  e(c) = offset + Σ_{k=1..K} a_k cos kc + b_k sin kc
  (c the commanded angle; fitted by linear least squares from a sweep, K = 3 by default —
  a 360°/36° sweep has 10 distinct angles, enough for 7 coefficients with 3 to spare).
- linear: true(c) = offset + scale·c  (scale = 1 unless fitted).

How the executor applies it (after `core.effector.actuator_targets_from_joints`):

    linear_mm, servo_rad = actuator_targets_from_joints(constants, x_L_mm, theta_rad)
    drive = corrected_drive_targets(correction, linear_mm, servo_rad,
                                    current_servo_rad=<each servo's drive angle now, (4,)>)
    # for each servo i that moves: if drive.needs_approach[i], move it to
    #     drive.approach_servo_rad[i] first (wait until reached), then to drive.servo_rad[i];
    # else straight to drive.servo_rad[i]. Linear axes go to drive.linear_mm.
    # Check both the approach angle and the command with the guard/driver limits before sending;
    # remember the command as the servo's current angle for the next call.

`correction` comes from `server.calibration.actuator_calibration.load_actuator_correction()`
(config/calibration/actuators.toml; `missing_ok=True` gives the identity for an uncalibrated rig).

Each element is corrected on its own, so a caller moving only the servos (or only the linear
axes) may pass placeholders for the others. Without `current_servo_rad` every servo visits its
approach angle first (always safe, a little slower). `linear_range_mm` / `servo_range_rad` clamp
the commands into the drives' limits (the correction never pushes a legal target outside them;
`clamped` says where it had to give way, e.g. linear 4's +0.5 mm offset at home).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_array, as_finite_scalar

__all__ = [
    "ActuatorCorrection",
    "CorrectedDriveTargets",
    "LinearCorrection",
    "ServoCorrection",
    "corrected_drive_targets",
    "fit_linear_correction",
    "fit_servo_correction",
]

AXES = 4
DEFAULT_HARMONICS = 3
#: Approach margin when none was measured: above the largest backlash of Table 5.3 (1.748°) + 1°.
DEFAULT_APPROACH_MARGIN_RAD = math.radians(3.0)
_NEWTON_STEPS = 8


def _fourier_design(angles_rad: NDArray[np.float64], harmonics: int) -> NDArray[np.float64]:
    """(N, 1 + 2K) columns 1, cos kθ, sin kθ for k = 1..K."""
    k = np.arange(1, harmonics + 1)
    phase = np.multiply.outer(angles_rad, k)
    return np.column_stack([np.ones_like(angles_rad), np.cos(phase), np.sin(phase)])


@dataclass(frozen=True)
class ServoCorrection:
    """true = c + e(c) for commanded c; finish moves travelling `approach_direction` (+1/−1).

    cos_rad[k-1], sin_rad[k-1]: a_k, b_k; approach_margin_rad: how far before the target (against
    the finishing direction) a move that would end the other way turns round — more than the
    backlash, so the calibration's gear flank is the one in contact at the end.
    residual_rms_rad: RMS of the fit's residuals (the repeatability seen in the sweep).
    """

    offset_rad: float = 0.0
    cos_rad: tuple[float, ...] = ()
    sin_rad: tuple[float, ...] = ()
    approach_direction: int = 1
    approach_margin_rad: float = DEFAULT_APPROACH_MARGIN_RAD
    backlash_rad: float = 0.0
    residual_rms_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset_rad", as_finite_scalar("offset_rad", self.offset_rad))
        cos = tuple(float(v) for v in self.cos_rad)
        sin = tuple(float(v) for v in self.sin_rad)
        if len(cos) != len(sin) or not all(math.isfinite(v) for v in cos + sin):
            raise ValueError(f"cos_rad, sin_rad: need equally many finite coefficients, got {len(cos)} and {len(sin)}")
        object.__setattr__(self, "cos_rad", cos)
        object.__setattr__(self, "sin_rad", sin)
        if self.approach_direction not in (1, -1) or isinstance(self.approach_direction, bool):
            raise ValueError(f"approach_direction: must be +1 or -1, got {self.approach_direction!r}")
        object.__setattr__(self, "approach_margin_rad",
                           as_finite_scalar("approach_margin_rad", self.approach_margin_rad, positive=True))
        for name in ("backlash_rad", "residual_rms_rad"):
            value = as_finite_scalar(name, getattr(self, name))
            if value < 0:
                raise ValueError(f"{name}: must be >= 0, got {value}")
            object.__setattr__(self, name, value)
        # e'(c) must stay well below 1 for the inverse to be unique (a real gear error is tiny)
        slope = sum(k * math.hypot(a, b) for k, (a, b) in enumerate(zip(cos, sin), start=1))
        if slope >= 0.5:
            raise ValueError(f"cos_rad, sin_rad: the error profile's slope bound {slope:.3g} is not < 0.5; "
                             "that is not a gear error (check the sweep's units and angles)")

    @property
    def harmonics(self) -> int:
        return len(self.cos_rad)

    def _error_scalar(self, c: float) -> float:
        value = self.offset_rad
        for k, (a, b) in enumerate(zip(self.cos_rad, self.sin_rad), start=1):
            value += a * math.cos(k * c) + b * math.sin(k * c)
        return value

    def _slope_scalar(self, c: float) -> float:
        value = 0.0
        for k, (a, b) in enumerate(zip(self.cos_rad, self.sin_rad), start=1):
            value += -k * a * math.sin(k * c) + k * b * math.cos(k * c)
        return value

    def error_rad(self, commanded_rad: ArrayLike) -> NDArray[np.float64] | float:
        """e(c): the repeatable error at commanded angle(s) c."""
        if isinstance(commanded_rad, (float, int)):  # one angle (every servo command): plain floats, no numpy
            return self._error_scalar(float(commanded_rad))
        c = np.asarray(commanded_rad, float)
        value = self.offset_rad + np.zeros_like(c)
        for k, (a, b) in enumerate(zip(self.cos_rad, self.sin_rad), start=1):
            value = value + a * np.cos(k * c) + b * np.sin(k * c)
        return float(value) if value.ndim == 0 else value

    def _slope(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        value = np.zeros_like(c)
        for k, (a, b) in enumerate(zip(self.cos_rad, self.sin_rad), start=1):
            value = value - k * a * np.sin(k * c) + k * b * np.cos(k * c)
        return value

    def true_angle_rad(self, commanded_rad: ArrayLike) -> NDArray[np.float64] | float:
        c = np.asarray(commanded_rad, float)
        value = c + self.error_rad(c)
        return float(value) if np.ndim(value) == 0 else value

    def command_for(self, true_rad: ArrayLike) -> NDArray[np.float64] | float:
        """The command c with c + e(c) = true (Newton on a map whose slope is 1 + e'(c) ∈ [0.5, 1.5])."""
        if isinstance(true_rad, (float, int)):
            goal = float(true_rad)
            command = goal - self._error_scalar(goal)
            for _ in range(_NEWTON_STEPS):
                command -= (command + self._error_scalar(command) - goal) / (1.0 + self._slope_scalar(command))
            return command
        target = np.asarray(true_rad, float)
        c = target - self.error_rad(target)
        for _ in range(_NEWTON_STEPS):
            c = c - (c + self.error_rad(c) - target) / (1.0 + self._slope(c))
        return float(c) if c.ndim == 0 else c

    def to_mapping(self) -> dict[str, Any]:
        return {"offset_rad": self.offset_rad, "cos_rad": list(self.cos_rad), "sin_rad": list(self.sin_rad),
                "approach_direction": self.approach_direction, "approach_margin_rad": self.approach_margin_rad,
                "backlash_rad": self.backlash_rad, "residual_rms_rad": self.residual_rms_rad}


@dataclass(frozen=True)
class LinearCorrection:
    """true = offset_mm + scale·c for commanded c (mm from the home switch)."""

    offset_mm: float = 0.0
    scale: float = 1.0
    residual_rms_mm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset_mm", as_finite_scalar("offset_mm", self.offset_mm))
        scale = as_finite_scalar("scale", self.scale, positive=True)
        if not 0.9 < scale < 1.1:
            raise ValueError(f"scale: a linear axis's scale error must be small (0.9..1.1), got {scale}")
        object.__setattr__(self, "scale", scale)
        rms = as_finite_scalar("residual_rms_mm", self.residual_rms_mm)
        if rms < 0:
            raise ValueError(f"residual_rms_mm: must be >= 0, got {rms}")
        object.__setattr__(self, "residual_rms_mm", rms)

    def true_mm(self, commanded_mm: ArrayLike) -> NDArray[np.float64] | float:
        value = self.offset_mm + self.scale * np.asarray(commanded_mm, float)
        return float(value) if value.ndim == 0 else value

    def command_for(self, true_mm: ArrayLike) -> NDArray[np.float64] | float:
        value = (np.asarray(true_mm, float) - self.offset_mm) / self.scale
        return float(value) if value.ndim == 0 else value

    def to_mapping(self) -> dict[str, Any]:
        return {"offset_mm": self.offset_mm, "scale": self.scale, "residual_rms_mm": self.residual_rms_mm}


@dataclass(frozen=True)
class ActuatorCorrection:
    """The four linear axes' and four servos' corrections (arm/teat order 1..4)."""

    linear: tuple[LinearCorrection, LinearCorrection, LinearCorrection, LinearCorrection]
    servos: tuple[ServoCorrection, ServoCorrection, ServoCorrection, ServoCorrection]

    def __post_init__(self) -> None:
        linear, servos = tuple(self.linear), tuple(self.servos)
        if len(linear) != AXES or not all(isinstance(c, LinearCorrection) for c in linear):
            raise ValueError("linear: expected 4 LinearCorrection (axes 1..4)")
        if len(servos) != AXES or not all(isinstance(c, ServoCorrection) for c in servos):
            raise ValueError("servos: expected 4 ServoCorrection (axes 1..4)")
        object.__setattr__(self, "linear", linear)
        object.__setattr__(self, "servos", servos)

    @classmethod
    def identity(cls) -> ActuatorCorrection:
        """No correction (what an uncalibrated rig runs with); approach strategy still applies."""
        return cls(tuple(LinearCorrection() for _ in range(AXES)),  # type: ignore[arg-type]
                   tuple(ServoCorrection() for _ in range(AXES)))  # type: ignore[arg-type]

    def to_mapping(self) -> dict[str, Any]:
        """TOML-friendly: {"linear": [4 tables], "servo": [4 tables]} (axis = 1..4 in each)."""
        return {"linear": [{"axis": n + 1, **c.to_mapping()} for n, c in enumerate(self.linear)],
                "servo": [{"axis": n + 1, **c.to_mapping()} for n, c in enumerate(self.servos)]}

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> ActuatorCorrection:
        """Inverse of `to_mapping`; ValueError names a missing or unknown key."""
        if not isinstance(mapping, Mapping):
            raise ValueError(f"actuator correction: expected a mapping, got {type(mapping).__name__}")
        result = {}
        for key, kind, allowed in (("linear", LinearCorrection, {"offset_mm", "scale", "residual_rms_mm"}),
                                   ("servo", ServoCorrection, {"offset_rad", "cos_rad", "sin_rad",
                                                               "approach_direction", "approach_margin_rad",
                                                               "backlash_rad", "residual_rms_rad"})):
            tables = mapping.get(key)
            if not isinstance(tables, (list, tuple)) or len(tables) != AXES:
                raise ValueError(f"{key}: expected a list of 4 tables ([[{key}]] in TOML), axes 1..4 in order")
            items = []
            for n, table in enumerate(tables):
                if not isinstance(table, Mapping) or table.get("axis") != n + 1:
                    raise ValueError(f"{key}[{n}]: expected a table with axis = {n + 1}")
                unknown = sorted(set(table) - allowed - {"axis"})
                if unknown:
                    raise ValueError(f"{key}[{n}] (axis {n + 1}): unknown key(s) {unknown}; allowed {sorted(allowed)}")
                items.append(kind(**{k: v for k, v in table.items() if k != "axis"}))
            result[key] = tuple(items)
        return cls(result["linear"], result["servo"])  # type: ignore[arg-type]


def fit_servo_correction(commanded_rad: ArrayLike, measured_rad: ArrayLike, *, harmonics: int = DEFAULT_HARMONICS,
                         approach_direction: int = 1, backlash_rad: float = 0.0,
                         approach_margin_rad: float | None = None) -> ServoCorrection:
    """Least-squares fit of e(c) = measured − commanded by an offset and harmonics 1..K of c.

    commanded_rad, measured_rad: (N,) the sweep (every point approached travelling
    `approach_direction`, as §5.1's test took the slack out the same way); N ≥ 2K + 2 so the fit
    has a residual to report. measured is the true output angle in the drive's frame (unwrapped
    near the commanded one). approach_margin_rad defaults to the measured backlash + 1°
    (at least DEFAULT_APPROACH_MARGIN_RAD if no backlash was measured).
    """
    c = np.asarray(commanded_rad, float).ravel()
    m = np.asarray(measured_rad, float).ravel()
    if c.shape != m.shape:
        raise ValueError(f"measured_rad: expected the shape of commanded_rad {c.shape}, got {m.shape}")
    if isinstance(harmonics, bool) or not isinstance(harmonics, int) or harmonics < 0:
        raise ValueError(f"harmonics: expected an integer >= 0, got {harmonics!r}")
    if len(c) < 2 * harmonics + 2:
        raise ValueError(f"commanded_rad: {harmonics} harmonics need at least {2 * harmonics + 2} sweep points, "
                         f"got {len(c)}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(m))):
        raise ValueError("commanded_rad, measured_rad: must be finite")
    error = m - c
    # the measured angle is only known modulo a turn: bring each error next to the offset
    error = error - 2 * math.pi * np.round((error - np.median(error)) / (2 * math.pi))
    design = _fourier_design(c, harmonics)
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise ValueError(f"commanded_rad: the sweep's angles cannot separate {harmonics} harmonics "
                         "(spread them over the turn, e.g. 36° steps)")
    solution, *_ = np.linalg.lstsq(design, error, rcond=None)
    residual = error - design @ solution
    dof = max(len(c) - design.shape[1], 1)
    backlash = as_finite_scalar("backlash_rad", backlash_rad)
    if approach_margin_rad is None:
        approach_margin_rad = backlash + math.radians(1.0) if backlash > 0 else DEFAULT_APPROACH_MARGIN_RAD
    return ServoCorrection(
        offset_rad=float(solution[0]), cos_rad=tuple(solution[1:1 + harmonics]),
        sin_rad=tuple(solution[1 + harmonics:]), approach_direction=approach_direction,
        approach_margin_rad=approach_margin_rad, backlash_rad=backlash,
        residual_rms_rad=float(math.sqrt(np.sum(residual**2) / dof)))


def fit_linear_correction(commanded_mm: ArrayLike, measured_mm: ArrayLike, *, fit_scale: bool = False) -> LinearCorrection:
    """Least-squares offset (and scale if `fit_scale`) of measured vs commanded positions (N,).

    Default offset only: Table 5.1's error is a per-move offset (§6.1); with ten 15 mm steps a
    fitted scale's own uncertainty (σ/(spread·√N) ≈ 0.002 for axis 4) would put ~0.3 mm of noise at
    full travel for a scale error nobody measured.
    """
    c = np.asarray(commanded_mm, float).ravel()
    m = np.asarray(measured_mm, float).ravel()
    if c.shape != m.shape:
        raise ValueError(f"measured_mm: expected the shape of commanded_mm {c.shape}, got {m.shape}")
    need = 3 if fit_scale else 2
    if len(c) < need:
        raise ValueError(f"commanded_mm: need at least {need} points, got {len(c)}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(m))):
        raise ValueError("commanded_mm, measured_mm: must be finite")
    if fit_scale:
        design = np.column_stack([np.ones_like(c), c])
        (offset, scale), *_ = np.linalg.lstsq(design, m, rcond=None)
    else:
        offset, scale = float(np.mean(m - c)), 1.0
    residual = m - (offset + scale * c)
    dof = max(len(c) - (2 if fit_scale else 1), 1)
    return LinearCorrection(float(offset), float(scale), float(math.sqrt(np.sum(residual**2) / dof)))


class CorrectedDriveTargets(NamedTuple):
    """linear_mm (4,), servo_rad (4,): the commands; approach_servo_rad (4,): where a servo goes
    first (equal to servo_rad where needs_approach is False); clamped (2, 4) bool: linear (row 0)
    and servo (row 1) commands pulled back inside the given ranges."""

    linear_mm: NDArray[np.float64]
    servo_rad: NDArray[np.float64]
    approach_servo_rad: NDArray[np.float64]
    needs_approach: NDArray[np.bool_]
    clamped: NDArray[np.bool_]


def _ranges(name: str, value: ArrayLike | None) -> NDArray[np.float64] | None:
    if value is None:
        return None
    ranges = as_array(name, value, (4, 2))
    if np.any(ranges[:, 0] > ranges[:, 1]):
        raise ValueError(f"{name}: each row must be (min, max) with min <= max")
    return ranges


def corrected_drive_targets(correction: ActuatorCorrection, linear_mm: ArrayLike, servo_rad: ArrayLike, *,
                            current_servo_rad: ArrayLike | None = None,
                            linear_range_mm: ArrayLike | None = None,
                            servo_range_rad: ArrayLike | None = None) -> CorrectedDriveTargets:
    """Drive commands that land at the wanted TRUE drive positions `linear_mm` (4,), `servo_rad` (4,)
    (as `core.effector.actuator_targets_from_joints` returns them), and the servo approach.

    A servo whose move would not end travelling `approach_direction` by at least its
    `approach_margin_rad` (or whose current angle is unknown: `current_servo_rad` None) gets
    `needs_approach`: visit `approach_servo_rad` = command − direction·margin first, then the
    command, so the gear flank the calibration used is in contact at the end (Table 5.3's
    backlash then never shows). A servo already at its command (within 1e-9 rad) needs none.
    Ranges (4, 2) (min, max per axis) clamp commands and approach angles; where a range leaves
    less than the margin (a target at its limit approached from the wrong side), the approach is
    as far as the limit allows and some backlash may remain.
    """
    if not isinstance(correction, ActuatorCorrection):
        raise ValueError(f"correction: expected an ActuatorCorrection, got {type(correction).__name__}")
    linear = as_array("linear_mm", linear_mm, (4,))
    servo = as_array("servo_rad", servo_rad, (4,))
    current = None if current_servo_rad is None else as_array("current_servo_rad", current_servo_rad, (4,))
    linear_range = _ranges("linear_range_mm", linear_range_mm)
    servo_range = _ranges("servo_range_rad", servo_range_rad)

    linear_cmd = np.array([c.command_for(x) for c, x in zip(correction.linear, linear)], float)
    servo_cmd = np.array([c.command_for(a) for c, a in zip(correction.servos, servo)], float)
    clamped = np.zeros((2, 4), bool)
    if linear_range is not None:
        limited = np.clip(linear_cmd, linear_range[:, 0], linear_range[:, 1])
        clamped[0] = limited != linear_cmd
        linear_cmd = limited
    if servo_range is not None:
        limited = np.clip(servo_cmd, servo_range[:, 0], servo_range[:, 1])
        clamped[1] = limited != servo_cmd
        servo_cmd = limited

    approach = servo_cmd.copy()
    needs = np.zeros(4, bool)
    for i, c in enumerate(correction.servos):
        d, margin = c.approach_direction, c.approach_margin_rad
        if current is not None:
            travel = d * (servo_cmd[i] - current[i])
            if abs(servo_cmd[i] - current[i]) <= 1e-9 or travel >= margin:
                continue
        needs[i] = True
        approach[i] = servo_cmd[i] - d * margin
        if servo_range is not None:
            approach[i] = min(max(approach[i], servo_range[i, 0]), servo_range[i, 1])
    return CorrectedDriveTargets(linear_cmd, servo_cmd, approach, needs, clamped)
