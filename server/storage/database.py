"""The project's SQLite database: one real file, WAL mode, migrations applied in order.

Connections: `reading()` and `transaction()` lend one of a few connections opened with the
database (`POOL_SIZE`), for the block, to the thread that runs it (a block nested in another on
the same thread gets the same connection, so a read inside a transaction sees its writes); more
at once wait for one to come back (blocks are short: a statement or a transaction). So the files a console holds open do
not depend on which threads have touched the database: a request handler's thread-pool thread
that kept its own connection for its life held the file and its WAL open, and the soak bench's
fds_growth counted them. WAL lets readers run while one writer writes, and a busy timeout makes a
second writer wait instead of failing:

    db = Database(path)
    with db.transaction() as conn:
        conn.execute("INSERT …")
    with db.reading() as conn:
        rows = conn.execute("SELECT …").fetchall()

`connection()` is a thread's own connection, kept until the thread ends (tests, tools).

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

__all__ = ["Migration", "MIGRATIONS", "Database", "DatabaseError", "POOL_SIZE"]

POOL_SIZE = 4  # connections lent to blocks (`reading()`); a fifth block at once waits for one to come back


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
        self._returned = threading.Condition(self._all_lock)  # a lent connection given back, or closed
        self._idle: list[sqlite3.Connection] = []  # the pool's connections not lent out (under _all_lock)
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._idle = [self._open() for _ in range(POOL_SIZE)]  # opened now: as many at the end as at the start
        self._migrate()
        for conn in self._idle:  # a first read opens each one's WAL and shared memory now, not on its first loan
            conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()

    def _open(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

    @contextmanager
    def reading(self) -> Iterator[sqlite3.Connection]:
        """A connection for the block (module docstring): this thread's current one if a block of it is
        running, else one of the pool's (or a temporary one when all are lent)."""
        lent = getattr(self._local, "lent", None)
        if lent is not None:
            yield lent
            return
        with self._returned:
            # wait for one to come back rather than open another: SQLite keeps a closed connection's file
            # descriptor open while other connections of the process hold locks on the file (it may not drop
            # their POSIX locks), so temporaries would leave descriptors behind after a burst
            if not self._returned.wait_for(lambda: self._idle or self._closed, timeout=self.timeout_s):
                raise DatabaseError(f"{self.path}: all {POOL_SIZE} connections busy for {self.timeout_s:g} s")
            conn = self._idle.pop(0) if self._idle else None  # the one idle longest: each is used in turn
        if conn is None:  # closed: a connection for this block only
            conn = self._open()
        self._local.lent = conn
        try:
            yield conn
        finally:
            self._local.lent = None
            try:
                if conn.in_transaction:  # a block that raised mid-statement: never lend a half-done transaction
                    conn.execute("ROLLBACK")
                usable = True
            except sqlite3.Error:  # closed under it, or the file gone: not lent again
                usable = False
            with self._returned:
                keep = usable and not self._closed and len(self._idle) < POOL_SIZE
                if keep:
                    self._idle.append(conn)
                self._returned.notify()
            if not keep:
                _close_quietly(conn)
                if not usable and not self._closed:  # it failed: a fresh one takes its place in the pool
                    replacement = self._open()
                    with self._returned:
                        self._idle.append(replacement)
                        self._returned.notify()

    # -- connections ------------------------------------------------------------------------------

    def connection(self) -> sqlite3.Connection:
        """This thread's connection (opened on first use, closed when the thread ends); inside a
        `reading()` or `transaction()` block, the block's."""
        lent = getattr(self._local, "lent", None)
        if lent is not None:
            return lent
        held = getattr(self._local, "held", None)
        if held is None:
            conn = self._open()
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
        """BEGIN IMMEDIATE … COMMIT on a lent connection (`reading()`); ROLLBACK if the block raises."""
        with self.reading() as conn:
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
            idle, self._idle, self._closed = self._idle, [], True
            self._returned.notify_all()
        for conn in idle:  # a connection lent out now is closed as it is given back
            _close_quietly(conn)
        self._local = threading.local()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- schema -----------------------------------------------------------------------------------

    @property
    def schema_version(self) -> int:
        with self.reading() as conn:
            row = conn.execute("SELECT MAX(version) FROM schema_version").fetchone()
        return int(row[0] or 0)

    def journal_mode(self) -> str:
        with self.reading() as conn:
            return str(conn.execute("PRAGMA journal_mode").fetchone()[0])

    def _migrate(self) -> None:
        with self.reading() as conn:
            self._migrate_on(conn)

    def _migrate_on(self, conn: sqlite3.Connection) -> None:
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
