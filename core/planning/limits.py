"""Motion limits and fixed positions the planner works with (config/motion.toml).

Every duration in a plan comes from these numbers (trapezoidal profiles, `core.motion_profile`),
and every benchmark prints them (`MotionLimits.describe()`), so a faster cycle time can always
be traced to the configuration it ran with. The defaults and their reasoning live in
config/motion.toml; this module only validates and carries them.

Speeds are sent to the devices as numbers (the robot's "fast"/"slow" of thesis Table A.2 name
the two classes of move; the planner sends `robot_fast_speed_mm_s` / `robot_slow_speed_mm_s`).
The accelerations are NOT sent to the robot controller (the AX controller and its twin use their
own, `drivers/sim/robot_physics.py`); they must match the controller's setting for the planned
durations to be what the devices do.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["MotionLimits"]

# (section, key in the TOML, field name, unit conversion to the field's unit, must be > 0)
_SCALARS: tuple[tuple[str, str, str, float, bool], ...] = (
    ("robot", "fast_speed_mm_s", "robot_fast_speed_mm_s", 1.0, True),
    ("robot", "slow_speed_mm_s", "robot_slow_speed_mm_s", 1.0, True),
    ("robot", "acceleration_mm_s2", "robot_acceleration_mm_s2", 1.0, True),
    ("robot", "rotation_radius_mm", "robot_rotation_radius_mm", 1.0, True),
    ("linear", "speed_mm_s", "linear_speed_mm_s", 1.0, True),
    ("linear", "acceleration_mm_s2", "linear_acceleration_mm_s2", 1.0, True),
    ("servo", "speed_deg_s", "servo_speed_rad_s", math.pi / 180.0, True),
    ("servo", "acceleration_deg_s2", "servo_acceleration_rad_s2", math.pi / 180.0, True),
    ("application", "clearance_mm", "clearance_mm", 1.0, False),
    ("application", "stroke_mm", "stroke_mm", 1.0, True),
    ("application", "vacuum_on_s", "vacuum_on_s", 1.0, False),
    ("application", "vacuum_release_s", "vacuum_release_s", 1.0, False),
    ("application", "attachment_check_s", "attachment_check_s", 1.0, False),
    ("application", "teat_movement_abort_mm", "teat_movement_abort_mm", 1.0, True),
    ("application", "teat_watch_max_age_s", "teat_watch_max_age_s", 1.0, True),
    ("application", "reattach_attempts", "reattach_attempts", 1.0, False),
    ("application", "reattach_offset_mm", "reattach_offset_mm", 1.0, True),
    ("application", "abort_when_cups_missed", "abort_when_cups_missed", 1.0, True),
    ("stand", "phi_deg", "stand_phi_rad", math.pi / 180.0, False),
    ("stand", "approach_below_mm", "stand_approach_below_mm", 1.0, True),
    ("stand", "lift_mm", "stand_lift_mm", 1.0, True),
    ("stand", "lift_slow_mm", "stand_lift_slow_mm", 1.0, True),
    ("transfer", "speed_mm_s", "robot_transfer_speed_mm_s", 1.0, True),
    ("transfer", "zone_rear_x_mm", "cow_zone_rear_x_mm", 1.0, False),
    ("transfer", "zone_centre_y_mm", "cow_zone_centre_y_mm", 1.0, False),
    ("transfer", "zone_half_width_mm", "cow_zone_half_width_mm", 1.0, True),
    ("neutral", "phi_deg", "neutral_phi_rad", math.pi / 180.0, False),
    ("envelope", "half_width_mm", "envelope_half_width_mm", 1.0, True),
    ("envelope", "legs_outer_half_width_mm", "legs_outer_half_width_mm", 1.0, True),
    ("envelope", "legs_from_behind_rear_teats_mm", "legs_from_behind_rear_teats_mm", 1.0, True),
    ("envelope", "legs_to_behind_rear_teats_mm", "legs_to_behind_rear_teats_mm", 1.0, False),
    ("envelope", "entry_margin_mm", "entry_margin_mm", 1.0, False),
    ("envelope", "sample_dt_s", "envelope_sample_dt_s", 1.0, True),
    ("envelope", "hock_margin_mm", "hock_margin_mm", 1.0, False),
    ("rotary", "track_speed_mm_s", "track_speed_mm_s", 1.0, True),
    ("rotary", "track_speed_max_mm_s", "track_speed_max_mm_s", 1.0, True),
    ("rotary", "track_segment_s", "track_segment_s", 1.0, True),
    ("latency", "planning_s", "planning_latency_s", 1.0, True),
)
# Coordinates, not sizes: any sign (a stall off the robot's axis, a cow upstream on a platform).
_SIGNED_KEYS = frozenset({"zone_centre_y_mm"})
_POINTS: tuple[tuple[str, str, str], ...] = (
    ("stand", "contact_flange_xyz_mm", "stand_contact_flange_xyz_mm"),
    ("neutral", "flange_xyz_mm", "neutral_flange_xyz_mm"),
)
_BOOLS: tuple[tuple[str, str, str], ...] = (
    ("park", "at_stand", "park_at_stand"),
    ("envelope", "per_cow_hock_width", "per_cow_hock_width"),
    ("rotary", "follow_stall", "rotary_follow_stall"),
    ("rotary", "conveyor_tracking", "rotary_conveyor_tracking"),
)


@dataclass(frozen=True, eq=False)
class MotionLimits:
    """Speeds, accelerations, application geometry and fixed positions (mm, rad, s).

    Robot: `robot_fast_speed_mm_s` for every transfer (near the animal too), `robot_slow_speed_mm_s`
    for contact moves (the cup stand, the application rise); `robot_acceleration_mm_s2` of the
    controller; `robot_rotation_radius_mm`: a pure rotation is paced as if a point this far from
    the flange moved (the controller's / twin's equivalent length).
    Linear axes: one coordinated move of the four axes at `linear_speed_mm_s` along the 4-D path,
    no axis faster than it or accelerating harder than `linear_acceleration_mm_s2` (grbl's planner).
    Servos: each output shaft at `servo_speed_rad_s`, `servo_acceleration_rad_s2`.
    Application: cups start `clearance_mm` below the lowest tip and rise `stroke_mm`;
    `vacuum_on_s` / `vacuum_release_s`: pad vacuum build-up / vent times; `attachment_check_s`:
    reading the cup sensors; `teat_movement_abort_mm`: the executor aborts when the tracked udder
    (its four teats' mean shift) moves more than this from its planned place during approach or
    application (§2.2.1);
    `teat_watch_max_age_s`: a camera tracker's newest measurement may be at most this old while the
    cups are retrieved, or the job aborts before the effector goes under the cow (the floor
    cameras lose the tips once it is there, so what it goes in on must be fresh);
    `reattach_attempts`: how many more rises the executor makes for cups whose sensor says no teat
    went in (0: none), each missed cup re-aimed `reattach_offset_mm` further along the cameras'
    line of sight, alternately beyond and short of the click (core/planning/reattach.py).
    `abort_when_cups_missed`: when at least this many cups are still missed at the top of the rise
    after the retries, the job aborts and retracts instead of releasing them: the udder is not where
    the plan put the cups (it moved while the cups hid the tips from the cameras).
    Stand: the flange pose at contact (cups on the pads, arms folded), approached from
    `stand_approach_below_mm` below and lifted `stand_lift_mm` out of the holders.
    `stand_lift_slow_mm` of the lift (the cups sliding out of their holders) are at the slow speed,
    the rest at the fast one.
    Neutral: the flange pose clear of the cow where the robot waits with the cups.
    Park (`park_at_stand`): after a job whose cups all left the pads, the robot waits at the stand's
    approach pose (`stand_approach_below_mm` below the contact) instead of neutral, so the next
    retrieval starts with the slow rise into contact.
    Transfer: `robot_transfer_speed_mm_s`, the speed class of robot moves wholly outside the cow's
    zone — the region x ≥ `cow_zone_rear_x_mm` (the stall's rear rail, worst case) within
    ±`cow_zone_half_width_mm` of y = `cow_zone_centre_y_mm` (her legs' outer sides); every part of
    the effector must stay outside it by the move's stopping distance (v² / 2a), which the
    validator checks along the sampled path (core/planning/transfer.py).
    Envelope (Table 2.1): between the hind legs, from `legs_from_behind_rear_teats_mm` to
    `legs_to_behind_rear_teats_mm` behind the rearmost rear teat along the cow's centreline,
    every part of the effector must stay within ±`envelope_half_width_mm` of the centreline
    unless it is wholly beyond the legs' outer sides (±`legs_outer_half_width_mm`, the cup stand's side);
    the entry point puts the folded effector `entry_margin_mm` behind that band; the band is
    checked every `envelope_sample_dt_s` of the plan.
    Per cow: with `per_cow_hock_width` a cow whose record gives her hock width w uses
    ±(w/2 − `hock_margin_mm`) between the legs instead of the worst case ±`envelope_half_width_mm`.
    Rotary: `rotary_follow_stall` — on a moving platform the robot tracks the stall from the entry
    behind the legs to the exit (`RobotTrack` moves, core/planning/stall_tracking.py), moving relative
    to the cow at `track_speed_mm_s` (entering, leaving, lowering the cups; the rise stays at the
    slow speed), in rest-to-rest segments of at most `track_segment_s` (the static rig leaves it off);
    a cow with a wider band than the worst case is tracked faster, up to `track_speed_max_mm_s`
    (each mm of extra half-width allows 2a / v_stall mm/s more: the rest-to-rest excursion is
    ≈ v_stall·v_robot / 2a). With `rotary_conveyor_tracking` (the default) the controller tracks
    the platform itself (TRACK ON, core/planning/conveyor.py) and the track_* settings are unused.
    Latency: `planning_latency_s` is the clock time one planning call is allowed (the executor
    starts a plan it makes now no earlier than that after the request): a modelled value, so a
    plan's start never depends on how fast or busy the host is; a host slower than it makes the
    plan start late, which the executor's timeline absorbs like any other lateness.
    """

    robot_fast_speed_mm_s: float = 250.0
    robot_slow_speed_mm_s: float = 50.0
    robot_acceleration_mm_s2: float = 1000.0
    robot_rotation_radius_mm: float = 250.0
    linear_speed_mm_s: float = 50.0
    linear_acceleration_mm_s2: float = 500.0
    servo_speed_rad_s: float = math.pi
    servo_acceleration_rad_s2: float = 4.0 * math.pi
    clearance_mm: float = 30.0
    stroke_mm: float = 65.0
    vacuum_on_s: float = 0.5
    vacuum_release_s: float = 0.3
    attachment_check_s: float = 0.1
    teat_movement_abort_mm: float = 10.0
    teat_watch_max_age_s: float = 5.0
    reattach_attempts: int = 2
    reattach_offset_mm: float = 3.0
    abort_when_cups_missed: int = 3
    stand_contact_flange_xyz_mm: tuple[float, float, float] = (1250.0, 650.0, 250.0)
    stand_phi_rad: float = 0.0
    stand_approach_below_mm: float = 50.0
    stand_lift_mm: float = 80.0
    stand_lift_slow_mm: float = 30.0
    robot_transfer_speed_mm_s: float = 400.0
    cow_zone_rear_x_mm: float = 1300.0
    cow_zone_centre_y_mm: float = 57.0
    cow_zone_half_width_mm: float = 300.0
    park_at_stand: bool = True
    neutral_flange_xyz_mm: tuple[float, float, float] = (900.0, 57.0, 420.0)
    neutral_phi_rad: float = 0.0
    envelope_half_width_mm: float = 57.5
    legs_outer_half_width_mm: float = 300.0
    legs_from_behind_rear_teats_mm: float = 250.0
    legs_to_behind_rear_teats_mm: float = 40.0
    entry_margin_mm: float = 30.0
    envelope_sample_dt_s: float = 0.02
    hock_margin_mm: float = 5.0
    per_cow_hock_width: bool = True
    rotary_follow_stall: bool = False
    rotary_conveyor_tracking: bool = True
    track_speed_mm_s: float = 80.0
    track_speed_max_mm_s: float = 200.0
    track_segment_s: float = 0.6
    planning_latency_s: float = 0.1

    def __post_init__(self) -> None:
        for section, key, name, _, positive in _SCALARS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{section}.{key}: expected a finite number, got {value!r}")
            if positive and value <= 0:
                raise ValueError(f"{section}.{key}: must be > 0, got {value}")
            if not positive and value < 0 and not key.endswith("_deg") and key not in _SIGNED_KEYS:
                raise ValueError(f"{section}.{key}: must be >= 0, got {value}")
            object.__setattr__(self, name, float(value))
        if not float(self.reattach_attempts).is_integer() or self.reattach_attempts > 10:
            raise ValueError(f"application.reattach_attempts: expected a whole number 0..10, got {self.reattach_attempts}")
        object.__setattr__(self, "reattach_attempts", int(self.reattach_attempts))
        if not float(self.abort_when_cups_missed).is_integer() or not 1 <= self.abort_when_cups_missed <= 4:
            raise ValueError(f"application.abort_when_cups_missed: expected a whole number 1..4 (4: only when "
                             f"every cup missed), got {self.abort_when_cups_missed}")
        object.__setattr__(self, "abort_when_cups_missed", int(self.abort_when_cups_missed))
        for section, key, name in _POINTS:
            value = getattr(self, name)
            try:
                point = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"{section}.{key}: expected [x, y, z] in mm, got {value!r}") from None
            if len(point) != 3 or not all(math.isfinite(v) for v in point):
                raise ValueError(f"{section}.{key}: expected 3 finite numbers [x, y, z] in mm, got {value!r}")
            object.__setattr__(self, name, point)
        for section, key, name in _BOOLS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{section}.{key}: expected true or false, got {getattr(self, name)!r}")
        if self.robot_slow_speed_mm_s > self.robot_fast_speed_mm_s:
            raise ValueError(
                f"robot.slow_speed_mm_s: {self.robot_slow_speed_mm_s} is faster than robot.fast_speed_mm_s "
                f"{self.robot_fast_speed_mm_s}"
            )
        if self.stand_lift_slow_mm > self.stand_lift_mm:
            raise ValueError(
                f"stand.lift_slow_mm: {self.stand_lift_slow_mm} mm is more than the whole lift stand.lift_mm "
                f"{self.stand_lift_mm} mm"
            )
        if self.legs_to_behind_rear_teats_mm >= self.legs_from_behind_rear_teats_mm:
            raise ValueError(
                "envelope.legs_to_behind_rear_teats_mm: must be smaller than legs_from_behind_rear_teats_mm "
                f"(the band runs from {self.legs_from_behind_rear_teats_mm} mm behind the rear teats forwards), "
                f"got {self.legs_to_behind_rear_teats_mm}"
            )
        if self.legs_outer_half_width_mm <= self.envelope_half_width_mm:
            raise ValueError(
                f"envelope.legs_outer_half_width_mm: {self.legs_outer_half_width_mm} must be wider than "
                f"envelope.half_width_mm {self.envelope_half_width_mm}"
            )
        if self.stroke_mm <= self.clearance_mm:
            raise ValueError(
                f"application.stroke_mm: {self.stroke_mm} mm does not rise past the {self.clearance_mm} mm clearance; "
                "the cups would never reach the teats"
            )

    @property
    def insertion_mm(self) -> float:
        """How far the cup openings end above the lowest tip: stroke − clearance."""
        return self.stroke_mm - self.clearance_mm

    @property
    def stand_contact_xyz(self) -> NDArray[np.float64]:
        return np.array(self.stand_contact_flange_xyz_mm)

    @property
    def neutral_xyz(self) -> NDArray[np.float64]:
        return np.array(self.neutral_flange_xyz_mm)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> MotionLimits:
        """From the tables of config/motion.toml; a missing key keeps its default, an unknown one is refused.

        ValueError names the offending `section.key`.
        """
        if not isinstance(mapping, Mapping):
            raise ValueError(f"motion limits: expected a mapping (TOML tables), got {type(mapping).__name__}")
        known: dict[str, dict[str, tuple[str, str, float | None]]] = {}
        for section, key, name, scale, _ in _SCALARS:
            known.setdefault(section, {})[key] = (name, "scalar", scale)
        for section, key, name in _POINTS:
            known.setdefault(section, {})[key] = (name, "point", None)
        for section, key, name in _BOOLS:
            known.setdefault(section, {})[key] = (name, "bool", None)
        values: dict[str, Any] = {}
        for section, table in mapping.items():
            if section not in known:
                raise ValueError(f"{section}: unknown section; expected {', '.join(known)}")
            if not isinstance(table, Mapping):
                raise ValueError(f"{section}: expected a table, got {table!r:.60}")
            for key, value in table.items():
                if key not in known[section]:
                    raise ValueError(f"{section}.{key}: unknown key; expected {', '.join(known[section])}")
                name, kind, scale = known[section][key]
                if kind == "scalar":
                    if isinstance(value, bool) or not isinstance(value, (int, float)):
                        raise ValueError(f"{section}.{key}: expected a number, got {value!r}")
                    values[name] = float(value) * (scale or 1.0)
                elif kind == "point":
                    if not isinstance(value, (list, tuple)) or len(value) != 3 or any(
                            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
                        raise ValueError(f"{section}.{key}: expected [x, y, z] in mm, got {value!r}")
                    values[name] = tuple(float(v) for v in value)
                else:
                    if not isinstance(value, bool):
                        raise ValueError(f"{section}.{key}: expected true or false, got {value!r}")
                    values[name] = value
        return cls(**values)

    def to_mapping(self) -> dict[str, dict[str, Any]]:
        """The TOML-shaped tables (degrees where the file uses degrees); `from_mapping` round-trips it."""
        out: dict[str, dict[str, Any]] = {}
        for section, key, name, scale, _ in _SCALARS:
            out.setdefault(section, {})[key] = getattr(self, name) / scale
        for section, key, name in _POINTS:
            out.setdefault(section, {})[key] = list(getattr(self, name))
        for section, key, name in _BOOLS:
            out.setdefault(section, {})[key] = getattr(self, name)
        return out

    def describe(self) -> str:
        """One line per section, as a benchmark prints the limits it ran with."""
        lines = []
        for section, table in self.to_mapping().items():
            items = ", ".join(f"{k}={_fmt(v)}" for k, v in table.items())
            lines.append(f"[{section}] {items}")
        return "\n".join(lines)


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return str(value)


