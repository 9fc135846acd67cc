"""The soak bench (server/bench/bench_soak.py, soak_clients.py): its job-event check on made-up
sightings, its /proc reader, and the soak itself in a short run against a real `mothership serve`
(the figures computed, not their targets: a short run on a busy machine decides nothing)."""

from __future__ import annotations

import math
import os

import pytest

from server.bench import bench_soak as S
from server.bench.registry import BenchContext, discover_benchmarks
from server.bench.soak_clients import ExecutorEventSeen, job_event_check, tree_resources


def _job_events(job_id: str, first_seq: int) -> list[ExecutorEventSeen]:
    kinds = [("job_started", None, None), ("state", "retrieving", None), ("step_done", None, "grip"),
             ("state", "done", None), ("job_finished", None, None)]
    return [ExecutorEventSeen(first_seq + i, kind, job_id, state, step, None) for i, (kind, state, step) in
            enumerate(kinds)]


RECORD = {"states": [{"state": "retrieving"}, {"state": "done"}], "steps": [{"name": "grip", "status": "done"}]}


def test_the_check_counts_nothing_lost_when_every_viewer_saw_everything_in_order():
    events = _job_events("a", 1) + _job_events("b", 7)  # 6: a reset between the jobs, no job's
    check = job_event_check([events, list(events)], {"a": RECORD, "b": RECORD})
    assert (check["lost"], check["out_of_order"], check["record_mismatches"]) == (0, 0, 0)
    assert check["events_per_job"] == {"a": 5, "b": 5} and check["unfinished_jobs"] == []


def test_the_check_finds_a_lost_event_one_out_of_order_and_a_job_nobody_saw():
    events = _job_events("a", 1)
    lost_one = events[:2] + events[3:]  # the step_done never came
    swapped = [events[0], events[3], events[2], events[1], events[4]]  # the two states the wrong way round
    check = job_event_check([events, lost_one, swapped], {"a": RECORD, "ghost": RECORD})
    assert check["per_viewer"][1]["lost"] == 1 + 5  # its step, and the ghost's 2 + 2 states + 1 step
    assert check["per_viewer"][2]["out_of_order"] == 2 and check["per_viewer"][2]["lost"] == 5
    assert check["record_mismatches"] == 2  # viewer 1 has no step, viewer 2 its states in the wrong order
    assert check["lost"] == 3 * 5 + 1 and check["unfinished_jobs"] == ["ghost"]
    assert any("ghost" in p for p in check["problems"])


def test_the_resources_of_this_process_tree_are_read():
    mine = tree_resources(os.getpid())
    assert mine["rss_mb"] > 10 and mine["threads"] >= 1 and mine["fds"] >= 3 and mine["processes"] >= 1
    # the root, named so; each process's figure is rounded to 0.1 MB, the total is not
    assert mine["rss_mb_by_process"]["serve"] <= mine["rss_mb"] + 0.05
    assert tree_resources(2 ** 22 + 12345) == {"rss_mb": 0.0, "threads": 0, "fds": 0, "processes": 0,
                                               "rss_mb_by_process": {}}


def test_the_duration_comes_from_the_environment_or_the_mode_and_a_bad_one_is_refused():
    assert S.soak_plan(False, {}).duration_s == 600 and S.soak_plan(True, {}).duration_s == 60
    assert (S.soak_plan(False, {}).warmup_jobs, S.soak_plan(True, {}).warmup_jobs) == (1, 0)
    plan = S.soak_plan(False, {"MOTHERSHIP_BENCH_SOAK_S": "90", "MOTHERSHIP_BENCH_SOAK_JOB_PERIOD_S": "15"})
    assert (plan.duration_s, plan.job_period_s) == (90, 15)
    with pytest.raises(ValueError, match=r"^MOTHERSHIP_BENCH_SOAK_S: 'ten' is not a number of seconds"):
        S.soak_plan(True, {"MOTHERSHIP_BENCH_SOAK_S": "ten"})
    assert "soak" in discover_benchmarks()  # `mothership bench --only soak`


@pytest.mark.slow
def test_a_short_soak_against_a_real_serve_computes_every_figure(monkeypatch):
    monkeypatch.setenv("MOTHERSHIP_BENCH_SOAK_S", "5")  # one job (~30 s here), then the end's reading
    monkeypatch.setenv("MOTHERSHIP_BENCH_SOAK_JOB_PERIOD_S", "30")
    figures = {f.name: f for f in S.run(BenchContext(quick=True))}
    assert set(figures) == set(S.SPECS)
    missing = {n: f.extra.get("not_measured") for n, f in figures.items() if "not_measured" in f.extra}
    assert not missing, missing
    for name in ("rss_growth_mb", "threads_growth", "fds_growth", "state_p99_ms", "job_events_lost"):
        assert math.isfinite(figures[name].value) and figures[name].samples > 0, figures[name]
        assert figures[name].passed is not None
    assert figures["jobs_run"].value == 1  # quick: no warm-up job, one in the window
    assert figures["state_p99_ms"].samples >= 5 * 20  # 20 viewers, each every second, for more than 5 s
    extra = figures["job_events_lost"].extra
    assert extra["jobs_checked"] == figures["jobs_run"].value and extra["bus_seq_disorder"] == 0
    assert all(fps > 0 for fps in figures["rss_growth_mb"].extra["stream_fps"])
