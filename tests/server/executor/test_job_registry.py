"""server/executor/registry.py with the console's archive (server/storage/job_archive.py) on a real SQLite
file: the newest jobs in memory, older finished ones in the database, and every answer as if all were in
memory — one job, the pages, the total; a running job never leaves memory; a failed write loses nothing."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.executor import JobNotFoundError
from server.executor.job import Job
from server.executor.registry import JobRegistry
from server.storage.job_archive import JobArchive
from server.storage.recording import open_database


@pytest.fixture
def db(tmp_path):
    database = open_database(tmp_path / "mothership.sqlite3")
    yield database
    database.close()


def _job(n: int, state: str = "done") -> Job:
    return Job(f"job{n:04d}", "overlapped", state=state, created_s=float(n), ended_s=float(n) + 1.0,
               steps=[{"name": "approach", "n": n}], cups=[{"cup": c, "state": "attached"} for c in (1, 2, 3, 4)])


def _fill(registry: JobRegistry, n: int) -> list[Job]:
    jobs = [_job(i) for i in range(n)]
    for job in jobs:
        assert registry.add(job)
        registry.archive_old()  # as the executor does after each start
    return jobs


def _walk(registry: JobRegistry, limit: int) -> list[str]:
    seen: list[str] = []
    before = None
    while True:
        page, total, before = registry.page(limit, before)
        assert len(page) <= limit and total == registry.total()
        seen = [j["job_id"] for j in page] + seen
        if before is None:
            return seen
        assert before == page[0]["job_id"]


def test_the_oldest_finished_jobs_move_to_the_database_and_read_back_the_same(db):
    registry = JobRegistry(JobArchive(db, session_id=None), keep_in_memory=2)
    jobs = _fill(registry, 5)
    assert [j.job_id for j in jobs if registry.in_memory(j.job_id) is not None] == ["job0003", "job0004"]
    assert registry.total() == 5
    for job in jobs:  # from memory or the database, the same snapshot
        assert registry.as_dict(job.job_id) == job.as_dict()
    page, total, next_before = registry.page(3)
    assert [j["job_id"] for j in page] == ["job0002", "job0003", "job0004"] and (total, next_before) == (5, "job0002")
    page, _, next_before = registry.page(3, "job0002")
    assert [j["job_id"] for j in page] == ["job0000", "job0001"] and next_before is None
    assert [j["job_id"] for j in registry.all()] == [j.job_id for j in jobs]
    with pytest.raises(JobNotFoundError):
        registry.as_dict("nosuchjob")
    with pytest.raises(JobNotFoundError):
        registry.page(3, "nosuchjob")


def test_an_unfinished_job_stays_in_memory_and_keeps_the_order(db):
    registry = JobRegistry(JobArchive(db, session_id=None), keep_in_memory=1)
    running = _job(0, state="approaching")
    registry.add(running)
    registry.add(_job(1))
    assert registry.archive_old() == 0  # only a prefix of finished jobs moves: job0000 is still running
    assert registry.in_memory("job0000") is running and registry.in_memory("job0001") is not None
    running.state = "done"
    assert registry.archive_old() == 1 and registry.in_memory("job0000") is None
    assert [j["job_id"] for j in registry.all()] == ["job0000", "job0001"]


def test_a_failed_write_keeps_the_jobs_in_memory(db):
    class Broken(JobArchive):
        def put(self, jobs):
            raise OSError("disk full")

    registry = JobRegistry(Broken(db, session_id=None), keep_in_memory=1)
    jobs = _fill(registry, 3)
    assert all(registry.in_memory(j.job_id) is j for j in jobs)
    assert [j["job_id"] for j in registry.all()] == [j.job_id for j in jobs]


def test_without_an_archive_every_job_stays_in_memory():
    registry = JobRegistry(None, keep_in_memory=1)
    jobs = _fill(registry, 4)
    assert all(registry.in_memory(j.job_id) is j for j in jobs)
    assert _walk(registry, 3) == [j.job_id for j in jobs]
    with pytest.raises(ValueError, match="keep_in_memory"):
        JobRegistry(None, keep_in_memory=0)


def test_each_console_session_has_its_own_archive(db):
    first = JobRegistry(JobArchive(db, session_id=None), keep_in_memory=1)
    _fill(first, 3)
    with db.transaction() as conn:
        session = conn.execute("INSERT INTO console_sessions (started_at, mode) VALUES ('now', 'sim')").lastrowid
    second = JobRegistry(JobArchive(db, session_id=session), keep_in_memory=1)
    assert second.total() == 0 and second.page(10) == ([], 0, None)
    with pytest.raises(JobNotFoundError):
        second.as_dict("job0000")


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 30), keep=st.integers(1, 8), limit=st.integers(1, 12))
def test_paging_walks_every_job_once_in_order_however_many_are_archived(tmp_path_factory, n, keep, limit):
    database = open_database(tmp_path_factory.mktemp("registry") / "mothership.sqlite3")
    try:
        registry = JobRegistry(JobArchive(database, session_id=None), keep_in_memory=keep)
        jobs = _fill(registry, n)
        assert registry.total() == n
        assert sum(registry.in_memory(j.job_id) is not None for j in jobs) == min(n, keep)
        assert _walk(registry, limit) == [j.job_id for j in jobs]
    finally:
        database.close()


def test_the_executor_archives_a_finished_job_when_the_next_starts(db):
    """Two real jobs on the twins (virtual clock) with one job kept in memory: once the second starts, the
    first is read back from the database exactly as it ended; the second, running, is in memory."""
    from server.executor import JobExecutor, return_cups_to_stand
    from tests.server.executor.conftest import virtual_lab

    with virtual_lab() as lab:
        executor = JobExecutor(lab, archive=JobArchive(db, session_id=None), keep_in_memory=1)
        try:
            tips = lab.world.true_tips_robot()
            first = executor.start_job(teats_robot_mm=tips)
            ended = executor.wait(first, 60.0)
            assert ended["state"] == "done", ended["reason"]
            return_cups_to_stand(lab)  # the milking is over: the cups are back on their pads for the next cow
            second = executor.start_job(teats_robot_mm=tips)
            with db.reading() as conn:
                archived = [row[0] for row in conn.execute("SELECT job_id FROM archived_jobs")]
            assert archived == [first]
            assert executor.job(first) == ended and executor.job_snapshot(first) == ended
            assert executor.wait(first, 1.0) == ended and executor.wait_for_state(first, "done") == "done"
            assert executor._jobs.in_memory(second) is not None
            assert [j["job_id"] for j in executor.jobs()] == [first, second]
            page, total, next_before = executor.jobs_page(1)
            assert [j["job_id"] for j in page] == [second] and (total, next_before) == (2, second)
            last = executor.wait(second, 60.0)
            assert last["state"] == "done", last["reason"]
        finally:
            executor.close()
