"""The SQLite database: a real file, WAL, ordered migrations, one connection per thread."""

import sqlite3
import threading

import pytest

from server.storage.database import MIGRATIONS, Database, DatabaseError, Migration


def test_new_file_is_migrated_and_in_wal_mode(tmp_path):
    path = tmp_path / "herd.sqlite"
    with Database(path) as db:
        assert path.exists()
        assert db.journal_mode() == "wal"
        assert db.schema_version == MIGRATIONS[-1].version
        tables = {r[0] for r in db.connection().execute("SELECT name FROM sqlite_master WHERE type='table'")}
        assert {"schema_version", "cows", "teat_patterns"} <= tables


def test_migrations_apply_in_order_once_and_later_ones_are_added(tmp_path):
    path = tmp_path / "db.sqlite"
    Database(path).close()
    extra = MIGRATIONS + (Migration(MIGRATIONS[-1].version + 1, "recordings", "CREATE TABLE recordings (id INTEGER PRIMARY KEY);"),)
    with Database(path, migrations=extra) as db:
        rows = db.connection().execute("SELECT version FROM schema_version ORDER BY version").fetchall()
        assert [r[0] for r in rows] == [m.version for m in extra]
    with Database(path, migrations=extra) as db:  # re-opening applies nothing twice
        assert db.connection().execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == len(extra)
    with pytest.raises(DatabaseError, match="unknown to this software"):
        Database(path, migrations=MIGRATIONS)


def test_a_failing_migration_leaves_the_previous_version(tmp_path):
    path = tmp_path / "db.sqlite"
    broken = MIGRATIONS + (Migration(99, "broken", "CREATE TABLE a (x INTEGER); INSERT INTO nope VALUES (1);"),)
    with pytest.raises(sqlite3.OperationalError):
        Database(path, migrations=broken)
    with Database(path) as db:
        assert db.schema_version == MIGRATIONS[-1].version
        names = {r[0] for r in db.connection().execute("SELECT name FROM sqlite_master")}
        assert "a" not in names


def test_bad_migration_lists_and_memory_paths_are_refused(tmp_path):
    with pytest.raises(DatabaseError, match="ascending"):
        Database(tmp_path / "x.sqlite", migrations=(Migration(2, "b", ""), Migration(1, "a", "")))
    with pytest.raises(ValueError, match="path"):
        Database(":memory:")


def test_threads_get_their_own_connections_and_writes_do_not_collide(tmp_path):
    with Database(tmp_path / "db.sqlite") as db:
        with db.transaction() as conn:
            conn.execute("CREATE TABLE counter (n INTEGER)")
            conn.execute("INSERT INTO counter VALUES (0)")
        seen = []

        def work():
            seen.append(db.connection())  # kept: an ended thread's is closed and freed, and its id() reused
            for _ in range(50):
                with db.transaction() as conn:
                    n = conn.execute("SELECT n FROM counter").fetchone()[0]
                    conn.execute("UPDATE counter SET n = ?", (n + 1,))

        threads = [threading.Thread(target=work) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len({id(conn) for conn in seen}) == 4
        assert db.connection().execute("SELECT n FROM counter").fetchone()[0] == 200


def test_transaction_rolls_back_on_error(tmp_path):
    with Database(tmp_path / "db.sqlite") as db:
        with db.transaction() as conn:
            conn.execute("CREATE TABLE t (x INTEGER)")
        with pytest.raises(RuntimeError):
            with db.transaction() as conn:
                conn.execute("INSERT INTO t VALUES (1)")
                raise RuntimeError("boom")
        assert db.connection().execute("SELECT COUNT(*) FROM t").fetchone()[0] == 0


def test_a_missing_lower_version_is_applied_after_higher_ones(tmp_path):
    """Independent migration sets (storage 1, 2…; console 101…) must not skip each other."""
    from server.storage.database import MIGRATIONS, Database, Migration

    console = Migration(101, "console table", "CREATE TABLE console_things (id INTEGER PRIMARY KEY);")
    path = tmp_path / "mothership.sqlite"
    Database(path, migrations=MIGRATIONS + (console,)).close()
    later = Migration(2, "a later storage table", "CREATE TABLE later_things (id INTEGER PRIMARY KEY);")
    db = Database(path, migrations=MIGRATIONS + (later, console))
    tables = {row[0] for row in db.connection().execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"console_things", "later_things"} <= tables
    db.close()
