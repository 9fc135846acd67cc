"""SQLite connections and threads (server/storage/database.py): blocks borrow the pool's connections,
so a console that starts threads all day (each job's, the thread pool's) holds the same files open
whichever threads touched the database; a thread's own connection (`connection()`) is closed as the
thread ends (both found by the soak bench's fds_growth)."""

from __future__ import annotations

import os
import sqlite3
import threading

import pytest

from server.storage.database import POOL_SIZE, Database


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
        with db.reading() as conn:
            assert conn.execute("SELECT COUNT(*) FROM t").fetchone()[0] == 50
        assert _db_fds(path) == before  # the writers borrowed the pool's connections
        assert db._all == []  # and none kept one of its own
    assert _db_fds(path) == 0  # close(): this thread's too




def test_blocks_borrow_the_pools_connections_and_threads_keep_none(tmp_path):
    """reading() and transaction() lend one of POOL_SIZE connections opened with the database: a thread
    that ran a block holds nothing after it, so the open files do not follow the threads."""
    path = tmp_path / "t.sqlite"
    with Database(path) as db:
        with db.transaction() as tx:
            tx.execute("CREATE TABLE t (x INTEGER)")
        before = _db_fds(path)

        def write_and_read(n: int) -> None:
            with db.transaction() as tx:
                tx.execute("INSERT INTO t VALUES (?)", (n,))
            with db.reading() as conn:
                assert conn.execute("SELECT COUNT(*) FROM t WHERE x = ?", (n,)).fetchone()[0] == 1

        threads = [threading.Thread(target=write_and_read, args=(n,)) for n in range(20)]
        for thread in threads:  # all at once: more blocks than the pool's connections
            thread.start()
        for thread in threads:
            thread.join(30)
        with db.reading() as conn:
            assert conn.execute("SELECT COUNT(*) FROM t").fetchone()[0] == 20
        assert len(db._idle) == POOL_SIZE  # every block gave its connection back
        assert _db_fds(path) == before
        assert db._all == []  # no thread kept a connection of its own


def test_a_block_inside_a_block_of_the_same_thread_shares_its_connection(tmp_path):
    with Database(tmp_path / "t.sqlite") as db:
        with db.transaction() as tx:
            tx.execute("CREATE TABLE t (x INTEGER)")
        with db.transaction() as tx:
            tx.execute("INSERT INTO t VALUES (1)")
            with db.reading() as inner:  # sees the uncommitted row: the same connection
                assert inner is tx and inner.execute("SELECT COUNT(*) FROM t").fetchone()[0] == 1
            assert db.connection() is tx
        with pytest.raises(RuntimeError, match="boom"), db.transaction() as tx:
            tx.execute("INSERT INTO t VALUES (2)")
            raise RuntimeError("boom")
        with db.reading() as conn:
            assert conn.execute("SELECT COUNT(*) FROM t").fetchone()[0] == 1  # rolled back, lent again clean
            assert not conn.in_transaction


def test_after_close_the_pool_is_empty_and_a_lent_connection_is_closed_when_given_back(tmp_path):
    db = Database(tmp_path / "t.sqlite")
    with db.reading() as conn:
        db.close()
        conn.execute("SELECT 1")  # still usable inside its block
    with pytest.raises(sqlite3.ProgrammingError, match="closed"):
        conn.execute("SELECT 1")
    assert db._idle == []
