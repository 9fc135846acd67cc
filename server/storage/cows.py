"""Per-cow records by tag id (the RFID of thesis §4.6.1): her teat pattern, when and how it was
measured, and every revision since.

A pattern is first *measured* (vision verified by the operator, a laser scan, the Microscribe…)
and then, after each successful application, *updated* by an exponentially weighted average of
the stored pattern and the tips just used (`TeatPattern.updated`, α configurable), so it follows
the udder's drift over a lactation. Every revision is kept; the latest is her pattern.
Patterns are stored in her cluster frame (`core.teat_pattern`), so where she stood does not
matter. Duplicate or collinear tips are refused (ValueError) before anything is written.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from core.teat_pattern import TeatPattern
from server.storage.database import Database

__all__ = ["PatternRevision", "CowRecord", "CowRecords", "DEFAULT_ALPHA"]

DEFAULT_ALPHA = 0.1  # one application moves the pattern 10 % of the way to what was seen
_TAG_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.:\-]{0,63}$")


@dataclass(frozen=True)
class PatternRevision:
    revision: int
    pattern: TeatPattern
    kind: Literal["measured", "application_update"]
    method: str
    measured_at: str
    alpha: float | None = None
    note: str | None = None


@dataclass(frozen=True)
class CowRecord:
    tag_id: str
    name: str | None
    created_at: str
    latest: PatternRevision | None

    @property
    def pattern(self) -> TeatPattern | None:
        return None if self.latest is None else self.latest.pattern


def _tag(tag_id: str) -> str:
    if not isinstance(tag_id, str) or not _TAG_ID.match(tag_id.strip()):
        raise ValueError(
            f"tag_id: expected 1–64 letters, digits, spaces or _.:- (an RFID tag number), got {tag_id!r}"
        )
    return tag_id.strip()


def _timestamp(name: str, value: datetime | str | None) -> str:
    if value is None:
        return datetime.now(UTC).isoformat(timespec="milliseconds")
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value)
        except ValueError:
            raise ValueError(f"{name}: expected an ISO 8601 time, got {value!r}") from None
    if not isinstance(value, datetime):
        raise ValueError(f"{name}: expected a datetime or ISO 8601 string, got {value!r}")
    if value.tzinfo is None:
        raise ValueError(f"{name}: give a timezone (e.g. UTC); a naive time is ambiguous")
    return value.isoformat(timespec="milliseconds")


def _revision(row) -> PatternRevision:
    points = np.array(json.loads(row["points_json"]), dtype=np.float64)
    return PatternRevision(
        int(row["revision"]), TeatPattern(points), row["kind"], row["method"], row["measured_at"], row["alpha"], row["note"]
    )


class CowRecords:
    """The herd's records in the project database."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def register(self, tag_id: str, *, name: str | None = None) -> CowRecord:
        """Create her record (no pattern yet); registering an existing tag changes nothing."""
        tag = _tag(tag_id)
        with self.db.transaction() as conn:
            conn.execute(
                "INSERT OR IGNORE INTO cows (tag_id, name, created_at) VALUES (?, ?, ?)",
                (tag, name, _timestamp("created_at", None)),
            )
        return self.require(tag)

    def get(self, tag_id: str) -> CowRecord | None:
        tag = _tag(tag_id)
        with self.db.reading() as conn:
            cow = conn.execute("SELECT tag_id, name, created_at FROM cows WHERE tag_id = ?", (tag,)).fetchone()
            if cow is None:
                return None
            row = conn.execute(
                "SELECT * FROM teat_patterns WHERE tag_id = ? ORDER BY revision DESC LIMIT 1", (tag,)
            ).fetchone()
        return CowRecord(cow["tag_id"], cow["name"], cow["created_at"], None if row is None else _revision(row))

    def require(self, tag_id: str) -> CowRecord:
        record = self.get(tag_id)
        if record is None:
            raise LookupError(f"tag_id: no cow with tag {tag_id!r}; register her first")
        return record

    def tags(self) -> list[str]:
        with self.db.reading() as conn:
            return [r[0] for r in conn.execute("SELECT tag_id FROM cows ORDER BY tag_id").fetchall()]

    def set_measured_pattern(
        self,
        tag_id: str,
        tips_mm: ArrayLike | TeatPattern,
        *,
        method: str,
        measured_at: datetime | str | None = None,
        note: str | None = None,
    ) -> PatternRevision:
        """Store a definitive measurement of her four tips (4, 3 in any frame with z up, or a pattern).

        method says how (e.g. 'vision_verified', 'laser_scan', 'microscribe'). Registers her if new.
        """
        tag = _tag(tag_id)
        pattern = tips_mm if isinstance(tips_mm, TeatPattern) else TeatPattern.from_tips(tips_mm)
        if not isinstance(method, str) or not method.strip():
            raise ValueError("method: say how the pattern was measured (e.g. 'vision_verified')")
        when = _timestamp("measured_at", measured_at)
        self.register(tag)
        return self._append(tag, pattern, "measured", method.strip(), when, None, note)

    def record_application(
        self,
        tag_id: str,
        used_tips_mm: ArrayLike,
        *,
        alpha: float = DEFAULT_ALPHA,
        measured_at: datetime | str | None = None,
        note: str | None = None,
    ) -> PatternRevision:
        """After a successful application: pattern ← (1 − α)·pattern + α·(tips used), a new revision."""
        tag = _tag(tag_id)
        when = _timestamp("measured_at", measured_at)
        current = self.require(tag).latest
        if current is None:
            raise LookupError(f"tag_id: cow {tag!r} has no stored pattern to update; measure her first")
        updated = current.pattern.updated(used_tips_mm, alpha)
        return self._append(tag, updated, "application_update", "ewma", when, float(alpha), note)

    def history(self, tag_id: str) -> list[PatternRevision]:
        """Every revision of her pattern, oldest first."""
        tag = _tag(tag_id)
        with self.db.reading() as conn:
            rows = conn.execute("SELECT * FROM teat_patterns WHERE tag_id = ? ORDER BY revision", (tag,)).fetchall()
        return [_revision(r) for r in rows]

    def _append(self, tag, pattern, kind, method, when, alpha, note) -> PatternRevision:
        points = json.dumps(np.asarray(pattern.points_mm).tolist())  # repr-exact floats
        with self.db.transaction() as conn:
            revision = conn.execute(
                "SELECT COALESCE(MAX(revision), 0) + 1 FROM teat_patterns WHERE tag_id = ?", (tag,)
            ).fetchone()[0]
            conn.execute(
                "INSERT INTO teat_patterns (tag_id, revision, points_json, kind, method, measured_at, alpha, note)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (tag, revision, points, kind, method, when, alpha, note),
            )
        return PatternRevision(int(revision), pattern, kind, method, when, alpha, note)
