"""The milking platform the robot works at: the thesis's standing stall, or a rotary parlour.

`[platform]` in the lab config (config/default.toml):
    kind = "static"                 # "static": the stall stands still (the thesis's rig)
                                    # "rotary": a turning platform; the robot controller reads its encoder
    centre_robot_mm = [x, y]        # rotary: the platform's vertical axis in the robot frame, mm
                                    # (surveyed at installation, as the cameras are calibrated)

What the console knows of a rotary platform is its axis (here) and its angular speed, read from the
platform encoder through the robot controller (`ENCODER`, docs/protocols/robot.md) — never from the
simulated world. `PlatformModel` turns those into core.tracking.platform.RotaryPlatform for the live
tracker (its filter works in the platform's frame) and for Apply (the stall predicted from the
encoder, the application run with the controller tracking the platform).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.tracking.platform import RotaryPlatform
from drivers.errors import ConfigError

__all__ = ["PlatformConfig", "PlatformModel", "KINDS", "ENCODER_REFRESH_S", "MIN_OMEGA_RAD_S"]

KINDS = ("static", "rotary")
ENCODER_REFRESH_S = 1.0     # clock seconds a read ω serves the tracker before the encoder is read again
MIN_OMEGA_RAD_S = 1e-6      # slower than this the platform stands (1 µrad/s: 6 µm/s at 6 m)


@dataclass(frozen=True)
class PlatformConfig:
    kind: str = "static"
    centre_robot_mm: tuple[float, float] | None = None

    @property
    def rotary(self) -> bool:
        return self.kind == "rotary"

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any] | None) -> PlatformConfig:
        """`[platform]` validated; errors name the field and how to fix it."""
        if table is None:
            return cls()
        if not isinstance(table, Mapping):
            raise ConfigError("platform: expected a table [platform] with kind = \"static\" or \"rotary\"")
        unknown = sorted(set(table) - {"kind", "centre_robot_mm"})
        if unknown:
            raise ConfigError(f"platform: unknown key(s) {unknown}; allowed: kind, centre_robot_mm")
        kind = table.get("kind", "static")
        if kind not in KINDS:
            raise ConfigError(f"platform.kind = {kind!r}: expected one of {', '.join(KINDS)}")
        centre = table.get("centre_robot_mm")
        if kind == "static":
            return cls("static", None)
        if centre is None:
            raise ConfigError("platform.centre_robot_mm: a rotary platform needs its axis in the robot frame, "
                              "[x, y] mm (surveyed at installation)")
        try:
            xy = tuple(float(v) for v in centre)
        except (TypeError, ValueError):
            raise ConfigError(f"platform.centre_robot_mm = {centre!r}: expected two numbers [x, y] mm") from None
        if len(xy) != 2 or not all(math.isfinite(v) for v in xy):
            raise ConfigError(f"platform.centre_robot_mm = {centre!r}: expected two finite numbers [x, y] mm")
        return cls("rotary", (xy[0], xy[1]))


class PlatformModel:
    """A rotary platform as the console knows it: the configured axis and the encoder's ω.

    `read()` asks the controller now (Apply: the stall predicted from the encoder at that instant);
    `carry(points, from_s, to_s)` is the live tracker's platform motion, with an ω at most
    ENCODER_REFRESH_S of clock time old (read again, in the caller's thread, when older)."""

    def __init__(self, config: PlatformConfig, robot: Any, clock: Any) -> None:
        if not config.rotary or config.centre_robot_mm is None:
            raise ValueError("PlatformModel: needs a rotary [platform] with centre_robot_mm")
        self.config, self.robot, self.clock = config, robot, clock
        self._lock = threading.Lock()
        self._platform: RotaryPlatform | None = None
        self._read_s = -math.inf
        self.reads = 0
        self.error: str | None = None

    @property
    def centre_mm(self) -> NDArray[np.float64]:
        x, y = self.config.centre_robot_mm  # type: ignore[misc]
        return np.array([x, y, 0.0])

    def read(self) -> RotaryPlatform:
        """The platform now, from one encoder reading (raises the driver's DeviceError, or ValueError
        for a reading that is not finite)."""
        reading = self.robot.platform_encoder()
        omega = float(reading.rate_rad_s)
        if not math.isfinite(omega) or not math.isfinite(float(reading.angle_rad)):
            raise ValueError(f"platform encoder: the reading is not finite (angle {reading.angle_rad}, rate {omega}); "
                             "check the encoder and its cable")
        platform = RotaryPlatform(omega, self.centre_mm, reference_time_s=float(reading.host_time_s))
        with self._lock:
            self._platform, self._read_s = platform, self.clock.now_s()
            self.reads += 1
            self.error = None
        return platform

    def current(self) -> RotaryPlatform | None:
        """The latest platform read within ENCODER_REFRESH_S, else read now (None if that fails)."""
        with self._lock:
            platform, age = self._platform, self.clock.now_s() - self._read_s
        if platform is not None and age <= ENCODER_REFRESH_S:
            return platform
        try:
            return self.read()
        except Exception as error:  # noqa: BLE001 - reported; the caller decides (the tracker stops on None)
            with self._lock:
                self.error = f"{type(error).__name__}: {error}"
            return platform

    def turning(self, platform: RotaryPlatform) -> bool:
        return abs(platform.omega_rad_s) >= MIN_OMEGA_RAD_S

    def carry(self, points_mm: ArrayLike, from_s: float, to_s: float) -> NDArray[np.float64]:
        platform = self.current()
        if platform is None:
            raise RuntimeError(f"the platform encoder could not be read ({self.error}): the stall's motion is unknown")
        return platform.carry(points_mm, from_s, to_s)

    def as_json(self) -> dict[str, Any]:
        with self._lock:
            platform = self._platform
        return {"kind": "rotary", "centre_robot_mm": list(self.config.centre_robot_mm or ()),
                "omega_rad_s": None if platform is None else round(float(platform.omega_rad_s), 8),
                "encoder_reads": self.reads, "error": self.error}
