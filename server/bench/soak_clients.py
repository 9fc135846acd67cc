"""What the soak bench (server/bench/bench_soak.py) measures with: a dashboard viewer, the serve process
tree's resources from /proc, and the check that every viewer saw every job event in order.

A `DashboardViewer` does what web/dashboard.js does — GET /state and GET /jobs?limit=100 when it
loads (the list again after a reconnection), its WebSocket on /api/v1/ws read message by message
(and reconnected a second after a close, as web/common.js does), GET /jobs/{id} of the job that a
job's start, end, abort or fault names, 300 ms after it (of the running job after an E-stop or a
reset) — and, beside that, GET /state every `state_poll_s` (the page itself reads /state only when it
loads and after a device action; the soak polls it to measure its latency under load). Each
request is timed from its first byte sent to its last received, on one keep-alive connection per
viewer (console_probe.RawHttp: cheap, so the bench's own CPU on the shared cores stays small).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from server.bench.console_probe import RawHttp, process_tree, server_time_s

__all__ = ["DashboardViewer", "ExecutorEventSeen", "job_event_check", "tree_resources"]

JOBS_SHOWN = 100  # web/dashboard.js: GET /jobs?limit=JOBS_SHOWN
JOBS_SOON_S = 0.3  # loadJobSoon() / loadJobsSoon()
RECONNECT_S = 1.0
# the bus's envelope starts with its seq and type (server/events.py): a state message is read that far only
_HEAD = re.compile(r'^\{"seq": (\d+), "type": "(\w+)"')
JOB_LIST_EVENTS = ("job_finished", "job_started", "abort", "fault")  # dashboard.js onEvent → loadJobsSoon


# -- the serve tree's resources --------------------------------------------------------------------

def _status_fields(pid: int) -> dict[str, str]:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return {}
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def tree_resources(root: int) -> dict[str, Any]:
    """RSS (MB), threads and open file descriptors of `root` and its live descendants (/proc)."""
    rss_kb = threads = fds = 0
    by_process: dict[str, float] = {}
    pids = process_tree(root)
    for pid in pids:
        status = _status_fields(pid)
        if not status:
            continue
        rss_kb += int(status.get("VmRSS", "0 kB").split()[0])
        name = "serve" if pid == root else f"child {pid}"
        by_process[name] = round(int(status.get("VmRSS", "0 kB").split()[0]) / 1024.0, 1)
        threads += int(status.get("Threads", "0"))
        try:
            fds += len(os.listdir(f"/proc/{pid}/fd"))
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            pass
    return {"rss_mb": rss_kb / 1024.0, "threads": threads, "fds": fds, "processes": len(pids),
            "rss_mb_by_process": by_process}


# -- a dashboard viewer ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ExecutorEventSeen:
    """One executor event as a viewer got it (a "job" message's data, or an executor's "fault"/"estop")."""

    seq: int  # the executor's own number (server/executor/events.py)
    kind: str
    job_id: str | None
    state: str | None
    step: str | None
    bus_seq: int | None  # the bus's envelope number
    via_hello: bool = False  # recovered from a reconnect's hello (`recent`), not received live


@dataclass
class DashboardViewer:
    index: int
    host: str
    port: int
    token: str
    state_poll_s: float
    events: list[ExecutorEventSeen] = field(default_factory=list)
    messages: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    bus_seq_gaps: int = 0  # bus messages it never got: superseded snapshots (state), by the bus's design
    bus_seq_disorder: int = 0  # a bus seq not above the last one: must stay 0
    last_bus_seq: int | None = None
    hellos: int = 0
    closes: list[list[Any]] = field(default_factory=list)  # [code, reason] of each close the server made
    ws_errors: list[str] = field(default_factory=list)
    state_samples: list[tuple[float, float, float]] = field(default_factory=list)  # (monotonic at, s, server s)
    jobs_samples: list[tuple[float, float, int]] = field(default_factory=list)  # GET /jobs… (monotonic at, s, bytes)
    non_200: int = 0
    http_errors: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._due: dict[str, float] = {}  # request path -> monotonic time it is due (the page's timers)
        self._wake = asyncio.Event()
        self._running_job: str | None = None  # the newest job seen started and not seen ended

    async def run(self) -> None:
        """Until cancelled: the socket and the page's requests."""
        await asyncio.gather(self._socket(), self._requests())

    # -- the WebSocket ---------------------------------------------------------------------------

    async def _socket(self) -> None:
        from websockets.asyncio.client import connect  # noqa: PLC0415
        from websockets.exceptions import ConnectionClosed  # noqa: PLC0415

        url = f"ws://{self.host}:{self.port}/api/v1/ws"
        while True:
            try:
                async with connect(url, max_size=2 ** 24, open_timeout=60,
                                   additional_headers={"Authorization": f"Bearer {self.token}"}) as socket:
                    try:
                        async for text in socket:
                            self._on_text(text)
                    except ConnectionClosed:
                        pass
                    self.closes.append([socket.close_code, socket.close_reason])
            except asyncio.CancelledError:
                raise
            except Exception as error:  # noqa: BLE001 - reported; the page reconnects, so does this
                self.ws_errors.append(f"{type(error).__name__}: {error}"[:300])
            await asyncio.sleep(RECONNECT_S)

    def _on_text(self, text: str) -> None:
        self.messages += 1
        head = _HEAD.match(text[:64])
        if head is not None and head.group(2) == "state":  # the bulk of the traffic: its envelope is enough
            self._bus_seq(int(head.group(1)))
            self.by_type["state"] = self.by_type.get("state", 0) + 1
            return
        message = json.loads(text)
        kind = str(message.get("type"))
        self.by_type[kind] = self.by_type.get(kind, 0) + 1
        if kind == "hello":
            self._hello(message)
            return
        if kind == "pong":
            return
        self._bus_seq(message.get("seq"))
        self._take(message, via_hello=False)

    def _bus_seq(self, seq: Any) -> None:
        if not isinstance(seq, int):
            self.bus_seq_disorder += 1  # a bus message without its number
            return
        if self.last_bus_seq is not None:
            if seq <= self.last_bus_seq:
                self.bus_seq_disorder += 1
            else:
                self.bus_seq_gaps += seq - self.last_bus_seq - 1
        self.last_bus_seq = seq

    def _hello(self, message: dict[str, Any]) -> None:
        """A (re)connection: the events it missed meanwhile come from the hello's `recent`."""
        self.hellos += 1
        recent = (message.get("data") or {}).get("recent") or []
        if self.last_bus_seq is not None:
            for old in recent:
                if isinstance(old.get("seq"), int) and old["seq"] > self.last_bus_seq:
                    self._take(old, via_hello=True)
        if isinstance(message.get("seq"), int):
            self.last_bus_seq = message["seq"]  # the messages after the hello continue from here
        if self.hellos > 1:
            self._soon(f"/api/v1/jobs?limit={JOBS_SHOWN}")  # dashboard.js: a reconnection reads the list again

    def _take(self, message: dict[str, Any], *, via_hello: bool) -> None:
        kind, data = message.get("type"), message.get("data")
        if kind in ("estop", "reset") and self._running_job is not None:
            self._soon(f"/api/v1/jobs/{self._running_job}")
        if kind not in ("job", "fault", "estop") or not isinstance(data, dict):
            return
        if not (isinstance(data.get("seq"), int) and "t_s" in data and "wall_time" in data):
            return  # the console's own fault or E-stop entry, not an executor event
        self.events.append(ExecutorEventSeen(data["seq"], str(data.get("type")), data.get("job_id"),
                                             data.get("state"), data.get("step"), message.get("seq"), via_hello))
        job_id = data.get("job_id")
        if data.get("type") == "job_started" and job_id:
            self._running_job = str(job_id)
        if data.get("type") == "job_finished" and job_id == self._running_job:
            self._running_job = None
        if data.get("type") in JOB_LIST_EVENTS and job_id:
            self._soon(f"/api/v1/jobs/{job_id}")

    def _soon(self, path: str) -> None:
        self._due[path] = time.monotonic() + JOBS_SOON_S  # a later event for the same path restarts its timer
        self._wake.set()

    # -- the page's requests ---------------------------------------------------------------------

    async def _requests(self) -> None:
        while True:
            try:
                async with RawHttp(self.host, self.port, self.token) as http:
                    await self._get(http, "/api/v1/state")
                    await self._get(http, f"/api/v1/jobs?limit={JOBS_SHOWN}")
                    # the viewers' polls spread over the period, not all at once
                    next_state = time.monotonic() + self.state_poll_s * (self.index % 20) / 20
                    while True:
                        soon = min(self._due.values(), default=float("inf"))
                        wait_s = min(next_state, soon) - time.monotonic()
                        if wait_s > 0:
                            self._wake.clear()
                            try:
                                await asyncio.wait_for(self._wake.wait(), wait_s)
                            except TimeoutError:
                                pass
                            continue
                        now = time.monotonic()
                        if now >= next_state:
                            next_state = max(next_state + self.state_poll_s, now)
                            await self._get(http, "/api/v1/state")
                        for path in [path for path, due in self._due.items() if due <= now]:
                            del self._due[path]
                            await self._get(http, path)
            except asyncio.CancelledError:
                raise
            except Exception as error:  # noqa: BLE001 - reported; a new connection
                self.http_errors.append(f"{type(error).__name__}: {error}"[:300])
                await asyncio.sleep(RECONNECT_S)

    async def _get(self, http: RawHttp, path: str) -> None:
        at = time.monotonic()
        status, headers, body, elapsed = await http.request("GET", path)
        if status != 200:
            self.non_200 += 1
        if path.endswith("/state"):
            self.state_samples.append((at, elapsed, server_time_s(headers)))
        else:
            self.jobs_samples.append((at, elapsed, len(body)))


# -- every job event, in order ---------------------------------------------------------------------

def job_event_check(seen: list[list[ExecutorEventSeen]], records: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Whether every viewer (`seen[i]`: its executor events in arrival order) saw every event of every
    job in `records` (GET /api/v1/jobs/{id}), in order.

    A job's events are the executor's numbers from its first event anyone saw to its job_finished: the
    executor numbers every event it emits (one at a time, one job at a time) and the console publishes
    every one, so each number in that range is an event every viewer should have. Beside the count,
    each viewer's job states and finished steps are compared with the job's record.
    """
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    finished: set[str] = set()
    for event in (e for events in seen for e in events if e.job_id in records):
        first[event.job_id] = min(first.get(event.job_id, event.seq), event.seq)
        last[event.job_id] = max(last.get(event.job_id, event.seq), event.seq)
        if event.kind == "job_finished":
            finished.add(event.job_id)
    # a job no viewer heard of: each lost at least its start, its states and steps done, and its end
    unheard = {job: 2 + len(r.get("states") or []) + sum(s.get("status") == "done" for s in r.get("steps") or [])
               for job, r in records.items() if job not in first}
    lost = out_of_order = mismatched = 0
    per_viewer: list[dict[str, Any]] = []
    problems: list[str] = [f"no viewer saw any event of job {job}" for job in unheard]
    for index, events in enumerate(seen):
        numbers = [e.seq for e in events]
        disorder = sum(1 for a, b in zip(numbers, numbers[1:]) if b <= a)
        have = set(numbers)
        missing = sum(unheard.values())
        for job_id in first:
            gone = [n for n in range(first[job_id], last[job_id] + 1) if n not in have]
            missing += len(gone)
            if gone and len(problems) < 20:
                problems.append(f"viewer {index}: job {job_id} lost executor events {gone[:10]}")
            record = records[job_id]
            mine = [e for e in events if e.job_id == job_id]
            states = [e.state for e in mine if e.kind == "state"]
            steps = [e.step for e in mine if e.kind == "step_done"]
            want_states = [s["state"] for s in record.get("states") or []]
            want_steps = [s["name"] for s in record.get("steps") or [] if s.get("status") == "done"]
            if states != want_states or steps != want_steps:
                mismatched += 1
                if len(problems) < 20:
                    problems.append(f"viewer {index}: job {job_id} states {states} (record {want_states}), "
                                    f"{len(steps)} steps done (record {len(want_steps)})")
        lost += missing
        out_of_order += disorder
        per_viewer.append({"events": len(events), "lost": missing, "out_of_order": disorder,
                           "via_hello": sum(e.via_hello for e in events)})
    return {"lost": lost, "out_of_order": out_of_order, "record_mismatches": mismatched,
            "jobs_checked": len(records), "unfinished_jobs": sorted(set(records) - finished),
            "events_per_job": {job: last[job] - first[job] + 1 for job in first},
            "per_viewer": per_viewer, "problems": problems}
