"""Per-thread SQLite connections (server/storage/database.py): a thread's connection is closed as the
thread ends, so a console that starts threads all day (each job's, the thread pool's) holds no
connection — and no file or WAL — for a thread that is gone (found by the soak bench's fds_growth)."""

from __future__ import annotations

import os
import sqlite3
import threading

import pytest

from server.storage.database import Database
from tests.waiting import wait_for


def _open_in_a_thread(db: Database) -> sqlite3.Connection:
    box = {}
    thread = threading.Thread(target=lambda: box.setdefault("conn", db.connection()))
    thread.start()
    thread.join(10)
    return box["conn"]


def _db_fds(path) -> int:
    """This process's open descriptors on the database file or its WAL (Linux /proc)."""
    names = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            names.append(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            continue
    return sum(1 for name in names if name.startswith(str(path)))


def test_a_threads_connection_is_closed_when_the_thread_ends(tmp_path):
    with Database(tmp_path / "t.sqlite") as db:
        mine = db.connection()
        ended = [_open_in_a_thread(db) for _ in range(5)]
        for conn in ended:
            with pytest.raises(sqlite3.ProgrammingError, match="closed"):
                conn.execute("SELECT 1")
        assert mine.execute("SELECT 1").fetchone()[0] == 1  # a live thread's stays open
        assert sum(c.alive for c in db._all) == 1  # this thread's only, not one per thread ever started


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts open files through /proc")
def test_fifty_threads_that_wrote_leave_no_file_open(tmp_path):
    path = tmp_path / "t.sqlite"
    with Database(path) as db:
        with db.transaction() as tx:
            tx.execute("CREATE TABLE t (x INTEGER)")
        before = _db_fds(path)

        def write(n: int) -> None:
            with db.transaction() as tx:
                tx.execute("INSERT INTO t VALUES (?)", (n,))

        for n in range(50):
            thread = threading.Thread(target=write, args=(n,))
            thread.start()
            thread.join(10)
        assert db.connection().execute("SELECT COUNT(*) FROM t").fetchone()[0] == 50
        # A thread's locals are released just after join() returns, on the ending thread: wait for it.
        # SQLite keeps one closed connection's descriptor of the file while another connection of the
        # process holds a lock on it (closing it would drop that lock: POSIX locks are per process) and
        # reuses it for the next open: one at most, not one per thread.
        wait_for(lambda: _db_fds(path) <= before + 1, 5.0, f"the database's open files back to at most {before + 1}")
        assert sum(c.alive for c in db._all) == 1  # only this thread's connection is open
    assert _db_fds(path) == 0  # close(): this thread's too


