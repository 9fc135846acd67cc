"""`[platform]` (drivers/platform.py): a standing stall or a rotary parlour, validated with the field named,
and the platform model the console builds from the robot controller's encoder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.errors import ConfigError, DeviceTimeoutError
from drivers.lab import build_lab, load_lab_config
from drivers.platform import ENCODER_REFRESH_S, PlatformConfig, PlatformModel
from drivers.robot import PlatformEncoderReading
from drivers.sim.clock import ManualClock


def test_static_is_the_default_and_rotary_needs_its_axis():
    assert PlatformConfig.from_mapping(None) == PlatformConfig("static", None)
    assert not PlatformConfig.from_mapping({"kind": "static"}).rotary
    rotary = PlatformConfig.from_mapping({"kind": "rotary", "centre_robot_mm": [4660, 57.5]})
    assert rotary.rotary and rotary.centre_robot_mm == (4660.0, 57.5)
    for table, field in [({"kind": "carousel"}, "platform.kind"), ({"kind": "rotary"}, "platform.centre_robot_mm"),
                         ({"kind": "rotary", "centre_robot_mm": [1.0]}, "platform.centre_robot_mm"),
                         ({"kind": "rotary", "centre_robot_mm": [1.0, math.nan]}, "platform.centre_robot_mm"),
                         ({"kind": "rotary", "centre_robot_mm": "here"}, "platform.centre_robot_mm"),
                         ({"speed": 1}, "unknown key")]:
        with pytest.raises(ConfigError, match=field):
            PlatformConfig.from_mapping(table)


def test_a_rotary_lab_needs_the_robot_to_track_the_stall():
    config = load_lab_config(None)
    config["platform"] = {"kind": "rotary", "centre_robot_mm": [4660.0, 57.0]}
    with pytest.raises(ConfigError, match="follow_stall"):
        build_lab(config, open_ports=False)  # config/motion.toml: follow_stall = false
    assert build_lab(load_lab_config(None), open_ports=False).platform == PlatformConfig()


class EncoderRobot:
    """A test double of the robot driver's platform_encoder() (the real one runs over a pty in
    tests/drivers/test_robot_tracking.py)."""

    def __init__(self, clock, omega):
        self.clock, self.omega, self.calls, self.fail = clock, omega, 0, False

    def platform_encoder(self):
        self.calls += 1
        if self.fail:
            raise DeviceTimeoutError("robot", "no answer to ENCODER")
        t = self.clock.now_s()
        return PlatformEncoderReading(0.3 + self.omega * t, self.omega, t)


def test_the_model_reads_omega_from_the_encoder_and_carries_points_with_it():
    clock = ManualClock(100.0)
    robot = EncoderRobot(clock, 0.1 / 6.0)
    model = PlatformModel(PlatformConfig("rotary", (4660.0, 57.0)), robot, clock)
    platform = model.read()
    assert platform.omega_rad_s == pytest.approx(0.1 / 6.0)
    np.testing.assert_allclose(platform.centre_mm, [4660.0, 57.0, 0.0])
    tip = np.array([[1660.0, 57.0, 676.0]])
    moved = model.carry(tip, 100.0, 101.0)
    # 3 m from the axis at 1/60 rad/s: 50 mm of arc in a second, z unchanged
    assert np.linalg.norm(moved - tip) == pytest.approx(3000.0 * 2 * math.sin(0.1 / 12.0), rel=1e-9)
    assert moved[0, 2] == pytest.approx(676.0)
    calls = robot.calls
    model.carry(tip, 100.0, 100.5)
    assert robot.calls == calls                       # a fresh ω serves the tracker
    clock.advance_s(ENCODER_REFRESH_S + 0.1)
    model.carry(tip, 100.0, 100.5)
    assert robot.calls == calls + 1                   # then the encoder is read again
    robot.fail = True
    clock.advance_s(ENCODER_REFRESH_S + 0.1)
    model.carry(tip, 100.0, 100.5)                    # the last ω still serves, the failure is reported
    assert "ENCODER" in model.as_json()["error"]
    with pytest.raises(DeviceTimeoutError):
        model.read()
