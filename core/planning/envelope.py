"""The region between the hind legs (thesis §1.4.1, §2.1.1, Table 2.1) and the effector's outline.

The robot reaches the udder from behind, between the hind legs (§1.1). Along the cow's
centreline (direction φ of the teats, `core.placement`) the legs occupy a band from
`legs_from_behind_rear_teats_mm` to `legs_to_behind_rear_teats_mm` behind the rearmost rear
teat; every part of the effector inside that band must stay within ±half_width_mm of the
centreline (Table 2.1: 115 mm at the hocks for the narrowest cow). Behind the band (outside
the stall), in front of it (under the udder) and wholly beyond the legs' outer sides
(±outer_half_width_mm, beside the cow) the arms may unfold.

The effector is represented by points with radii, in the flange frame (core/effector.py):
each cup opening (a circle of the cup radius), each revolute axis, four points along each
revolute link, and the chassis outline (±chassis_half_width_mm between the extreme revolute
axis positions at home). A part counts as inside the band if its circle overlaps the band;
it then must satisfy |lateral| + radius ≤ half_width_mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants
from core.placement import REAR_PAIR
from core.validation import as_array, as_finite_scalar

__all__ = ["LegsEnvelope", "legs_envelope", "effector_parts_flange", "envelope_violations", "folded_front_extent_mm"]

_TOL_MM = 1e-6
_LINK_FRACTIONS = (0.2, 0.4, 0.6, 0.8)
_CHASSIS_STEP_MM = 20.0


@dataclass(frozen=True, eq=False)
class LegsEnvelope:
    """The legs band in the robot frame: origin_xy_mm (2,) on the centreline, direction φ (rad),
    band [s_from_mm, s_to_mm] along the centreline from the origin; between the legs a part must
    stay within ±half_width_mm; a part wholly beyond ±outer_half_width_mm is beside the cow."""

    origin_xy_mm: NDArray[np.float64]
    phi_rad: float
    s_from_mm: float
    s_to_mm: float
    half_width_mm: float
    outer_half_width_mm: float = math.inf
    track_t_s: NDArray[np.float64] | None = None
    track_origin_xy_mm: NDArray[np.float64] | None = None
    track_phi_rad: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_xy_mm", as_array("origin_xy_mm", self.origin_xy_mm, (2,)))
        object.__setattr__(self, "phi_rad", as_finite_scalar("phi_rad", self.phi_rad))
        object.__setattr__(self, "half_width_mm", as_finite_scalar("half_width_mm", self.half_width_mm, positive=True))
        if not float(self.outer_half_width_mm) > self.half_width_mm:
            raise ValueError(f"outer_half_width_mm: must be wider than half_width_mm, got {self.outer_half_width_mm}")
        object.__setattr__(self, "outer_half_width_mm", float(self.outer_half_width_mm))
        if self.track_t_s is not None:
            t = as_array("track_t_s", self.track_t_s, (None,))
            if t.size < 2 or np.any(np.diff(t) <= 0):
                raise ValueError("track_t_s: need at least two increasing times")
            object.__setattr__(self, "track_t_s", t)
            object.__setattr__(self, "track_origin_xy_mm",
                               as_array("track_origin_xy_mm", self.track_origin_xy_mm, (t.size, 2)))
            object.__setattr__(self, "track_phi_rad", np.unwrap(as_array("track_phi_rad", self.track_phi_rad, (t.size,))))

    @property
    def moving(self) -> bool:
        """True if the band moves with the stall (a rotary platform): then it has a track over time."""
        return self.track_t_s is not None

    def frame_at(self, times_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(origins (N, 2), φ (N,)) of the band at clock times (N,): interpolated along its track
        (held beyond its ends), or the fixed origin and φ."""
        t = np.atleast_1d(np.asarray(times_s, float))
        if self.track_t_s is None:
            return np.broadcast_to(self.origin_xy_mm, (t.size, 2)), np.full(t.size, self.phi_rad)
        origin = np.column_stack([np.interp(t, self.track_t_s, self.track_origin_xy_mm[:, k]) for k in range(2)])
        return origin, np.interp(t, self.track_t_s, self.track_phi_rad)

    def along_lateral_at(self, xy_mm: NDArray[np.float64],
                         times_s: ArrayLike | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(along, lateral) of points (N, P, 2), sample n taken at times_s[n] (None: the fixed band)."""
        xy = np.asarray(xy_mm, float)
        if times_s is None or not self.moving:
            return self.along_lateral(xy)
        origin, phi = self.frame_at(times_s)
        d = xy - origin[:, None, :]
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        return d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c

    def axis_at(self, time_s: float) -> NDArray[np.float64]:
        """(2,) unit vector along the centreline at a clock time (the track's, or the fixed one)."""
        _, phi = self.frame_at([time_s])
        return np.array([math.cos(float(phi[0])), math.sin(float(phi[0]))])

    def T_robot_stall(self, times_s: ArrayLike) -> NDArray[np.float64]:
        """(N, 4, 4) pose of the stall frame at clock times (N,): the rigid motion (yaw about z and
        a horizontal translation) carrying the band from its reference pose (origin_xy_mm, phi_rad)
        to where its track has it; the identity for a fixed band. A point fixed to the cow is
        p_robot(t) = T_robot_stall(t) @ p_stall, with p_stall its robot-frame position when the
        band was at its reference pose (core/planning/application_targets.py: at the predicted arrival)."""
        t = np.atleast_1d(np.asarray(times_s, float))
        origin, phi = self.frame_at(t)
        yaw = phi - self.phi_rad
        c, s = np.cos(yaw), np.sin(yaw)
        out = np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        o = self.origin_xy_mm
        out[:, 0, 3] = origin[:, 0] - (c * o[0] - s * o[1])
        out[:, 1, 3] = origin[:, 1] - (s * o[0] + c * o[1])
        return out

    def with_track(self, times_s: ArrayLike, origins_xy_mm: ArrayLike, phis_rad: ArrayLike) -> LegsEnvelope:
        """The same band (offsets relative to its origin) carried along a track of origins and φ."""
        return LegsEnvelope(self.origin_xy_mm, self.phi_rad, self.s_from_mm, self.s_to_mm, self.half_width_mm,
                            self.outer_half_width_mm, np.asarray(times_s, float), np.asarray(origins_xy_mm, float),
                            np.asarray(phis_rad, float))
        if not as_finite_scalar("s_from_mm", self.s_from_mm) < as_finite_scalar("s_to_mm", self.s_to_mm):
            raise ValueError(f"s_from_mm: the band must run forwards, got [{self.s_from_mm}, {self.s_to_mm}]")

    @property
    def axis(self) -> NDArray[np.float64]:
        """(2,) unit vector along the centreline (rear to front)."""
        return np.array([math.cos(self.phi_rad), math.sin(self.phi_rad)])

    def along_lateral(self, xy_mm: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(along, lateral) coordinates of points (..., 2) relative to the centreline."""
        d = np.asarray(xy_mm, float) - self.origin_xy_mm
        c, s = math.cos(self.phi_rad), math.sin(self.phi_rad)
        return d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c

    def point_at(self, along_mm: float, lateral_mm: float = 0.0) -> NDArray[np.float64]:
        c, s = math.cos(self.phi_rad), math.sin(self.phi_rad)
        return self.origin_xy_mm + along_mm * np.array([c, s]) + lateral_mm * np.array([-s, c])


def legs_envelope(teats_robot_mm: ArrayLike, phi_rad: float, *, half_width_mm: float,
                  legs_from_behind_rear_teats_mm: float, legs_to_behind_rear_teats_mm: float,
                  outer_half_width_mm: float = math.inf) -> LegsEnvelope:
    """The band for four teats (4, 3): centreline through their centroid along φ (the placement's)."""
    teats = as_array("teats_robot_mm", teats_robot_mm, (4, 3))
    origin = teats[:, :2].mean(axis=0)
    probe = LegsEnvelope(origin, phi_rad, -1.0, 0.0, half_width_mm)
    along, _ = probe.along_lateral(teats[list(REAR_PAIR), :2])
    rearmost = float(along.min())
    return LegsEnvelope(origin, phi_rad, rearmost - legs_from_behind_rear_teats_mm,
                        rearmost - legs_to_behind_rear_teats_mm, half_width_mm, outer_half_width_mm)


def _chassis_points(constants: EffectorConstants) -> NDArray[np.float64]:
    xs = [arm.x_O_mm for arm in constants.arms]
    x_lo, x_hi = min(xs), max(xs)
    count = max(2, int(math.ceil((x_hi - x_lo) / _CHASSIS_STEP_MM)) + 1)
    x = np.linspace(x_lo, x_hi, count)
    w = constants.chassis_half_width_mm
    return np.concatenate([np.column_stack([x, np.full(count, w)]), np.column_stack([x, np.full(count, -w)])])


def effector_parts_flange(constants: EffectorConstants, x_L_mm: ArrayLike,
                          theta_rad: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(points (N, P, 2) in the flange frame, radii (P,)) for N joint states x_L (N, 4), θ (N, 4)."""
    x_L = np.atleast_2d(np.asarray(x_L_mm, float))
    theta = np.atleast_2d(np.asarray(theta_rad, float))
    if x_L.shape[1:] != (4,) or theta.shape != x_L.shape:
        raise ValueError(f"x_L_mm, theta_rad: expected matching shapes (N, 4), got {x_L.shape}, {theta.shape}")
    n = x_L.shape[0]
    x_O = np.array([a.x_O_mm for a in constants.arms])
    y_O = np.array([a.y_O_mm for a in constants.arms])
    h = np.array([a.h_mm for a in constants.arms])
    s = np.array([a.s for a in constants.arms], float)
    axis_x = x_O + s * x_L  # (N, 4)
    axis_y = np.broadcast_to(y_O, axis_x.shape)
    cup_x = axis_x + h * np.cos(theta)
    cup_y = axis_y + h * np.sin(theta)
    parts = [np.stack([cup_x, cup_y], axis=-1), np.stack([axis_x, axis_y], axis=-1)]
    radii = [np.full(4, constants.cup_radius_mm), np.zeros(4)]
    for f in _LINK_FRACTIONS:
        parts.append(np.stack([axis_x + f * (cup_x - axis_x), axis_y + f * (cup_y - axis_y)], axis=-1))
        radii.append(np.zeros(4))
    chassis = _chassis_points(constants)
    parts.append(np.broadcast_to(chassis, (n,) + chassis.shape))
    radii.append(np.zeros(len(chassis)))
    return np.concatenate(parts, axis=1), np.concatenate(radii)


def folded_front_extent_mm(constants: EffectorConstants) -> float:
    """How far ahead of the toolplate (flange +x) the folded effector reaches, cup radius included."""
    x_L = np.array([a.linear_home_mm for a in constants.arms])
    theta = np.array([a.theta_home_rad for a in constants.arms])
    points, radii = effector_parts_flange(constants, x_L, theta)
    return float(np.max(points[0, :, 0] + radii))


def envelope_violations(envelope: LegsEnvelope, constants: EffectorConstants, T_robot_flange: ArrayLike,
                        x_L_mm: ArrayLike, theta_rad: ArrayLike, *,
                        margin_mm: float = 0.0, along_margin_mm: float = 0.0, times_s: ArrayLike | None = None,
                        ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Per sample: (violated (N,), worst excess mm (N,)) of the band rule.

    T_robot_flange (N, 4, 4), x_L_mm (N, 4), theta_rad (N, 4). The excess is how far the widest
    part inside the band pokes out of ±(half_width_mm − margin_mm) (≤ 0 when the sample is fine);
    along_margin_mm lengthens the band at both ends (a margin for sampling a moving effector);
    times_s (N,): the clock time of each sample, needed for a band that moves with the stall.
    """
    T = np.asarray(T_robot_flange, float).reshape(-1, 4, 4)
    points, radii = effector_parts_flange(constants, x_L_mm, theta_rad)
    if points.shape[0] != T.shape[0]:
        raise ValueError(f"T_robot_flange: {T.shape[0]} poses for {points.shape[0]} joint states")
    px, py = points[..., 0], points[..., 1]
    xy = np.stack([T[:, 0, 0, None] * px + T[:, 0, 1, None] * py + T[:, 0, 3, None],
                   T[:, 1, 0, None] * px + T[:, 1, 1, None] * py + T[:, 1, 3, None]], axis=-1)
    if envelope.moving and times_s is None:
        raise ValueError("times_s: the legs band moves with the stall; give the time of each sample")
    along, lateral = envelope.along_lateral_at(xy, times_s)
    in_band = ((along + radii >= envelope.s_from_mm - along_margin_mm) & (along - radii <= envelope.s_to_mm + along_margin_mm)
               & (np.abs(lateral) - radii < envelope.outer_half_width_mm))
    excess = np.where(in_band, np.abs(lateral) + radii - (envelope.half_width_mm - margin_mm), -np.inf)
    worst = excess.max(axis=1)
    return worst > _TOL_MM, worst
