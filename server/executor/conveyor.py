"""Running an application on a rotary platform with the robot controller tracking it (TRACK ON).

The plan (core/planning/conveyor.py) is the static rig's plan in the tracking frame C, which is the
robot frame at the TRACK ON instant turning with the platform; so the executor runs it as it runs a
static plan — the arms following the tracked teats included — once the controller tracks. What
differs, and lives here:
- which jobs run this way: a platform prediction (core.tracking.platform.StallPrediction, it knows
  the platform's centre and ω) with `rotary.follow_stall` and `rotary.conveyor_tracking` on;
- the teats' tracked motion relative to the platform (TeatTrack: the watch minus the carried
  clicks) is a robot-frame displacement; the arms aim in C, so `TrackInFrame` turns it into C with
  the platform's turn at the instant it is predicted for (≈ 0.1 rad over a routine at 0.1 m/s on
  an 8 m platform: 0.3 mm on a 3 mm sway — small, but free to get right).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.planning.conveyor import ConveyorFrame

__all__ = ["TrackInFrame", "conveyor_platform"]


def conveyor_platform(predict: Any, limits: Any) -> Any | None:
    """The RotaryPlatform to track, if this job's application runs with the controller tracking it."""
    if predict is None or not (limits.rotary_follow_stall and limits.rotary_conveyor_tracking):
        return None
    platform = getattr(predict, "platform", None)
    if platform is None or not hasattr(platform, "omega_rad_s") or not hasattr(platform, "centre_mm"):
        return None
    return platform


class TrackInFrame:
    """A TeatTrack's robot-frame displacements seen in the tracking frame C (vectors turned by −Δθ(t))."""

    def __init__(self, track: Any, frame: ConveyorFrame) -> None:
        self._track = track
        self._frame = frame

    def _turn(self, vectors: NDArray[np.float64] | None, t_s: float) -> NDArray[np.float64] | None:
        if vectors is None:
            return None
        a = -float(self._frame.angle_rad(t_s))
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.asarray(vectors, float) @ R.T

    @property
    def ready(self) -> bool:
        return bool(self._track.ready)

    def predict_mm(self, t_s: float) -> NDArray[np.float64] | None:
        return self._turn(self._track.predict_mm(t_s), t_s)

    def movement_mm(self) -> NDArray[np.float64] | None:
        # a norm is what the abort reads; turned anyway so that every vector from here is in C
        return self._turn(self._track.movement_mm(), self._track.clock.now_s())

    def __getattr__(self, name: str) -> Any:  # everything else (failed, stop, bias_mm, ...) as the track has it
        return getattr(self._track, name)
