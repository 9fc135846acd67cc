"""The project's SQLite database: one real file, WAL mode, migrations applied in order.

Threads: each thread gets its own connection (sqlite3 connections must not be shared across
threads without care), opened lazily; WAL lets readers run while one writer writes, and a
busy timeout makes a second writer wait instead of failing. Use `transaction()` for writes:

    db = Database(path)
    with db.transaction() as conn:
        conn.execute("INSERT …")

Migrations: an ordered tuple of (version, description, sql script). `schema_version` records
every applied version with its time; opening a database applies the missing ones in order,
each in its own transaction, and refuses a database newer than the code. Other parts of the
console add their tables by appending a `Migration` to `MIGRATIONS` (never edit an applied one).
"""

from __future__ import annotations

import sqlite3
import threading
import weakref
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["Migration", "MIGRATIONS", "Database", "DatabaseError"]


class DatabaseError(RuntimeError):
    """The database file cannot be used (newer schema, bad migrations)."""


@dataclass(frozen=True)
class Migration:
    version: int
    description: str
    sql: str


MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        1,
        "cows and their teat patterns with history",
        """
        CREATE TABLE cows (
            tag_id      TEXT PRIMARY KEY,
            name        TEXT,
            created_at  TEXT NOT NULL
        );
        CREATE TABLE teat_patterns (
            id           INTEGER PRIMARY KEY AUTOINCREMENT,
            tag_id       TEXT NOT NULL REFERENCES cows(tag_id) ON DELETE CASCADE,
            revision     INTEGER NOT NULL,
            points_json  TEXT NOT NULL,
            kind         TEXT NOT NULL CHECK (kind IN ('measured', 'application_update')),
            method       TEXT NOT NULL,
            measured_at  TEXT NOT NULL,
            alpha        REAL,
            note         TEXT,
            UNIQUE (tag_id, revision)
        );
        CREATE INDEX teat_patterns_by_cow ON teat_patterns(tag_id, revision);
        """,
    ),
)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class Database:
    """The SQLite file at `path` (created if missing), migrated to the latest schema on open."""

    def __init__(self, path: str | Path, *, migrations: Sequence[Migration] = MIGRATIONS, timeout_s: float = 10.0) -> None:
        self.path = Path(path)
        if str(path) == ":memory:":
            raise ValueError("path: the database must be a real file (WAL and several threads need one)")
        self.timeout_s = float(timeout_s)
        versions = [m.version for m in migrations]
        if versions != sorted(versions) or len(set(versions)) != len(versions) or (versions and versions[0] < 1):
            raise DatabaseError(f"migrations: versions must be unique, ascending and >= 1, got {versions}")
        self.migrations = tuple(migrations)
        self._local = threading.local()
        self._all: list[weakref.finalize] = []  # each open connection's closer
        self._all_lock = threading.Lock()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._migrate()

    # -- connections ------------------------------------------------------------------------------

    def connection(self) -> sqlite3.Connection:
        """This thread's connection (opened on first use, closed when the thread ends)."""
        held = getattr(self._local, "held", None)
        if held is None:
            conn = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA synchronous=NORMAL")
            held = _Held(conn)
            self._local.held = held
            # Closed as the thread ends: its thread-local slot is released then, and with it `held`. A
            # console starts threads all day (each job's, the thread pool's); a connection kept for each
            # would hold the file and its WAL open for ever (the soak bench's fds_growth found it), and
            # closing the ended threads' ones only when a new thread opens its own left them open between.
            closer = weakref.finalize(held, _close_quietly, conn)
            with self._all_lock:
                self._all = [c for c in self._all if c.alive]
                self._all.append(closer)
        return held.conn

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE … COMMIT on this thread's connection; ROLLBACK if the block raises."""
        conn = self.connection()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def close(self) -> None:
        """Close every thread's connection (call once, at shutdown)."""
        with self._all_lock:
            for closer in self._all:
                closer()  # closes that thread's connection now (once: a finalizer runs at most once)
            self._all.clear()
        self._local = threading.local()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- schema -----------------------------------------------------------------------------------

    @property
    def schema_version(self) -> int:
        row = self.connection().execute("SELECT MAX(version) FROM schema_version").fetchone()
        return int(row[0] or 0)

    def journal_mode(self) -> str:
        return str(self.connection().execute("PRAGMA journal_mode").fetchone()[0])

    def _migrate(self) -> None:
        conn = self.connection()
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_version ("
            " version INTEGER PRIMARY KEY, description TEXT NOT NULL, applied_at TEXT NOT NULL)"
        )
        applied = {int(row[0]) for row in conn.execute("SELECT version FROM schema_version")}
        known = {migration.version for migration in self.migrations}
        unknown = sorted(applied - known)
        if unknown:
            raise DatabaseError(
                f"{self.path}: schema version(s) {unknown} are unknown to this software (it knows "
                f"{sorted(known)}); upgrade Mothership, or open it with the console's migrations "
                "(server.storage.recording.open_database)"
            )
        # Apply every missing version, not only those above the newest applied one: the console's
        # tables (101+) and later storage migrations (2, 3, …) are independent sets.
        for migration in sorted(self.migrations, key=lambda m: m.version):
            if migration.version in applied:
                continue
            with self.transaction() as tx:
                # executescript would COMMIT our transaction; run the statements one by one.
                for statement in _statements(migration.sql):
                    tx.execute(statement)
                tx.execute(
                    "INSERT INTO schema_version (version, description, applied_at) VALUES (?, ?, ?)",
                    (migration.version, migration.description, _now()),
                )


class _Held:
    """A thread's connection in its thread-local slot: when the thread ends the slot is released and
    this with it, which closes the connection (`weakref.finalize` in Database.connection)."""

    __slots__ = ("conn", "__weakref__")

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn


def _close_quietly(conn: sqlite3.Connection) -> None:
    try:
        conn.close()
    except sqlite3.Error:
        pass  # already closed, or its database gone with the test's tmp dir


def _statements(script: str) -> list[str]:
    statements, buffer = [], ""
    for piece in script.split(";"):
        buffer += piece + ";"
        if sqlite3.complete_statement(buffer):
            statements.append(buffer.strip())
            buffer = ""
    if buffer.strip(" \n\t;"):
        raise DatabaseError(f"migration: incomplete SQL statement: {buffer.strip()[:80]}")
    return [s for s in statements if s.strip(" \n\t;")]
