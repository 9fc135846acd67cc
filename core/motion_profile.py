"""Trapezoidal (or triangular) velocity profiles: how long a move takes and where it is.

A move of distance d with speed limit v and acceleration a accelerates at a, cruises at v,
and decelerates at a. If d is too short to reach v, the profile is a triangle with peak
sqrt(a·d). Units are whatever the caller uses consistently (mm, mm/s, mm/s²; rad, rad/s, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from core.validation import as_finite_scalar


@dataclass(frozen=True)
class TrapezoidalProfile:
    distance: float
    max_speed: float
    acceleration: float

    def __post_init__(self) -> None:
        as_finite_scalar("distance", self.distance)
        if self.distance < 0:
            raise ValueError(f"distance: must be >= 0 (the magnitude of the move), got {self.distance}")
        as_finite_scalar("max_speed", self.max_speed, positive=True)
        as_finite_scalar("acceleration", self.acceleration, positive=True)

    @cached_property  # the profile is frozen: computed once (it is asked at every sample)
    def peak_speed(self) -> float:
        return min(self.max_speed, math.sqrt(self.acceleration * self.distance))

    @cached_property
    def accel_time_s(self) -> float:
        return self.peak_speed / self.acceleration

    @cached_property
    def cruise_time_s(self) -> float:
        accel_distance = self.peak_speed**2 / self.acceleration  # both ramps together
        return max(0.0, (self.distance - accel_distance) / self.max_speed) if self.peak_speed > 0 else 0.0

    @cached_property
    def duration_s(self) -> float:
        return 2.0 * self.accel_time_s + self.cruise_time_s

    def position_at(self, t_s: float) -> float:
        """Distance travelled at time t (clamped to [0, duration])."""
        t = min(max(float(t_s), 0.0), self.duration_s)
        ta, tc, v, a = self.accel_time_s, self.cruise_time_s, self.peak_speed, self.acceleration
        if t <= ta:
            return 0.5 * a * t * t
        if t <= ta + tc:
            return 0.5 * a * ta * ta + v * (t - ta)
        remaining = self.duration_s - t
        return self.distance - 0.5 * a * remaining * remaining

    def speed_at(self, t_s: float) -> float:
        t = float(t_s)
        if t <= 0 or t >= self.duration_s:
            return 0.0
        ta, tc = self.accel_time_s, self.cruise_time_s
        if t <= ta:
            return self.acceleration * t
        if t <= ta + tc:
            return self.peak_speed
        return self.acceleration * (self.duration_s - t)


def move_duration_s(distance: float, max_speed: float, acceleration: float) -> float:
    """Duration of a point-to-point move of |distance| under the limits."""
    return TrapezoidalProfile(abs(float(distance)), max_speed, acceleration).duration_s
