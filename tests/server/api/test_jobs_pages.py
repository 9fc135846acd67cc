"""GET /api/v1/jobs a page at a time (issue 18, soak: twenty dashboards reading every job every 10 s
were the tail of /state's latency): the newest `limit` jobs oldest first, `total`, and `next_before`
walking back to the first job; the refusals name the field. On the real app, with 250 jobs that an
earlier run of the console never saw end (adopted as the journal's restart does: they do not run)."""

from __future__ import annotations

import pytest

from server.client import MothershipClient
from tests.server.api.conftest import call

N_JOBS = 250


def _interrupted(n: int) -> dict:
    return {"job_id": f"old{n:04d}", "schedule": "overlapped", "state": "interrupted", "created_s": float(n),
            "ended_s": float(n) + 0.5, "states": [{"state": "retrieving", "t_s": float(n)}],
            "interrupted": {"last_state": "retrieving"}}


@pytest.fixture(scope="module")
def jobs_console(console):
    known = [j["job_id"] for j in call(console, "GET", "/api/v1/jobs?limit=500", "viewer").json()["jobs"]]
    for n in range(N_JOBS):
        console.services.executor.adopt_interrupted(_interrupted(n))
    return console, known + [f"old{n:04d}" for n in range(N_JOBS)]


def test_the_default_page_is_the_newest_hundred_oldest_first(jobs_console):
    console, order = jobs_console
    answer = call(console, "GET", "/api/v1/jobs", "viewer")
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert [j["job_id"] for j in body["jobs"]] == order[-100:]
    assert body["total"] == len(order)
    assert body["next_before"] == order[-100]
    assert body["jobs"][-1]["state"] == "interrupted"


def test_the_pages_walk_back_to_the_first_job_without_gaps_or_repeats(jobs_console):
    console, order = jobs_console
    seen: list[str] = []
    before = None
    pages = 0
    while True:
        query = "?limit=64" + ("" if before is None else f"&before={before}")
        body = call(console, "GET", f"/api/v1/jobs{query}", "viewer").json()
        assert len(body["jobs"]) <= 64
        seen = [j["job_id"] for j in body["jobs"]] + seen
        pages += 1
        before = body["next_before"]
        if before is None:
            break
        assert before == body["jobs"][0]["job_id"]
    assert seen == order
    assert pages == -(-len(order) // 64)


def test_the_python_client_reads_the_same_pages(jobs_console):
    console, order = jobs_console
    # the TestClient's own transport: the client's requests go through the same app, lifespan and all
    with MothershipClient("http://testserver", console.tokens["viewer"],
                          transport=console.client._transport) as client:
        page = client.jobs_page(limit=10, before=order[-5])
        assert [j.job_id for j in page.jobs] == order[-15:-5]
        assert page.total == len(order) and page.next_before == order[-15]
        assert [j.job_id for j in client.jobs(limit=3)] == order[-3:]


@pytest.mark.parametrize(("query", "field", "status"), [
    ("?limit=0", "limit", 422),
    ("?limit=501", "limit", 422),
    ("?limit=ten", "limit", 422),
    ("?before=", "before", 422),
    ("?before=nosuchjob", "before", 404),
])
def test_a_bad_page_is_refused_naming_the_field(jobs_console, query, field, status):
    console, _ = jobs_console
    answer = call(console, "GET", f"/api/v1/jobs{query}", "viewer")
    assert answer.status_code == status, answer.text
    assert field in answer.text


def test_jobs_beyond_the_kept_are_read_back_from_the_database(jobs_console):
    """The console keeps the newest `jobs_kept_in_memory` (200) jobs as objects; the older ones above were
    written to the database's archived_jobs and dropped from memory — and every answer is the same."""
    console, order = jobs_console
    services = console.services
    kept = services.settings.jobs_kept_in_memory
    registry = services.executor._jobs
    in_memory = [job_id for job_id in order if registry.in_memory(job_id) is not None]
    assert in_memory == order[-kept:]  # the newest, and nothing older in memory
    with services.db.reading() as conn:
        archived = [row[0] for row in conn.execute("SELECT job_id FROM archived_jobs WHERE session_id = ? ORDER BY seq",
                                                   (services.recorder.session_id,))]
    assert archived == order[:-kept]
    first = call(console, "GET", f"/api/v1/jobs/{order[0]}", "viewer")
    assert first.status_code == 200, first.text
    assert first.json()["state"] == "interrupted" and first.json()["job_id"] == order[0]
    assert call(console, "GET", "/api/v1/jobs/nosuchjob", "viewer").status_code == 404
