"""WS /api/v1/ws over a real socket (uvicorn on 127.0.0.1, the console's app): a client that does not
read loses superseded state snapshots but never an event, which all arrive in order; one whose backlog
passes the bus's bound is closed with 4429 and a reason, and its reconnection's hello continues the
numbering (issue 18, "Soak")."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from server.events import MAX_BACKLOG, MAX_BACKLOG_BYTES, SLOW_CLIENT_CLOSE
from tests.waiting import wait_for

PAD = "x" * 50_000  # ~50 kB a message: 400 of them are more than loopback's socket buffers hold
COUNT = 400


@contextmanager
def _served(data_dir: Path) -> Iterator[tuple[str, Any]]:
    """The console's app under uvicorn in a thread: (ws base URL, its Services)."""
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(data_dir=data_dir, host="127.0.0.1", port=0, viser_port=None))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    try:
        wait_for(lambda: server.started or not thread.is_alive(), 120.0, "uvicorn to start")
        assert thread.is_alive(), "uvicorn ended while starting"
        port = server.servers[0].sockets[0].getsockname()[1]
        yield f"ws://127.0.0.1:{port}/api/v1/ws", app.state.services
    finally:
        server.should_exit = True
        thread.join(30)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with _served(tmp_path_factory.mktemp("ws-slow")) as (url, services):
        token, _ = services.tokens.create("viewer", "slow-viewer")
        yield url, services, {"Authorization": f"Bearer {token}"}


def _job(n: int) -> dict:
    return {"type": "step_done", "seq": n, "job_id": "slow", "state": "applying", "t_s": float(n), "wall_time": 0.0,
            "step": f"s{n}", "phase": "applying", "started_s": 0.0, "ended_s": 1.0, "pad": PAD}


def _connect(url: str, headers: dict[str, str]):
    from websockets.asyncio.client import connect

    # max_queue=1: the client stops reading its socket once one message waits unread (it is "slow")
    return connect(url, additional_headers=headers, max_queue=1, max_size=2 ** 24, open_timeout=60)


def test_a_client_that_does_not_read_loses_states_but_every_event_arrives_in_order(served):
    url, services, headers = served
    bus = services.bus

    published: dict[str, set[int]] = {"state": set(), "job": set()}

    async def body() -> tuple[dict, list[dict]]:
        bus.max_backlog_bytes = 256 * 2 ** 20  # for the subscription made next: the bound is not what this tests
        try:
            async with _connect(url, headers) as ws:
                hello = json.loads(await ws.recv())
                return hello, await read_all(ws)
        finally:
            bus.max_backlog_bytes = MAX_BACKLOG_BYTES

    async def read_all(ws) -> list[dict]:
        for n in range(COUNT):  # published while the client reads nothing
            published["state"].add(bus.publish("state", {"pad": PAD, "n": n}, keep=False, plain=True))
            published["job"].add(bus.publish("job", _job(n), plain=True))
        got = []
        while not (got and got[-1]["type"] == "job" and got[-1]["data"]["seq"] == COUNT - 1):
            got.append(json.loads(await asyncio.wait_for(ws.recv(), 60.0)))
        return got

    hello, got = asyncio.run(body())
    assert hello["type"] == "hello" and isinstance(hello["seq"], int)
    assert all(m["seq"] <= hello["seq"] for m in hello["data"]["recent"])
    seqs = [m["seq"] for m in got]
    assert seqs[0] > hello["seq"] and seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert [m["data"]["seq"] for m in got if m["type"] == "job"] == list(range(COUNT))  # none lost, in order
    states = [m["data"]["n"] for m in got if m["type"] == "state" and "n" in m["data"]]
    # most states were superseded while the events waited (the last one too, maybe, by the console's own)
    assert len(states) < COUNT // 2, len(states)
    assert states == sorted(states)
    mine = published["state"] | published["job"]
    missing = mine - set(seqs)
    assert missing and missing <= published["state"]  # what a gap in seq hid: states only


def test_a_client_past_the_bound_is_closed_with_a_reason_and_its_reconnection_continues(served):
    from websockets.exceptions import ConnectionClosed

    url, services, headers = served
    bus = services.bus
    before = bus.subscriber_count
    published_through: dict[str, int] = {}

    async def body() -> tuple[list[dict], Any, dict]:
        bus.max_backlog = 50  # for the subscription made next
        try:
            async with _connect(url, headers) as ws:
                await ws.recv()  # hello
                wait_for(lambda: bus.subscriber_count == before + 1, 30.0, "the socket to subscribe")
                bus.max_backlog = MAX_BACKLOG
                for n in range(COUNT):
                    bus.publish("job", _job(n), plain=True)
                published_through["seq"] = bus.seq
                wait_for(lambda: bus.subscriber_count == before, 30.0, "the slow client to be unsubscribed")
                got = []
                closed = None
                try:
                    while True:
                        got.append(json.loads(await asyncio.wait_for(ws.recv(), 60.0)))
                except ConnectionClosed as error:
                    closed = error.rcvd
        finally:
            bus.max_backlog = MAX_BACKLOG
        async with _connect(url, headers) as again:
            hello = json.loads(await again.recv())
        return got, closed, hello

    started = time.monotonic()
    got, closed, hello = asyncio.run(body())
    assert closed is not None and closed.code == SLOW_CLIENT_CLOSE, closed
    assert closed.reason.startswith("too slow: 51 events") and "reconnect" in closed.reason
    jobs = [m["data"]["seq"] for m in got if m["type"] == "job"]
    assert jobs == list(range(len(jobs))) and len(jobs) < COUNT  # what it got came in order, then the close
    # the reconnection's hello: everything published before it is behind it (the console's own state messages
    # go on meanwhile, so the bus may be further on by now: CI saw 17 more under load)
    assert published_through["seq"] <= hello["seq"] <= bus.seq, (published_through, hello["seq"], bus.seq)
    recent = hello["data"]["recent"]
    assert recent and recent[-1]["seq"] <= hello["seq"] and recent[-1]["data"]["seq"] == COUNT - 1
    assert time.monotonic() - started < 120
