"""Teat tracking on a moving platform: a rotary parlour turning at a known angular speed.

The thesis's rig was stationary and left the carousel's motion "to be added to the model at a
later stage" (§4.2.1). On a rotary parlour the cow's stall turns about the vertical axis through
the platform centre at ω rad/s, so a teat that is still relative to its stall moves on an arc of
radius ‖p − c‖ in the robot frame — not a constant velocity, and the constant-velocity model's
error grows with the square of the look-ahead (centripetal acceleration ω²r; 0.1 rad/s ×
1.5 m gives 15 mm/s², 7.5 mm of error one second ahead).

Model: a rotating `stall` frame that coincides with the robot frame at reference_time_s and
turns with the platform, T_robot_stall(t) = Trans(c) · Rot(z, ω (t − t_ref)) · Trans(−c).
Measurements are mapped into the stall frame (points and covariances), the ordinary
constant-velocity filter runs there (it now only has to follow the cow's own motion relative
to her stall), and predictions are mapped back with the rotation at the future time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.frames import invert_transform, make_transform, rotation_z, transform_points
from core.tracking.kalman import TeatEstimate, TeatTracker, as_measurement_cov
from core.tracking.constant_velocity import TEAT_COUNT
from core.validation import as_array, as_finite_scalar, as_points

__all__ = ["RotaryPlatform", "PlatformTracker", "StallPrediction"]

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RotaryPlatform:
    """A platform turning at omega_rad_s (positive: anticlockwise seen from above) about the
    vertical axis through centre_mm (robot frame; its z is irrelevant)."""

    omega_rad_s: float
    centre_mm: NDArray[np.float64]
    reference_time_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "omega_rad_s", as_finite_scalar("omega_rad_s", self.omega_rad_s))
        object.__setattr__(self, "centre_mm", as_array("centre_mm", self.centre_mm, (3,)).copy())
        object.__setattr__(self, "reference_time_s", as_finite_scalar("reference_time_s", self.reference_time_s))

    @classmethod
    def from_radius(
        cls, omega_rad_s: float, radius_mm: float, udder_centroid_mm: ArrayLike, *, reference_time_s: float = 0.0
    ) -> RotaryPlatform:
        """The platform whose centre is radius_mm beyond the udder along the robot's +x.

        The robot stands outside the platform and reaches in between the hind legs, so the
        cow faces the centre and the robot's x axis (forward, toward the cow) points at it.
        """
        r = as_finite_scalar("radius_mm", radius_mm, positive=True)
        centroid = as_array("udder_centroid_mm", udder_centroid_mm, (3,))
        return cls(omega_rad_s, centroid + np.array([r, 0.0, 0.0]), reference_time_s)

    def angle_rad(self, time_s: float) -> float:
        return self.omega_rad_s * (as_finite_scalar("time_s", time_s) - self.reference_time_s)

    def T_robot_stall(self, time_s: float) -> NDArray[np.float64]:
        """(4, 4) pose of the turning stall frame in the robot frame at time_s."""
        R = rotation_z(self.angle_rad(time_s))
        c = self.centre_mm
        return make_transform(R, c - R @ c)

    def carry(self, points_mm: ArrayLike, from_s: float, to_s: float) -> NDArray[np.float64]:
        """(N, 3) points fixed to the platform, seen at clock time from_s, where they are at to_s
        (rotation by ω (to_s − from_s) about the centre) — e.g. a camera reading `latency` old
        brought to now with the platform's own angle."""
        points = as_points("points_mm", points_mm)
        a = self.omega_rad_s * (as_finite_scalar("to_s", to_s) - as_finite_scalar("from_s", from_s))
        return (points - self.centre_mm) @ rotation_z(a).T + self.centre_mm

    def carried_velocity_mm_s(self, points_mm: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) velocity of points fixed to the platform: ω ẑ × (p − c)."""
        points = as_points("points_mm", points_mm)
        return self.omega_rad_s * np.cross(_UP, points - self.centre_mm)


@dataclass(frozen=True)
class StallPrediction:
    """Where the teats seen at one instant will be at another, carried by the turning platform.

    `tips_mm` (4, 3) were measured (robot frame) at clock time `measured_at_s`, with the stall
    wherever it then was (upstream, coming in); calling the prediction with a time t gives the
    same stall-relative points at t: T_robot_stall(t) · T_robot_stall(measured_at_s)⁻¹ · tips.
    The cow's own motion in her stall (sway) is not predicted. `hock_width_mm`: her record's width
    at the hocks, if the herd records it (Table 2.1) — the planner's band between her legs uses it.
    """

    platform: RotaryPlatform
    tips_mm: NDArray[np.float64]
    measured_at_s: float
    hock_width_mm: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "tips_mm", as_array("tips_mm", self.tips_mm, (TEAT_COUNT, 3)).copy())
        object.__setattr__(self, "measured_at_s", as_finite_scalar("measured_at_s", self.measured_at_s))
        if self.hock_width_mm is not None:
            object.__setattr__(self, "hock_width_mm",
                               as_finite_scalar("hock_width_mm", self.hock_width_mm, positive=True))
        T = self.platform.T_robot_stall(self.measured_at_s)
        object.__setattr__(self, "_tips_stall", transform_points(invert_transform(T), self.tips_mm))

    def __call__(self, time_s: float) -> NDArray[np.float64]:
        # Called hundreds of times per plan: plain numpy (the inputs were checked on construction).
        p = self.platform
        a = p.omega_rad_s * (float(time_s) - p.reference_time_s)
        c, s = math.cos(a), math.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return (self._tips_stall - p.centre_mm) @ R.T + p.centre_mm  # type: ignore[attr-defined]


@dataclass
class PlatformTracker:
    """The teat tracker in the platform's turning frame; robot-frame measurements in and out."""

    platform: RotaryPlatform
    tracker: TeatTracker
    _last_time_s: float | None = field(init=False, default=None)

    def update(
        self,
        tips_mm: ArrayLike,
        time_s: float,
        *,
        measurement_cov_mm2: ArrayLike | None = None,
        visible: ArrayLike | None = None,
    ) -> TeatEstimate:
        """As TeatTracker.update, with robot-frame tips (4, 3) and covariance; returns robot frame."""
        tips = as_array("tips_mm", tips_mm, (TEAT_COUNT, 3))
        t = as_finite_scalar("time_s", time_s)
        T_robot_stall = self.platform.T_robot_stall(t)
        R = T_robot_stall[:3, :3]
        tips_stall = transform_points(invert_transform(T_robot_stall), tips)
        cov = None
        if measurement_cov_mm2 is not None:
            cov = _rotate_cov12(as_measurement_cov("measurement_cov_mm2", measurement_cov_mm2), R.T)
        elif self.tracker.measurement_cov_mm2 is None:
            raise ValueError("measurement_cov_mm2: give one to the tracker or to this update")
        else:
            # The tracker's default covariance is in the robot frame; it turns with the stall.
            cov = _rotate_cov12(np.asarray(self.tracker.measurement_cov_mm2), R.T)
        estimate = self.tracker.update(tips_stall, t, measurement_cov_mm2=cov, visible=visible)
        self._last_time_s = t
        return self._to_robot(estimate)

    def predict_at(self, time_s: float) -> TeatEstimate:
        """Each teat's robot-frame position (and covariance, velocity) at a future time_s —
        e.g. the moment the cups arrive."""
        return self._to_robot(self.tracker.predict_at(time_s))

    def _to_robot(self, estimate: TeatEstimate) -> TeatEstimate:
        T = self.platform.T_robot_stall(estimate.time_s)
        R = T[:3, :3]
        positions = transform_points(T, estimate.positions_mm)
        velocities = estimate.velocities_mm_s @ R.T + self.platform.carried_velocity_mm_s(positions)
        covs = np.einsum("ij,njk,lk->nil", R, estimate.position_cov_mm2, R)
        return TeatEstimate(estimate.time_s, positions, velocities, covs, estimate.nis, estimate.initialised)


def _rotate_cov12(cov12: NDArray[np.float64], R: NDArray[np.float64]) -> NDArray[np.float64]:
    big = np.kron(np.eye(TEAT_COUNT), R)
    return big @ cov12 @ big.T
