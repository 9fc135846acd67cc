"""The audit log: who did what (issue 18, "Access").

One row of `audit_log` (server/storage/recording.py) per action that changes what the robot does or
who may do it: apply, E-stop, reset, calibration activation (and keeping the camera→robot transform),
token creation and revocation, settings changes (auto-apply), taking and releasing control, confirming
the recovery after a crash (server/crash_recovery.py). Each row
names the token (id, name, role) that did it and the console session it happened in, so the session
export (server/recording.py `export_session_csv`) carries its audit rows. Written by the routers once
the action is done; read by admins with `GET /api/v1/audit`.
"""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from typing import Any

from server.events import jsonable
from server.storage.database import Database

__all__ = ["ACTIONS", "AuditLog", "audit_rows"]

log = logging.getLogger(__name__)

ACTIONS = ("apply", "estop", "reset", "calibration_activate", "calibration_keep", "token_create", "token_revoke",
           "settings_change", "control_take", "control_release", "recovery")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")  # the session records' format: they sort together


def _entry(row: Any) -> dict[str, Any]:
    entry = dict(row)
    entry["detail"] = json.loads(entry.pop("detail_json"))
    return entry


class AuditLog:
    """`record(principal, action, target=None, detail=None)` writes one row at once (its own statement)."""

    def __init__(self, db: Database, *, session_id: int | None) -> None:
        self.db = db
        self.session_id = session_id

    def record(self, principal: Any, action: str, *, target: Any = None, detail: dict[str, Any] | None = None) -> int:
        """`principal`: a server.auth.Principal (token_id, name, role), or None for the console itself."""
        if action not in ACTIONS:
            raise ValueError(f"action: expected one of {', '.join(ACTIONS)}, got {action!r}")
        text = json.dumps(jsonable(detail or {}), allow_nan=False)
        with self.db.reading() as conn:
            cursor = conn.execute(
                "INSERT INTO audit_log (at, session_id, token_id, actor, role, action, target, detail_json)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (_now(), self.session_id, getattr(principal, "token_id", None), getattr(principal, "name", None),
                 getattr(principal, "role", None), action, None if target is None else str(target), text))
        return int(cursor.lastrowid)

    def safely(self, principal: Any, action: str, **kwargs: Any) -> None:
        """`record`, for an action already done (an E-stop): a failed write is logged, never raised."""
        try:
            self.record(principal, action, **kwargs)
        except Exception:  # noqa: BLE001 - the stop happened; the log line says the record did not
            log.exception("could not write the audit record of %s", action)

    def page(self, *, limit: int, offset: int) -> tuple[int, list[dict[str, Any]]]:
        """(total, the entries newest first from `offset`)."""
        with self.db.reading() as conn:
            total = int(conn.execute("SELECT COUNT(*) FROM audit_log").fetchone()[0])
            rows = conn.execute(
                "SELECT id, at, session_id, token_id, actor, role, action, target, detail_json FROM audit_log"
                " ORDER BY id DESC LIMIT ? OFFSET ?", (int(limit), int(offset))).fetchall()
        return total, [_entry(row) for row in rows]


def audit_rows(db: Database, session_id: int) -> list[dict[str, Any]]:
    """A session's audit entries, oldest first (for its export)."""
    with db.reading() as conn:
        rows = conn.execute(
            "SELECT id, at, session_id, token_id, actor, role, action, target, detail_json FROM audit_log"
            " WHERE session_id = ? ORDER BY id", (int(session_id),)).fetchall()
    return [_entry(row) for row in rows]
