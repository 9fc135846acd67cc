"""Record everything a session does to SQLite as it happens; export a session as CSV (issue 6).

Each record is one row of `session_records` (server/storage/recording.py) committed in its own
transaction before the caller goes on, so a crash loses nothing already done. Kinds: "selection"
(frame id, raw and snapped pixels, triangulated points, estimates, verdict, placement), "plan",
"command" (a device command), "job" (started / step / outcome), "fault", "estop", "reset",
"cow", "pattern". The thesis kept its data in spreadsheets, so the export is CSV: one row per
teat for a selection (pixels and points in columns), one row with a JSON `detail` otherwise.
The session's audit entries (server/audit.py: who applied, stopped, reset, activated, created or
revoked a token, changed a setting, took control) are in the export too, in time order among the
records: kind "audit", record_id "audit-<id>", detail {action, target, token_id, role, detail}.
"""

from __future__ import annotations

import csv
import io
import json
import threading
from datetime import UTC, datetime
from typing import Any

from server.audit import audit_rows
from server.events import jsonable
from server.storage.database import Database

__all__ = ["Recorder", "export_session_csv", "CSV_COLUMNS", "list_sessions"]

CSV_COLUMNS = (
    "record_id", "at", "kind", "frame_id", "job_id", "actor", "teat",
    "u_left_raw", "v_left_raw", "u_left", "v_left", "u_right_raw", "v_right_raw", "u_right", "v_right",
    "x_camera_mm", "y_camera_mm", "z_camera_mm", "x_robot_mm", "y_robot_mm", "z_robot_mm",
    "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "residual_left_px", "residual_right_px",
    "source", "x_measured_robot_mm", "y_measured_robot_mm", "z_measured_robot_mm",
    "misidentification", "reachable", "detail",
)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class Recorder:
    """Opens a session on construction; `record(kind, data, ...)` writes one row at once."""

    def __init__(self, db: Database, *, mode: str, note: str | None = None) -> None:
        self.db = db
        self._lock = threading.Lock()
        with db.transaction() as conn:
            cursor = conn.execute("INSERT INTO console_sessions (started_at, mode, note) VALUES (?, ?, ?)",
                                  (_now(), mode, note))
        self.session_id = int(cursor.lastrowid)
        self.count = 0

    def record(self, kind: str, data: Any, *, frame_id: int | None = None, job_id: str | None = None,
               actor: str | None = None, plain: bool = False) -> int:
        """plain=True: `data` is already plain JSON types (skip the conversion walk)."""
        text = json.dumps(data if plain else jsonable(data), allow_nan=False)
        # One statement in autocommit mode is its own transaction (committed when execute returns): no
        # BEGIN/COMMIT round trips, each of which lets the request's thread lose the interpreter to
        # the tracker and the renderer on a busy 2-core machine.
        with self.db.reading() as conn:
            cursor = conn.execute(
                "INSERT INTO session_records (session_id, at, kind, frame_id, job_id, actor, data_json)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (self.session_id, _now(), kind, frame_id, None if job_id is None else str(job_id), actor, text),
            )
        with self._lock:
            self.count += 1
        return int(cursor.lastrowid)

    def close(self) -> None:
        with self.db.transaction() as conn:
            conn.execute("UPDATE console_sessions SET ended_at = ? WHERE id = ?", (_now(), self.session_id))


def list_sessions(db: Database) -> list[dict[str, Any]]:
    with db.reading() as conn:
        rows = conn.execute(
            "SELECT s.id, s.started_at, s.ended_at, s.mode, COUNT(r.id) AS records FROM console_sessions s"
            " LEFT JOIN session_records r ON r.session_id = s.id GROUP BY s.id ORDER BY s.id").fetchall()
    return [dict(row) for row in rows]


def session_exists(db: Database, session_id: int) -> bool:
    with db.reading() as conn:
        return conn.execute("SELECT 1 FROM console_sessions WHERE id = ?", (int(session_id),)).fetchone() is not None


def _pixel(points: Any, index: int) -> tuple[Any, Any]:
    try:
        u, v = points[index]
        return u, v
    except (TypeError, IndexError, ValueError):
        return "", ""


def _selection_rows(base: dict[str, Any], data: dict[str, Any]) -> list[dict[str, Any]]:
    pixels = data.get("pixels", {})
    left, right = pixels.get("left", {}), pixels.get("right", {})
    verdict = (data.get("misidentification") or {}).get("status", "")
    reachable = (data.get("placement") or {}).get("reachable", "")
    rows = []
    for index, teat in enumerate(data.get("teats", [])):
        row = dict(base, teat=teat.get("id", index + 1), misidentification=verdict, reachable=reachable)
        row["u_left_raw"], row["v_left_raw"] = _pixel(left.get("raw"), index)
        row["u_left"], row["v_left"] = _pixel(left.get("used"), index)
        row["u_right_raw"], row["v_right_raw"] = _pixel(right.get("raw"), index)
        row["u_right"], row["v_right"] = _pixel(right.get("used"), index)
        # robot_mm: the final estimate (a repaired teat where her pattern puts it); measured_robot_mm: the
        # triangulation (blank for a teat placed from her pattern); source: stereo | pattern | repaired
        row["source"] = teat.get("source", "")
        for prefix, key in (("camera", "camera_mm"), ("robot", "robot_mm"), ("measured_robot", "measured_robot_mm")):
            values = teat.get(key) or ["", "", ""]
            for axis, value in zip("xyz", values):
                row[f"{axis}_{prefix}_mm"] = value
        for axis, value in zip("xyz", teat.get("sigma_mm") or ["", "", ""]):
            row[f"sigma_{axis}_mm"] = value
        residual = teat.get("residual_px") or ["", ""]
        row["residual_left_px"], row["residual_right_px"] = (list(residual) + ["", ""])[:2]
        rows.append(row)
    return rows


def export_session_csv(db: Database, session_id: int, out: io.TextIOBase | None = None) -> str:
    """The session's records as CSV text (also written to `out` if given)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    with db.reading() as conn:
        rows = conn.execute(
            "SELECT id, at, kind, frame_id, job_id, actor, data_json FROM session_records WHERE session_id = ?"
            " ORDER BY id", (int(session_id),)).fetchall()
    audits = audit_rows(db, session_id)
    next_audit = 0

    def write_audits_until(at: str | None) -> None:
        nonlocal next_audit
        while next_audit < len(audits) and (at is None or audits[next_audit]["at"] < at):
            entry = audits[next_audit]
            next_audit += 1
            detail = {k: entry[k] for k in ("action", "target", "token_id", "role", "detail")}
            writer.writerow({"record_id": f"audit-{entry['id']}", "at": entry["at"], "kind": "audit", "frame_id": "",
                             "job_id": entry["target"] if entry["action"] == "apply" else "",
                             "actor": entry["actor"] or "", "detail": json.dumps(detail, allow_nan=False)})

    for record in rows:
        write_audits_until(record["at"])
        base = {"record_id": record["id"], "at": record["at"], "kind": record["kind"],
                "frame_id": "" if record["frame_id"] is None else record["frame_id"],
                "job_id": record["job_id"] or "", "actor": record["actor"] or ""}
        data = json.loads(record["data_json"])
        if record["kind"] == "selection" and isinstance(data, dict) and data.get("teats"):
            for row in _selection_rows(base, data):
                writer.writerow(row)
        else:
            writer.writerow(dict(base, detail=record["data_json"]))
    write_audits_until(None)
    text = buffer.getvalue()
    if out is not None:
        out.write(text)
    return text
