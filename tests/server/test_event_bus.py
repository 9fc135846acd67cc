"""The event bus (server/events.py): a slow subscriber loses superseded snapshots, never an event; every
message is numbered; a backlog past the bound unsubscribes the client with a reason (issue 18, "Soak")."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest

from server.events import EventBus, SubscriberTooSlow, Subscription


def _job(n: int) -> dict:
    return {"type": "step_done", "seq": n, "job_id": "j1", "state": "applying", "t_s": float(n), "wall_time": 0.0,
            "step": f"s{n}", "phase": "applying", "started_s": 0.0, "ended_s": 1.0}


async def _delivered(loop: asyncio.AbstractEventLoop) -> None:
    """Until every callback the publishers queued on `loop` so far has run (call_soon is FIFO)."""
    done = loop.create_future()
    loop.call_soon_threadsafe(done.set_result, None)
    await done


def _drain(sub: Subscription) -> list[dict]:
    out = []
    while (text := sub.get_nowait()) is not None:
        out.append(json.loads(text))
    return out


def test_a_slow_subscriber_loses_states_never_job_events_and_gets_them_in_order():
    async def body() -> None:
        bus = EventBus()
        sub = bus.subscribe()
        for n in range(1, 41):  # nobody reads meanwhile
            bus.publish("state", {"n": n}, keep=False, plain=True)
            if n % 2 == 0:
                bus.publish("job", _job(n // 2), plain=True)
        bus.publish("selection", {"selection_id": 1}, plain=True)
        await _delivered(sub.loop)
        got = _drain(sub)
        jobs = [m["data"]["seq"] for m in got if m["type"] == "job"]
        states = [m["data"]["n"] for m in got if m["type"] == "state"]
        assert jobs == list(range(1, 21))  # every one, in order
        assert states == [40]  # only the latest snapshot: the older ones were superseded
        assert sub.dropped == 39
        seqs = [m["seq"] for m in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert seqs[-1] == bus.seq == 61 and got[-1]["type"] == "selection"
        # a gap in seq is only ever the dropped states
        assert sum(b - a - 1 for a, b in zip(seqs, seqs[1:])) + seqs[0] - 1 == 39

    asyncio.run(body())


def test_a_snapshot_keeps_its_place_in_seq_order_and_each_run_its_own_latest():
    async def body() -> None:
        bus = EventBus()
        sub = bus.subscribe()
        bus.publish("state", {"n": 1}, keep=False)
        bus.publish("calibration", {"event": "progress", "run_id": 1, "progress": 0.1}, keep=False)
        bus.publish("calibration", {"event": "progress", "run_id": 2, "progress": 0.5}, keep=False)
        bus.publish("job", _job(1))
        bus.publish("calibration", {"event": "progress", "run_id": 1, "progress": 0.2}, keep=False)
        bus.publish("cow", {"tag": "A", "event": "arrived"}, snapshot=False)
        await _delivered(sub.loop)
        got = [(m["type"], m["data"].get("run_id"), m["seq"]) for m in _drain(sub)]
        assert got == [("state", None, 1), ("calibration", 2, 3), ("job", None, 4), ("calibration", 1, 5),
                       ("cow", None, 6)]
        assert [m["seq"] for m in bus.recent()] == [4, 6]  # snapshots are not kept for the event log

    asyncio.run(body())


def test_a_backlog_past_the_bound_unsubscribes_with_a_reason_and_frees_it():
    async def body() -> None:
        bus = EventBus(max_backlog=10)
        sub, fast = bus.subscribe(), bus.subscribe()
        for n in range(1, 11):
            bus.publish("job", _job(n))
        await _delivered(sub.loop)
        assert sub.backlog == 10 and not sub.too_slow.is_set()
        assert len(_drain(fast)) == 10  # the fast one reads
        bus.publish("job", _job(11))
        await _delivered(sub.loop)
        assert sub.too_slow.is_set() and sub.backlog == 0 and bus.subscriber_count == 1
        with pytest.raises(SubscriberTooSlow, match=r"too slow: 11 events .* bound 10 .*reconnect") as raised:
            await asyncio.wait_for(sub.get(), 5.0)
        assert len(str(raised.value).encode()) <= 123  # it is a WebSocket close reason
        bus.publish("job", _job(12))
        await _delivered(sub.loop)
        assert sub.backlog == 0 and [m["data"]["seq"] for m in _drain(fast)] == [11, 12]

    asyncio.run(body())


def test_the_byte_bound_counts_what_is_queued_not_what_was_read():
    async def body() -> None:
        bus = EventBus(max_backlog_bytes=20_000)
        sub = bus.subscribe()
        big = {"tag": "x" * 4000, "event": "arrived"}
        for _ in range(4):
            bus.publish("cow", big)
        await _delivered(sub.loop)
        assert len(_drain(sub)) == 4  # read as it came: nothing piles up
        for _ in range(6):
            bus.publish("cow", big)
        await _delivered(sub.loop)
        assert sub.too_slow.is_set() and "MB" in (sub.reason or "")

    asyncio.run(body())


def test_a_waiting_reader_is_woken_and_gets_messages_from_other_threads_in_seq_order():
    async def body() -> None:
        bus = EventBus()
        sub = bus.subscribe()
        per_thread = 300

        def publisher(index: int) -> None:
            for n in range(per_thread):
                bus.publish("job", {**_job(n), "job_id": f"t{index}"}, plain=True)
                if n % 3 == 0:
                    bus.publish("state", {"n": n}, keep=False, plain=True)

        threads = [threading.Thread(target=publisher, args=(i,)) for i in range(4)]
        for thread in threads:
            thread.start()
        seqs, jobs = [], {f"t{i}": [] for i in range(4)}
        while sum(len(v) for v in jobs.values()) < 4 * per_thread:
            message = json.loads(await asyncio.wait_for(sub.get(), 10.0))
            seqs.append(message["seq"])
            if message["type"] == "job":
                jobs[message["data"]["job_id"]].append(message["data"]["seq"])
        for thread in threads:
            thread.join(10)
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert all(numbers == list(range(per_thread)) for numbers in jobs.values())

    asyncio.run(body())


def test_a_subscription_starts_after_the_seq_it_was_made_at_and_recent_can_end_there():
    async def body() -> None:
        bus = EventBus()
        bus.publish("cow", {"tag": "A", "event": "arrived"})
        bus.publish("cow", {"tag": "B", "event": "arrived"})
        sub = bus.subscribe()
        assert sub.start_seq == 2
        bus.publish("cow", {"tag": "C", "event": "arrived"})
        assert [m["data"]["tag"] for m in bus.recent(50, up_to_seq=sub.start_seq)] == ["A", "B"]
        await _delivered(sub.loop)
        assert [(m["seq"], m["data"]["tag"]) for m in _drain(sub)] == [(3, "C")]  # no duplicate of the hello's

    asyncio.run(body())
