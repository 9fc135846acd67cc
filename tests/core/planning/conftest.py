"""Shared fixtures for the planner tests: the default effector and motion limits, a default cow."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from core.effector import EffectorConstants
from core.planning.limits import MotionLimits
from core.workspace import Workspace

CONFIG = Path(__file__).resolve().parents[3] / "config"
STALL = np.array([1660.0, 57.0, 250.0])  # config/world.toml [world.cow] stall_origin_mm


def load(name: str) -> dict:
    with open(CONFIG / name, "rb") as handle:
        return tomllib.load(handle)


@pytest.fixture(scope="session")
def constants() -> EffectorConstants:
    return EffectorConstants.from_mapping(load("effector.toml"))


@pytest.fixture(scope="session")
def limits() -> MotionLimits:
    return MotionLimits.from_mapping(load("motion.toml"))


@pytest.fixture(scope="session")
def workspace() -> Workspace:
    return Workspace(200.0, 1900.0, -1200.0, 1200.0, 100.0, 1500.0)  # config/default.toml [devices.robot]


def cow_tips(rear_gap=90.0, front_gap=170.0, front_rear=130.0, height=426.0, yaw_deg=0.0, centre=STALL[:2]):
    """(4, 3) tips of a square-standing cow (teat order 1 rear-left, 2 front-left, 3 rear-right, 4 front-right)."""
    local = np.array([[-front_rear / 2, rear_gap / 2], [front_rear / 2, front_gap / 2],
                      [-front_rear / 2, -rear_gap / 2], [front_rear / 2, -front_gap / 2]])
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(centre)
    z = STALL[2] + height + np.array([0.0, 4.0, 0.0, 4.0])
    return np.column_stack([xy, z])
