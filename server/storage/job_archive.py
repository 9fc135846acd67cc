"""Finished jobs kept on disk instead of in the executor's memory (a console that runs for weeks).

The executor (server/executor/executor.py) keeps its newest `keep_in_memory` jobs as objects; an older
finished job is written here whole — its final `as_dict()`, the very JSON `GET /jobs/{id}` answered —
and dropped from memory. The executor then answers it from here, so `GET /jobs` and `GET /jobs/{id}`
show the same jobs, in the same order, as if all were still in memory.

One archive per console session (the jobs list is of this run of the console, as before: a restart
starts an empty list, beside the interrupted jobs it adopts). Jobs are written oldest first, so the
archive's order (`seq`) is the jobs' order, and every archived job is older than every job in memory.
"""

from __future__ import annotations

import json
from typing import Any

from server.storage.database import Database

__all__ = ["JobArchive"]


class JobArchive:
    """The archived jobs of one console session, in the project database (table `archived_jobs`)."""

    def __init__(self, db: Database, session_id: int | None) -> None:
        self.db = db
        self.session_id = session_id

    def put(self, jobs: list[dict[str, Any]]) -> None:
        """Write `jobs` (oldest first) in one transaction; a job already here is replaced, not repeated."""
        rows = [(self.session_id, str(job["job_id"]), json.dumps(job, allow_nan=False)) for job in jobs]
        with self.db.transaction() as conn:
            conn.executemany("INSERT INTO archived_jobs (session_id, job_id, data_json) VALUES (?, ?, ?)"
                             " ON CONFLICT (session_id, job_id) DO UPDATE SET data_json = excluded.data_json",
                             rows)

    def get(self, job_id: str) -> dict[str, Any] | None:
        with self.db.reading() as conn:
            row = conn.execute("SELECT data_json FROM archived_jobs WHERE session_id IS ? AND job_id = ?",
                               (self.session_id, str(job_id))).fetchone()
        return None if row is None else json.loads(row[0])

    def count(self) -> int:
        with self.db.reading() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM archived_jobs WHERE session_id IS ?",
                                    (self.session_id,)).fetchone()[0])

    def newest(self, limit: int, before: str | None = None) -> tuple[list[dict[str, Any]], bool]:
        """The `limit` newest archived jobs (all, or those before job `before`), oldest first; with whether
        older ones remain. KeyError when `before` is not archived."""
        with self.db.reading() as conn:
            if before is None:
                below = None
            else:
                row = conn.execute("SELECT seq FROM archived_jobs WHERE session_id IS ? AND job_id = ?",
                                   (self.session_id, str(before))).fetchone()
                if row is None:
                    raise KeyError(before)
                below = int(row[0])
            rows = conn.execute("SELECT data_json FROM archived_jobs WHERE session_id IS ? AND (? IS NULL OR seq < ?)"
                                " ORDER BY seq DESC LIMIT ?", (self.session_id, below, below, int(limit) + 1)).fetchall()
        older = len(rows) > limit
        return [json.loads(row[0]) for row in reversed(rows[:limit])], older
