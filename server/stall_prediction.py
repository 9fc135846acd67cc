"""A rotary parlour's stall predicted from the platform encoder, for a job's teats (Apply, or a selection
handed to a job already retrieving): core.tracking.platform.StallPrediction from one encoder reading."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PlatformUnreadable", "stall_prediction", "platform_json"]


class PlatformUnreadable(Exception):
    """The platform encoder could not be read (the device and why in the message): nothing is planned."""


def stall_prediction(services: Any, tips: Any, observed_at_s: float | None) -> Any:
    """Where the turning platform carries `tips` (4, 3) seen at `observed_at_s` (default now); None
    on a standing stall or a platform that stands still (the static rig's routine runs)."""
    model = services.platform
    if model is None:
        return None
    from core.tracking.platform import StallPrediction  # noqa: PLC0415
    from drivers.errors import DeviceError  # noqa: PLC0415

    try:
        platform = model.read()
    except DeviceError as error:
        raise PlatformUnreadable(f"device {error.device}: the platform encoder could not be read ({error})") from error
    except ValueError as error:
        raise PlatformUnreadable(f"platform encoder: {error}") from error
    if not model.turning(platform):
        return None
    at_s = services.lab.clock.now_s() if observed_at_s is None else float(observed_at_s)
    return StallPrediction(platform, tips, at_s, services.cow_hock_width_mm)


def platform_json(predict: Any) -> dict | None:
    if predict is None:
        return None
    platform = predict.platform
    speed = float(np.linalg.norm(platform.carried_velocity_mm_s(predict.tips_mm).mean(axis=0)))
    return {"kind": "rotary", "omega_rad_s": round(float(platform.omega_rad_s), 8), "stall_speed_mm_s": round(speed, 2),
            "centre_robot_mm": [round(float(v), 3) for v in platform.centre_mm[:2]],
            "hock_width_mm": predict.hock_width_mm}
