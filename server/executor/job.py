"""A job's record: its state, the steps as planned and as done, the cups, timings, reasons.

States (issue 5): idle → retrieving → waiting_for_teats → approaching → positioning → applying →
releasing → retracting → done | aborted | fault. With the sequential schedule (thesis Fig. 2.10:
every step after the last, retrieval only once the teats are known) waiting_for_teats comes
before retrieving. A job the console never saw end (killed or crashed while it ran) is
"interrupted": read back from the journal at the next start (server/job_journal.py).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

STATES = ("idle", "waiting_for_teats", "retrieving", "approaching", "positioning", "applying", "releasing",
          "retracting", "done", "aborted", "fault", "interrupted")
FINAL_STATES = ("done", "aborted", "fault", "interrupted")


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(float(value), digits)


@dataclass
class Job:
    """Times are clock seconds (`lab.clock.now_s()`: simulated time in simulation)."""

    job_id: str
    schedule: str
    state: str = "idle"
    created_s: float = 0.0
    ended_s: float | None = None
    teats_known_s: float | None = None
    cups_released_s: float | None = None
    teats_robot_mm: list[list[float]] | None = None
    reason: str | None = None
    reasons: list[str] = field(default_factory=list)
    states: list[tuple[str, float]] = field(default_factory=list)
    steps: list[dict[str, Any]] = field(default_factory=list)
    cups: list[dict[str, Any]] = field(default_factory=list)
    placement_error_mm: list[dict[str, Any]] | None = None
    retracted: bool | None = None
    stop: dict[str, Any] | None = None
    planned: dict[str, Any] = field(default_factory=dict)
    cow_tag: str | None = None  # the cow in the stall when the job was asked for (her RFID tag)
    # set when the job ends: cups on of 4, and each missed cup with its reason (cups.cups_outcome)
    outcome: dict[str, Any] | None = None
    # set when the job ends; the executor gives its clock's event (a wait on it is a clock wait)
    done_event: Any = field(default_factory=threading.Event, repr=False)

    @property
    def finished(self) -> bool:
        return self.state in FINAL_STATES

    @property
    def cups_on_time_s(self) -> float | None:
        """From "teats known" to "cups released" (the end of the release step), the issue's figure."""
        if self.teats_known_s is None or self.cups_released_s is None:
            return None
        return self.cups_released_s - self.teats_known_s

    def as_dict(self) -> dict[str, Any]:
        """A snapshot (plain types). The worker may be writing: a copy that races it is simply taken again."""
        for _ in range(5):
            try:
                return self._as_dict()
            except RuntimeError:  # "dictionary changed size during iteration"
                continue
        return self._as_dict()

    def _as_dict(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "schedule": self.schedule,
            "cow_tag": self.cow_tag,
            "state": self.state,
            "created_s": _round(self.created_s),
            "ended_s": _round(self.ended_s),
            "teats_known_s": _round(self.teats_known_s),
            "cups_released_s": _round(self.cups_released_s),
            "cups_on_time_s": _round(self.cups_on_time_s),
            "teats_robot_mm": self.teats_robot_mm,
            "reason": self.reason,
            "reasons": list(self.reasons),
            "states": [{"state": s, "t_s": _round(t)} for s, t in self.states],
            "steps": [dict(s) for s in self.steps],
            "cups": [dict(c) for c in self.cups],
            "placement_error_mm": None if self.placement_error_mm is None else [dict(p) for p in self.placement_error_mm],
            "retracted": self.retracted,
            "stop": self.stop,
            "planned": dict(self.planned),
            "outcome": None if self.outcome is None else dict(self.outcome),
        }


__all__ = ["Job", "STATES", "FINAL_STATES"]
