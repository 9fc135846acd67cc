"""Per-thread SQLite connections (server/storage/database.py): the connection of a thread that has ended is
closed when the next thread opens its own, so a console that starts threads all day (each job's, the
thread pool's) does not hold a connection — and its files — for each (found by the soak bench)."""

from __future__ import annotations

import sqlite3
import threading

import pytest

from server.storage.database import Database


def _open_in_a_thread(db: Database) -> sqlite3.Connection:
    box = {}
    thread = threading.Thread(target=lambda: box.setdefault("conn", db.connection()))
    thread.start()
    thread.join(10)
    return box["conn"]


def test_an_ended_threads_connection_is_closed_when_another_thread_opens_one(tmp_path):
    with Database(tmp_path / "t.sqlite") as db:
        mine = db.connection()
        ended = [_open_in_a_thread(db) for _ in range(5)]  # each closes the one before it
        for conn in ended[:-1]:
            with pytest.raises(sqlite3.ProgrammingError, match="closed"):
                conn.execute("SELECT 1")
        ended[-1].execute("SELECT 1")  # its thread has ended, but no thread has opened one since
        assert mine.execute("SELECT 1").fetchone()[0] == 1  # a live thread's stays open
        assert len(db._all) == 2  # this thread's and the last one's, not one per thread ever started
