"""The camera hub without a lab: bounded buffer, freeze pinning, encode-once, latest-frame-only."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from drivers.camera import Frame
from server.camera_hub import CameraHub, FrameNotBufferedError
from tests.waiting import wait_for


def pair(i: int) -> tuple[Frame, Frame]:
    image = np.full((8, 10), i % 256, np.uint8)
    return Frame("left", i, i / 15, image), Frame("right", i, i / 15, image.copy())


def test_buffer_keeps_the_last_pairs_and_names_what_is_gone():
    hub = CameraHub(None, capacity=3)
    for i in range(1, 6):
        hub.add(*pair(i))
    assert hub.buffered_ids() == [3, 4, 5] and hub.latest().frame_id == 5
    assert hub.get(4).left.frame_id == 4
    with pytest.raises(FrameNotBufferedError, match="frame 1 is not in the recent-frames buffer"):
        hub.get(1)


def test_freeze_pins_a_pair_past_eviction():
    hub = CameraHub(None, capacity=2)
    hub.add(*pair(1))
    assert hub.freeze(True).frame_id == 1
    for i in range(2, 6):
        hub.add(*pair(i))
    assert hub.latest().frame_id == 1 and hub.get(1).frame_id == 1  # both feeds stay on it
    assert hub.freeze(True).frame_id == 1  # freezing again keeps the same pair
    assert hub.freeze(False) is None and hub.latest().frame_id == 5


def test_freeze_on_a_named_buffered_pair():
    hub = CameraHub(None, capacity=3)
    for i in range(1, 5):
        hub.add(*pair(i))
    assert hub.freeze(True, 3).frame_id == 3 and hub.latest().frame_id == 3  # not the newest (4)
    assert hub.freeze(True, 4).frame_id == 4  # frozen already: moves to the named pair
    for i in range(5, 9):
        hub.add(*pair(i))
    assert hub.freeze(True, 4).frame_id == 4  # the frozen pair, though evicted from the buffer
    with pytest.raises(FrameNotBufferedError, match="frame_id: frame 2 is not in the recent-frames buffer"):
        hub.freeze(True, 2)
    assert hub.latest().frame_id == 4  # a refused freeze changes nothing


def test_each_frame_is_encoded_once():
    hub = CameraHub(None)
    p = hub.add(*pair(1))
    first = hub.encode_jpeg(p, "left")
    assert hub.encode_jpeg(p, "left") is first


def test_a_slow_consumer_skips_to_the_newest_frame():
    hub = CameraHub(None)

    async def consume():
        hub.add(*pair(1))
        got = await hub.next_pair(None)
        for i in range(2, 9):  # seven frames arrive while the consumer is busy
            hub.add(*pair(i))
        newest = await hub.next_pair(got.frame_id)
        waiter = asyncio.create_task(hub.next_pair(newest.frame_id))
        await asyncio.sleep(0.05)
        assert not waiter.done()  # nothing new: it waits, it does not repeat
        hub.add(*pair(9))
        return got.frame_id, newest.frame_id, (await asyncio.wait_for(waiter, 2.0)).frame_id

    assert asyncio.run(consume()) == (1, 8, 9)


def test_a_failing_camera_is_one_fault_per_streak_and_the_grabber_survives():
    class Flaky:
        def __init__(self):
            self.calls = 0

        def read_pair(self):
            self.calls += 1
            if self.calls <= 3 or self.calls == 5:
                raise OSError("unplugged")
            return pair(self.calls)

    faults = []
    hub = CameraHub(Flaky(), on_fault=lambda source, message: faults.append((source, message)))
    hub.start()
    try:
        assert hub.wait_for_frame(10) is not None
        wait_for(lambda: hub.stereo.calls >= 7, 10.0, "the grabber to call the camera 7 times")
    finally:
        hub.stop()
    assert faults == [("camera", "OSError: unplugged"), ("camera", "OSError: unplugged")]
    assert hub.latest().frame_id >= 6


class CountingPair:
    """A stereo pair that counts its captures (each one a render in simulation)."""

    def __init__(self) -> None:
        self.reads = 0

    def read_pair(self):
        self.reads += 1
        return pair(self.reads)


def test_with_nobody_wanting_frames_the_grabber_rests_until_someone_does():
    stereo = CountingPair()
    hub = CameraHub(stereo, idle_after_s=0.3, min_period_s=0.01)
    hub.start()
    try:
        assert hub.wait_for_frame(10.0) is not None  # start-up wants a frame
        wait_for(lambda: hub.idle, timeout_s=10.0, what="the grabber to go idle 0.3 s after the last want")
        resting = stereo.reads
        for _ in range(20):  # the state monitor's look does not wake it
            assert hub.peek_latest().frame_id == resting
        assert hub.fps() == 0.0 and hub.idle and stereo.reads == resting
        newest = hub.latest()  # a consumer: the last pair at once, and fresh ones follow
        assert newest.frame_id == resting
        wait_for(lambda: stereo.reads >= resting + 3, timeout_s=10.0, what="grabbing to resume after want()")
        assert hub.latest().frame_id > resting
    finally:
        hub.stop()


def test_streams_of_frozen_feeds_let_the_grabber_rest_and_unfreezing_wakes_it():
    import asyncio  # noqa: PLC0415

    stereo = CountingPair()
    # longer than next_pair's 1 s wait, as the console's 2 s: a stream that asked on each wait would keep it busy
    hub = CameraHub(stereo, idle_after_s=1.5, min_period_s=0.01)
    hub.start()

    async def watch(frozen_id: int) -> None:
        """Two streams of the frozen feeds, waiting for a pair other than the one they showed: until
        the grabber rests (their 1 s waits ask for no new frame), then an unfreeze brings new pairs."""
        waiting = [asyncio.create_task(hub.next_pair(frozen_id)) for _ in range(2)]
        deadline = asyncio.get_running_loop().time() + 10.0
        while not hub.idle:
            assert asyncio.get_running_loop().time() < deadline, "the grabber never rested under frozen streams"
            await asyncio.sleep(0.05)
        resting = stereo.reads
        hub.freeze(False)
        shown = await asyncio.wait_for(asyncio.gather(*waiting), 10.0)
        assert all(p.frame_id != frozen_id for p in shown)
        while stereo.reads < resting + 3:  # grabbing again: the streams want frames
            assert asyncio.get_running_loop().time() < deadline + 10.0, "grabbing did not resume"
            await asyncio.sleep(0.05)

    try:
        assert hub.wait_for_frame(10.0) is not None
        frozen = hub.freeze(True)
        asyncio.run(watch(frozen.frame_id))
    finally:
        hub.stop()


def test_without_an_idle_limit_the_grabber_never_rests():
    stereo = CountingPair()
    hub = CameraHub(stereo, min_period_s=0.01)
    hub.start()
    try:
        wait_for(lambda: stereo.reads >= 60, timeout_s=20.0, what="60 captures with nobody asking")
        assert not hub.idle
    finally:
        hub.stop()


def test_an_idle_limit_must_be_positive():
    with pytest.raises(ValueError, match="idle_after_s"):
        CameraHub(None, idle_after_s=0.0)
