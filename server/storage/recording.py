"""The console's tables: access tokens, sessions and the session record (issue 6, "Recording"),
the audit log of who did what (issue 18, "Access"), the record by job (issue 18, "Crashes").

Added to the project database as migrations after `server.storage.database.MIGRATIONS`; open the
database with `SERVER_MIGRATIONS` (`open_database(path)` does). Versions start at 101 so the
storage module's own future migrations (2, 3, …) keep their order below ours.
"""

from __future__ import annotations

from pathlib import Path

from server.storage.database import MIGRATIONS, Database, Migration

__all__ = ["CONSOLE_MIGRATIONS", "SERVER_MIGRATIONS", "open_database"]

CONSOLE_MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        101,
        "access tokens (hashed) with roles",
        """
        CREATE TABLE access_tokens (
            id          INTEGER PRIMARY KEY AUTOINCREMENT,
            name        TEXT NOT NULL,
            role        TEXT NOT NULL CHECK (role IN ('viewer', 'operator', 'admin')),
            token_hash  TEXT NOT NULL UNIQUE,
            created_at  TEXT NOT NULL,
            revoked_at  TEXT
        );
        """,
    ),
    Migration(
        102,
        "console sessions and their records (selections, estimates, plans, commands, outcomes, faults)",
        """
        CREATE TABLE console_sessions (
            id          INTEGER PRIMARY KEY AUTOINCREMENT,
            started_at  TEXT NOT NULL,
            ended_at    TEXT,
            mode        TEXT NOT NULL,
            note        TEXT
        );
        CREATE TABLE session_records (
            id          INTEGER PRIMARY KEY AUTOINCREMENT,
            session_id  INTEGER NOT NULL REFERENCES console_sessions(id) ON DELETE CASCADE,
            at          TEXT NOT NULL,
            kind        TEXT NOT NULL,
            frame_id    INTEGER,
            job_id      TEXT,
            actor       TEXT,
            data_json   TEXT NOT NULL
        );
        CREATE INDEX session_records_by_session ON session_records(session_id, id);
        """,
    ),
    Migration(
        103,
        "the active stereo calibration's name and its camera->robot stale flag (issue 7)",
        """
        CREATE TABLE calibration_state (
            id                        INTEGER PRIMARY KEY CHECK (id = 1),
            active_name               TEXT NOT NULL,
            t_robot_camera_stale      INTEGER NOT NULL CHECK (t_robot_camera_stale IN (0, 1)),
            kept_t_robot_camera_json  TEXT,
            updated_at                TEXT NOT NULL,
            actor                     TEXT,
            reason                    TEXT
        );
        """,
    ),
    Migration(
        104,
        "the audit log: who did what (apply, E-stop, reset, calibration, tokens, settings, control; issue 18)",
        """
        CREATE TABLE audit_log (
            id           INTEGER PRIMARY KEY AUTOINCREMENT,
            at           TEXT NOT NULL,
            session_id   INTEGER REFERENCES console_sessions(id) ON DELETE SET NULL,
            token_id     INTEGER,
            actor        TEXT,
            role         TEXT,
            action       TEXT NOT NULL,
            target       TEXT,
            detail_json  TEXT NOT NULL
        );
        CREATE INDEX audit_log_by_session ON audit_log(session_id, id);
        """,
    ),
    Migration(
        105,
        "the session record by job and by kind: a job's journal read back after a crash (server/job_journal.py)",
        """
        CREATE INDEX session_records_by_job ON session_records(job_id, id);
        CREATE INDEX session_records_by_kind ON session_records(kind, id);
        """,
    ),
    Migration(
        106,
        "finished jobs moved out of the executor's memory, whole, for GET /jobs (server/storage/job_archive.py)",
        """
        CREATE TABLE archived_jobs (
            seq         INTEGER PRIMARY KEY AUTOINCREMENT,
            session_id  INTEGER REFERENCES console_sessions(id) ON DELETE CASCADE,
            job_id      TEXT NOT NULL,
            data_json   TEXT NOT NULL,
            UNIQUE (session_id, job_id)
        );
        """,
    ),
)


def _merged() -> tuple[Migration, ...]:
    return tuple(sorted(MIGRATIONS + CONSOLE_MIGRATIONS, key=lambda m: m.version))


SERVER_MIGRATIONS: tuple[Migration, ...] = _merged()


def open_database(path: str | Path) -> Database:
    """The project database with the console's tables."""
    return Database(path, migrations=_merged())
