"""A plan as data, where its devices are over time, and its validator — one import path for all three.

The names live in three modules, one job each:
- core/planning/model.py — the steps and their device targets (`RobotMove`, `RobotTrack`,
  `LinearMove`, `ServoMove`, `SetOutputs`, `CheckAttachment`, `Wait`), `Step`, `DeviceState`,
  `Plan`, `resolve_start_times`, `PHASES`;
- core/planning/sampling.py — `sample_states`, `sample_times`, `track_segment_ends_s`,
  `tracking_lag_mm` (the same motion laws as the twins);
- core/planning/validation.py — `validate`, `PlanCheck`, `envelope_reasons`.

This module re-exports them so that `from core.planning.plan import ...` keeps working (the
executor, the benches and the tests import from here); code in core/ imports the modules directly.
"""

from __future__ import annotations

from core.planning.model import (
    PHASES,
    CheckAttachment,
    DeviceState,
    LinearMove,
    Plan,
    RobotMove,
    RobotTrack,
    ServoMove,
    SetOutputs,
    Step,
    TrackSegment,
    Wait,
    resolve_start_times,
)
from core.planning.sampling import sample_states, sample_times, track_segment_ends_s, tracking_lag_mm
from core.planning.validation import PlanCheck, envelope_reasons, validate

__all__ = [
    "PHASES",
    "RobotMove",
    "TrackSegment",
    "RobotTrack",
    "LinearMove",
    "ServoMove",
    "SetOutputs",
    "CheckAttachment",
    "Wait",
    "Step",
    "DeviceState",
    "Plan",
    "PlanCheck",
    "validate",
    "sample_states",
    "sample_times",
    "envelope_reasons",
    "resolve_start_times",
    "track_segment_ends_s",
    "tracking_lag_mm",
]
