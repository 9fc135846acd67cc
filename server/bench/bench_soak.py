"""The soak: `mothership bench --only soak --json` (issue 18, "Soak").

A real `mothership serve` process (default config, fresh data dir, free ports; server/bench/serve_process.py)
runs for a while under what a parlour's console sees all day: 20 dashboard viewers (each its /api/v1/ws
socket read message by message and the page's requests — server/bench/soak_clients.py), 4 MJPEG
streams (the operator page's /api/v1/cameras/{cam}/stream, 2 per camera, read continuously) and a job
every 30 s, which the bench's operator runs as a person would: cups back on the stand
(POST /sim/cups/reset), the four tips clicked where the simulated cow's true projections put them
(GET /sim/projections, POST /selection), POST /apply, the job followed to its end (GET /jobs/{id}),
and POST /reset if it left the E-stop latched.

After a warm-up (the clients connected, one job done) the serve tree's RSS, threads and open files are
read from /proc; again after the last job at the end (both times between jobs, with every client still
connected, the median of a few reads). Figures:

- rss_growth_mb (≤ 50), threads_growth (≤ 0), fds_growth (≤ 0): end minus start;
- state_p99_ms (≤ 20): GET /api/v1/state as the viewers timed it during the soak;
- job_events_lost (= 0): executor events of a job that a viewer's socket did not bring (the check:
  soak_clients.job_event_check; also fails on events out of order or a viewer's job states or steps
  differing from GET /jobs/{id});
- jobs_run: how many, and their outcomes, in extra.

The duration is MOTHERSHIP_BENCH_SOAK_S seconds (default 600; --quick: 60, and no warm-up job: a smoke
run), the job period MOTHERSHIP_BENCH_SOAK_JOB_PERIOD_S (default 30; a job that takes longer delays the
next, they never overlap). The bench's clients share this machine's cores with
the server; their CPU is in extra, with the host's load average (reported, it decides nothing).
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.console_probe import RawHttp, StreamCounter, load_average, percentile_ms, read_mjpeg, tree_cpu_s
from server.bench.registry import BenchContext, Benchmark, Figure
from server.bench.serve_process import HOST, Console
from server.bench.serve_process import log as _log
from server.bench.soak_clients import DashboardViewer, job_event_check, tree_resources

BENCH = "soak"
N_VIEWERS = 20
STREAM_CAMS = ("left", "left", "right", "right")
FINAL_STATES = ("done", "aborted", "fault")
# name -> (unit, target text, limit, sense)
SPECS: dict[str, tuple[str, str | None, float, str]] = {
    "rss_growth_mb": ("MB", "<= 50 MB", 50.0, "<="),
    "threads_growth": ("threads", "<= 0", 0.0, "<="),
    "fds_growth": ("fds", "<= 0", 0.0, "<="),
    "state_p99_ms": ("ms", "<= 20 ms", 20.0, "<="),
    "job_events_lost": ("events", "= 0", 0.0, "<="),
    "jobs_run": ("jobs", None, float("nan"), "<="),
}


@dataclass(frozen=True)
class SoakPlan:
    duration_s: float  # from the first reading of the resources to the last job's start
    job_period_s: float
    warmup_jobs: int = 1  # run before the first reading (0 in the quick mode: a smoke run, not a soak)
    settle_s: float = 3.0  # after the clients connect, after a job, before the resources are read
    state_poll_s: float = 1.0
    job_timeout_s: float = 240.0
    samples: int = 5  # reads of the resources at each end, `sample_gap_s` apart
    sample_gap_s: float = 0.5


def soak_plan(quick: bool, env: dict[str, str] | None = None) -> SoakPlan:
    env = os.environ if env is None else env
    duration = _env_seconds(env, "MOTHERSHIP_BENCH_SOAK_S", 60.0 if quick else 600.0)
    period = _env_seconds(env, "MOTHERSHIP_BENCH_SOAK_JOB_PERIOD_S", 30.0)
    if quick:
        return SoakPlan(duration_s=duration, job_period_s=period, warmup_jobs=0, settle_s=2.0, samples=3)
    return SoakPlan(duration_s=duration, job_period_s=period)


def _env_seconds(env: Any, name: str, default: float) -> float:
    text = env.get(name)
    if text in (None, ""):
        return default
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a number of seconds; set it to e.g. 600") from None
    if not value > 0:
        raise ValueError(f"{name}: {value:g} s; give a positive number of seconds")
    return value


# -- the bench's operator -----------------------------------------------------------------------------

class JobFailed(RuntimeError):
    pass


async def _call(http: RawHttp, method: str, path: str, body: Any = None, *, want: tuple[int, ...] = (200,)) -> Any:
    status, _, answer, _ = await http.request(method, path, body)
    if status not in want:
        raise JobFailed(f"{method} {path}: HTTP {status} {answer[:300].decode(errors='replace')}")
    return json.loads(answer) if answer else None


async def run_job(http: RawHttp, timeout_s: float) -> dict[str, Any]:
    """One job as an operator runs it on the simulated cow (on `http`, a connection of the operator's
    token); a summary of its record (GET /jobs/{id}) at the end."""
    started = time.monotonic()
    await _call(http, "POST", "/api/v1/sim/cups/reset")
    truth = await _call(http, "GET", "/api/v1/sim/projections")
    pixels = {side: [p if p is not None and all(np.isfinite(x) for x in p) else None for p in truth[side]]
              for side in ("left", "right")}
    selection = await _call(http, "POST", "/api/v1/selection",
                            {"frame_id": truth["frame_id"], **pixels, "snap": False})
    if not selection.get("usable", False):
        raise JobFailed(f"the selection of frame {truth['frame_id']} is not usable: "
                        f"{(selection.get('placement') or {}).get('reasons')}")
    applied = await _call(http, "POST", "/api/v1/apply", {"selection_id": selection.get("selection_id")}, want=(202,))
    job_id = applied["job_id"]
    while True:
        record = await _call(http, "GET", f"/api/v1/jobs/{job_id}")
        if record["state"] in FINAL_STATES:
            break
        if time.monotonic() - started > timeout_s:
            raise JobFailed(f"job {job_id} not over in {timeout_s:g} s (state {record['state']})")
        await asyncio.sleep(0.5)
    state = await _call(http, "GET", "/api/v1/state")
    reset = False
    if (state.get("estop") or {}).get("latched"):
        await _call(http, "POST", "/api/v1/reset")
        reset = True
    return {"job_id": job_id, "state": record["state"], "reason": record.get("reason"),
            "cups_on": (record.get("outcome") or {}).get("cups_on"), "seconds": round(time.monotonic() - started, 2),
            "reset_after": reset}


# -- readings -------------------------------------------------------------------------------------

async def _resources(pid: int, plan: SoakPlan) -> dict[str, Any]:
    reads = []
    for index in range(plan.samples):
        if index:
            await asyncio.sleep(plan.sample_gap_s)
        reads.append(tree_resources(pid))
    return {"rss_mb": statistics.median(r["rss_mb"] for r in reads),
            "threads": statistics.median(r["threads"] for r in reads),
            "fds": statistics.median(r["fds"] for r in reads),
            "processes": reads[-1]["processes"], "reads": reads}


def _figure(name: str, value: float, samples: int, what: str, extra: dict[str, Any], *, ok: bool = True) -> Figure:
    unit, target, limit, sense = SPECS[name]
    passed = None if target is None or not np.isfinite(value) else bool(ok and value <= limit)
    return Figure(BENCH, name, float(value), unit, int(samples), what, target, passed, extra)


def _not_measured(name: str, why: str, extra: dict[str, Any]) -> Figure:
    return Figure(BENCH, name, float("nan"), SPECS[name][0], 0, "not measured", SPECS[name][1], None,
                  {**extra, "not_measured": why})


# -- the soak -------------------------------------------------------------------------------------

async def soak(console: Console, plan: SoakPlan) -> dict[str, Any]:
    """Runs the soak against `console` (ready, brought up); everything measured, for `figures()`."""
    viewers = [DashboardViewer(i, HOST, console.port, console.viewer, plan.state_poll_s) for i in range(N_VIEWERS)]
    counters = [StreamCounter(cam) for cam in STREAM_CAMS]
    tasks = [asyncio.create_task(v.run()) for v in viewers]
    tasks += [asyncio.create_task(read_mjpeg(HOST, console.port, console.viewer, c)) for c in counters]
    jobs: list[dict[str, Any]] = []
    failures: list[str] = []
    trace: list[dict[str, Any]] = []
    result: dict[str, Any] = {"viewers": viewers, "counters": counters, "jobs": jobs, "failures": failures,
                              "trace": trace, "plan": plan}

    async def one_job() -> None:
        # a connection per job: the server closes a keep-alive connection idle for 5 s (uvicorn's default)
        async with RawHttp(HOST, console.port, console.operator) as http:
            try:
                jobs.append(await run_job(http, plan.job_timeout_s))
            except JobFailed as error:
                failures.append(str(error))
                _log(f"job failed: {error}")
                state = await _call(http, "GET", "/api/v1/state")
                if (state.get("estop") or {}).get("latched"):
                    await _call(http, "POST", "/api/v1/reset")

    try:
        await asyncio.sleep(plan.settle_s)
        await _wait_for_frames(console, timeout_s=120.0)  # the cameras start grabbing once the streams want frames
        _log(f"warm-up: the clients connected, {plan.warmup_jobs} job(s)")
        for _ in range(plan.warmup_jobs):
            await one_job()
            await asyncio.sleep(plan.settle_s)
        result["start"] = await _resources(console.pid, plan)
        t0, cpu0, client0 = time.monotonic(), tree_cpu_s(console.pid), time.process_time()
        frames0 = [c.frames for c in counters]
        result["window_start"] = t0
        _log(f"soak: {plan.duration_s:g} s, a job every {plan.job_period_s:g} s; resources at start "
             f"{_brief(result['start'])}")
        k = 0
        while (due := t0 + k * plan.job_period_s) < t0 + plan.duration_s:
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            await one_job()
            trace.append({"t_s": round(time.monotonic() - t0, 1), **tree_resources(console.pid)})
            _log(f"  {time.monotonic() - t0:6.0f} s: {len(jobs)} jobs, {_brief(trace[-1])}")
            k += 1
        await asyncio.sleep(max(0.0, t0 + plan.duration_s - time.monotonic()))
        await asyncio.sleep(plan.settle_s)
        result["end"] = await _resources(console.pid, plan)
        t1 = time.monotonic()
        result["window_s"] = t1 - t0
        result["window_end"] = t1
        result["tree_cores"] = (tree_cpu_s(console.pid) - cpu0) / (t1 - t0)
        result["client_cores"] = (time.process_time() - client0) / (t1 - t0)
        result["stream_fps"] = [(c.frames - f0) / (t1 - t0) for c, f0 in zip(counters, frames0)]
        async with RawHttp(HOST, console.port, console.viewer) as http:
            result["records"] = {job["job_id"]: await _call(http, "GET", f"/api/v1/jobs/{job['job_id']}")
                                 for job in jobs}
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return result


async def _wait_for_frames(console: Console, *, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    async with RawHttp(HOST, console.port, console.viewer) as http:
        while True:
            state = await _call(http, "GET", "/api/v1/state")
            if (state.get("cameras") or {}).get("latest_frame_id") is not None:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the cameras gave no frame in {timeout_s:g} s with 4 streams open: "
                                   f"{state.get('cameras')}")
            await asyncio.sleep(0.5)


def _trends(trace: list[dict[str, Any]]) -> dict[str, float] | None:
    """The least-squares slope of each reading over the readings after every job, per 10 minutes: the two
    ends' difference says whether it grew, this whether it keeps growing (threads come and go with the
    thread pool's load, so one reading at each end is noisy)."""
    if len(trace) < 3:
        return None
    t = np.array([r["t_s"] for r in trace], dtype=float)
    return {name: round(float(np.polyfit(t, [r[name] for r in trace], 1)[0]) * 600.0, 2)
            for name in ("rss_mb", "threads", "fds")}


def _brief(reading: dict[str, Any]) -> str:
    return f"RSS {reading['rss_mb']:.1f} MB, {reading['threads']:g} threads, {reading['fds']:g} fds"


def figures(result: dict[str, Any], base: dict[str, Any]) -> list[Figure]:
    """The soak's figures from what `soak()` measured."""
    viewers: list[DashboardViewer] = result["viewers"]
    start, end = result["start"], result["end"]
    t0, t1 = result["window_start"], result["window_end"]
    outcomes: dict[str, int] = {}
    for job in result["jobs"]:
        outcomes[job["state"]] = outcomes.get(job["state"], 0) + 1
    closes = [c for v in viewers for c in v.closes]
    ws_errors = [e for v in viewers for e in v.ws_errors]
    extra = {**base, "window_s": round(result["window_s"], 1), "plan": vars(result["plan"]),
             "viewers": len(viewers), "streams": len(result["counters"]),
             "stream_fps": [round(f, 2) for f in result["stream_fps"]],
             "stream_errors": [f"{c.cam}: {e}" for c in result["counters"] for e in c.errors][:5],
             "tree_cpu_cores": round(result["tree_cores"], 3), "bench_client_cores": round(result["client_cores"], 3),
             "viewer_messages_per_s": round(sum(v.messages for v in viewers) / result["window_s"] / len(viewers), 2),
             "viewer_reconnects": sum(max(0, v.hellos - 1) for v in viewers), "ws_closes": closes[:5],
             "ws_errors": ws_errors[:5]}
    resources = {"start": {k: start[k] for k in ("rss_mb", "threads", "fds", "processes")},
                 "end": {k: end[k] for k in ("rss_mb", "threads", "fds", "processes")},
                 "reads_start": start["reads"], "reads_end": end["reads"], "trace": result["trace"],
                 "trend_per_10_min": _trends(result["trace"])}
    out = [
        _figure("rss_growth_mb", end["rss_mb"] - start["rss_mb"], len(end["reads"]),
                "RSS of the serve process tree at the end minus after the warm-up (median of its reads, between "
                "jobs, every client connected)", {**extra, **resources}),
        _figure("threads_growth", end["threads"] - start["threads"], len(end["reads"]),
                "threads of the serve process tree at the end minus after the warm-up", {**extra, **resources}),
        _figure("fds_growth", end["fds"] - start["fds"], len(end["reads"]),
                "open file descriptors of the serve process tree at the end minus after the warm-up",
                {**extra, **resources}),
    ]
    samples = [(s, server) for v in viewers for at, s, server in v.state_samples if t0 <= at <= t1]
    non_200 = sum(v.non_200 for v in viewers)
    jobs_s = [s for v in viewers for at, s, _ in v.jobs_samples if t0 <= at <= t1]
    jobs_bytes = max((b for v in viewers for _, _, b in v.jobs_samples), default=0)
    server = [x for _, x in samples if np.isfinite(x)]
    out.append(_figure("state_p99_ms", percentile_ms([s for s, _ in samples], 99), len(samples),
                       f"GET /api/v1/state p99 as the {len(viewers)} viewers timed it (each every "
                       f"{result['plan'].state_poll_s:g} s, its own keep-alive connection) during the soak, with the "
                       "4 streams and the jobs on",
                       {**extra, "median_ms": round(percentile_ms([s for s, _ in samples], 50), 3),
                        "max_ms": round(max((s for s, _ in samples), default=float("nan")) * 1e3, 3),
                        "server_timing_p99_ms": round(percentile_ms(server, 99), 3),
                        "jobs_requests_p99_ms": round(percentile_ms(jobs_s, 99), 3), "jobs_requests_samples": len(jobs_s),
                        "jobs_requests_bytes_max": jobs_bytes, "non_200": non_200,
                        "http_errors": [e for v in viewers for e in v.http_errors][:5]},
                       ok=non_200 == 0))
    check = job_event_check([v.events for v in viewers], result["records"])
    bus = {"bus_seq_gaps_total": sum(v.bus_seq_gaps for v in viewers),
           "bus_seq_disorder": sum(v.bus_seq_disorder for v in viewers),
           "messages_by_type_viewer0": viewers[0].by_type if viewers else {}}
    ok = check["out_of_order"] == 0 and check["record_mismatches"] == 0 and bus["bus_seq_disorder"] == 0 \
        and not check["unfinished_jobs"]
    out.append(_figure("job_events_lost", check["lost"], len(result["records"]) * len(viewers),
                       "executor events of the soak's jobs a viewer's /ws did not bring (any viewer, any job; "
                       "fails too on one out of order or a viewer's job states/steps differing from GET /jobs/{id})",
                       {**extra, **{k: v for k, v in check.items() if k != "per_viewer"},
                        "per_viewer_lost": [p["lost"] for p in check["per_viewer"]],
                        "events_recovered_from_hello": sum(p["via_hello"] for p in check["per_viewer"]), **bus},
                       ok=ok))
    out.append(_figure("jobs_run", len(result["jobs"]), len(result["jobs"]) + len(result["failures"]),
                       "jobs the bench's operator ran (the warm-up's included); outcomes in extra",
                       {**extra, "outcomes": outcomes, "failures": result["failures"][:10], "jobs": result["jobs"]}))
    return out


def run(ctx: BenchContext) -> list[Figure]:
    plan = soak_plan(ctx.quick)
    load = load_average()
    base: dict[str, Any] = {"load_average_at_start": load}
    figures_out: list[Figure] = []
    why = "not reached"
    with tempfile.TemporaryDirectory(prefix="mothership-bench-soak-") as tmp:
        console = Console(Path(tmp), "soak")
        try:
            _log(f"serve (default config) on port {console.port}; waiting for health and bring-up")
            console.wait_ready()
            console.wait_bringup()
            base.update(console.info())
            result = asyncio.run(soak(console, plan))
            base["load_average_at_end"] = load_average()
            figures_out = figures(result, base)
        except Exception as error:  # noqa: BLE001 - the figures say what failed
            why = f"{type(error).__name__}: {error}"
            _log(f"soak failed: {why}")
        finally:
            console.close()
    done = {f.name for f in figures_out}
    figures_out += [_not_measured(name, why, base) for name in SPECS if name not in done]
    order = list(SPECS)
    return sorted(figures_out, key=lambda f: order.index(f.name))


BENCHMARKS = [Benchmark(BENCH, "a real `mothership serve` under 20 dashboard viewers, 4 streams and a job every 30 s "
                        "(10 min): RSS, threads and fds growth, /state p99, job events lost", run)]
