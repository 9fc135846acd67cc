"""The executor's jobs: the newest in memory, the older finished ones in an archive (a console that runs for weeks).

A job's record is a few kB to tens of kB (every step, every cup, the plan's figures); a parlour runs
hundreds of jobs a day, so a console that kept them all in memory grew without bound. The registry keeps
the newest `keep_in_memory` jobs as objects. With an archive (server/storage/job_archive.py, given by the
console), older finished jobs are written there whole and dropped from memory; every answer — one job,
a page of the list, the total — reads both, so the API shows the same jobs either way. Without an
archive (benches, experiments, tests of the executor alone) every job stays in memory, as before.

Order: jobs are archived oldest first and only as a prefix of the list, so every archived job is older
than every job in memory. A job is written before it is dropped, so at every moment it is in one of the
two (a look-up that misses memory finds it archived).
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Protocol

from server.executor.errors import JobNotFoundError
from server.executor.job import Job

__all__ = ["JobArchiveLike", "JobRegistry", "KEEP_IN_MEMORY"]

log = logging.getLogger(__name__)

KEEP_IN_MEMORY = 200  # the newest jobs kept as objects: a dashboard's first page (100) and more, a few MB at most


class JobArchiveLike(Protocol):
    def put(self, jobs: list[dict[str, Any]]) -> None: ...
    def get(self, job_id: str) -> dict[str, Any] | None: ...
    def newest(self, limit: int, before: str | None = None) -> tuple[list[dict[str, Any]], bool]: ...


class JobRegistry:
    """Thread-safe. Its locks guard only its own lists (never a device, never the executor's lock)."""

    def __init__(self, archive: JobArchiveLike | None = None, keep_in_memory: int = KEEP_IN_MEMORY) -> None:
        if int(keep_in_memory) < 1:
            raise ValueError(f"keep_in_memory: at least 1 job (the running one), got {keep_in_memory}")
        self.archive = archive
        self.keep_in_memory = int(keep_in_memory)
        self._jobs: dict[str, Job] = {}
        self._order: list[str] = []
        self._archived = 0
        self._lock = threading.Lock()
        # held across an archiving (write, then drop) and across a page, so a page never shows a job twice
        self._moving = threading.Lock()

    def add(self, job: Job) -> bool:
        """Register `job` (newest); False if a job of that id is already in memory."""
        with self._lock:
            if job.job_id in self._jobs:
                return False
            self._jobs[job.job_id] = job
            self._order.append(job.job_id)
            return True

    def in_memory(self, job_id: str) -> Job | None:
        """The job object if it is in memory (the running job always is). A dict look-up: no lock needed."""
        return self._jobs.get(job_id)

    def as_dict(self, job_id: str) -> dict[str, Any]:
        """The job's snapshot, from memory or the archive; JobNotFoundError if neither has it."""
        job = self._jobs.get(job_id)
        if job is not None:
            return job.as_dict()
        found = self.archive.get(job_id) if self.archive is not None else None
        if found is None:
            raise JobNotFoundError(job_id)
        return found

    def all(self) -> list[dict[str, Any]]:
        """Every job, oldest first (memory and archive)."""
        page, total, _ = self.page(max(1, self.total()))
        return page

    def total(self) -> int:
        with self._lock:
            return len(self._order) + self._archived

    def page(self, limit: int, before: str | None = None) -> tuple[list[dict[str, Any]], int, str | None]:
        """The `limit` newest jobs made before job `before` (all when None), oldest first; with how many jobs
        there are and the `before` of the next older page (None when this page reaches the first job).
        JobNotFoundError for an unknown `before`."""
        limit = int(limit)
        with self._moving:
            with self._lock:
                order, archived = list(self._order), self._archived
                jobs = dict(self._jobs)
            total = len(order) + archived
            if before is None or before in jobs:
                end = len(order) if before is None else order.index(before)
                start = max(0, end - limit)
                page = [jobs[j].as_dict() for j in order[start:end]]
                if start > 0:
                    return page, total, order[start]
                if len(page) == limit or archived == 0 or self.archive is None:
                    return page, total, (order[0] if archived and page else None)
                older, more = self.archive.newest(limit - len(page))
            else:
                if self.archive is None:
                    raise JobNotFoundError(before)
                try:
                    older, more = self.archive.newest(limit, before)
                except KeyError:
                    raise JobNotFoundError(before) from None
                page = []
            page = older + page
            return page, total, (older[0]["job_id"] if more and older else None)

    def archive_old(self) -> int:
        """Move the oldest finished jobs beyond `keep_in_memory` to the archive; returns how many moved. A failed
        write keeps them in memory (logged): nothing is lost, memory is merely not freed this time."""
        if self.archive is None:
            return 0
        with self._moving:
            with self._lock:
                extra = len(self._order) - self.keep_in_memory
                moving: list[Job] = []
                for job_id in self._order[:max(0, extra)]:
                    job = self._jobs[job_id]
                    if not job.finished:
                        break  # only a prefix moves: the archive stays older than memory
                    moving.append(job)
            if not moving:
                return 0
            try:
                self.archive.put([job.as_dict() for job in moving])
            except Exception:  # noqa: BLE001 - the jobs stay in memory; the console goes on
                log.exception("could not archive %d finished jobs; they stay in memory", len(moving))
                return 0
            with self._lock:
                for job in moving:
                    del self._jobs[job.job_id]
                del self._order[:len(moving)]
                self._archived += len(moving)
            return len(moving)
