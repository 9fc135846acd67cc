"""The console bench's pure helpers (server/bench/console_probe.py, bench_console.py): the /proc
process-tree CPU reader, percentiles, the TOML writer, the MJPEG part counter, stopping a process
tree. No `mothership serve` is started here."""

import asyncio
import math
import os
import subprocess
import sys
import time
import tomllib

import pytest

from server.bench import bench_console as B
from server.bench.console_probe import (BOUNDARY, Served, StreamCounter, dump_toml, parse_head, percentile_ms,
                                        process_tree, read_mjpeg, server_time_s, thread_cpu_s, tree_cpu_s)
from tests.waiting import wait_for

# burns ~0.3 s of CPU, says so in a file, then sleeps until killed
BURN = ("import sys, time\n"
        "while time.process_time() < 0.3: pass\n"
        "open(sys.argv[1], 'w').write('burnt')\n"
        "time.sleep(60)\n")
# starts the burner as its own child and waits for it
PARENT = "import subprocess, sys; subprocess.Popen([sys.executable, '-c', sys.argv[1], sys.argv[2]]).wait()"


def _wait_for(path, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.02)


def test_tree_cpu_counts_a_grandchild_while_it_runs_and_after_it_is_reaped(tmp_path):
    me = os.getpid()
    before = tree_cpu_s(me)
    marker = tmp_path / "burnt"
    child = subprocess.Popen([sys.executable, "-c", PARENT, BURN, str(marker)])
    try:
        _wait_for(marker)
        tree = process_tree(me)
        assert me in tree and child.pid in tree
        grandchildren = [pid for pid in process_tree(child.pid) if pid != child.pid]
        assert len(grandchildren) == 1
        running = tree_cpu_s(me)
        assert running - before >= 0.25  # the grandchild's burn, seen through two generations
        os.kill(grandchildren[0], 9)
        child.wait(10)  # the child reaps it, we reap the child: both now in our cutime
        assert child.pid not in process_tree(me)
        assert tree_cpu_s(me) >= running - 0.02  # nothing lost when they end
    finally:
        if child.poll() is None:
            for pid in process_tree(child.pid)[::-1]:
                os.kill(pid, 9)
            child.wait(10)


def test_a_process_that_does_not_exist_has_no_tree():
    assert process_tree(2 ** 22 + 12345) == []
    assert tree_cpu_s(2 ** 22 + 12345) == 0.0


def test_thread_cpu_names_the_main_thread_by_the_process_id():
    threads = thread_cpu_s(os.getpid())
    assert os.getpid() in threads and all(v >= 0 for v in threads.values())


def test_percentiles_in_milliseconds():
    samples = [i / 1000 for i in range(1, 101)]  # 1 … 100 ms
    assert percentile_ms(samples, 99) == pytest.approx(99.01)
    assert percentile_ms(samples, 50) == pytest.approx(50.5)
    assert percentile_ms([0.001, 0.002, 0.003], 50) == pytest.approx(2.0)
    assert math.isnan(percentile_ms([], 99))


def test_the_toml_writer_reads_back_as_the_default_config_and_awkward_strings():
    table = tomllib.loads(B._default_config_path().read_text())
    assert tomllib.loads(dump_toml(table)) == table
    odd = {"mode": "hardware", "devices": {"camera_left": {"source": '/tmp/a "b"\\c/left%03d.pgm', "loop": True,
                                                            "fps": 20.0, "n": 3, "xs": [1.5, 2.0]},
                                           "robot": {"outputs": {"pad": 0}}}}
    assert tomllib.loads(dump_toml(odd)) == odd


def test_head_and_server_timing_parsing():
    status, headers = parse_head(b"HTTP/1.1 422 Unprocessable\r\nContent-Length: 5\r\nServer-Timing: app;dur=1.25\r\n\r\n")
    assert status == 422 and headers["content-length"] == "5"
    assert server_time_s(headers) == pytest.approx(0.00125)
    assert math.isnan(server_time_s({}))


def test_the_mjpeg_counter_finds_boundaries_split_across_reads():
    async def scenario() -> StreamCounter:
        async def serve(reader, writer):
            await reader.readuntil(b"\r\n\r\n")
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace\r\n\r\n")
            for part in range(3):
                body = BOUNDARY + b"Content-Type: image/jpeg\r\n\r\n" + bytes([part]) * 5000 + b"\r\n"
                cut = 7 if part == 1 else len(body) // 2  # the second boundary split mid-word
                for piece in (body[:cut], body[cut:]):
                    writer.write(piece)
                    await writer.drain()
                    await asyncio.sleep(0.01)
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        counter = StreamCounter("left")
        async with server:
            await asyncio.wait_for(read_mjpeg("127.0.0.1", port, "t", counter), 10)
        return counter

    counter = asyncio.run(scenario())
    assert counter.status == 200 and counter.frames == 3
    assert counter.errors == ["the server closed the stream"]


def test_closing_a_served_process_ends_its_whole_tree(tmp_path):
    marker = tmp_path / "burnt"
    served = Served([sys.executable, "-c", PARENT, BURN, str(marker)], cwd=tmp_path, log_dir=tmp_path,
                    name="tree", env=dict(os.environ))
    _wait_for(marker)
    tree = process_tree(served.pid)
    assert len(tree) == 2
    served.close(timeout_s=5.0)

    def gone(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as stat:
                return stat.read().rsplit(")", 1)[1].split()[0] == "Z"
        except FileNotFoundError:
            return True

    wait_for(lambda: all(gone(pid) for pid in tree), 10.0, "every process of the tree ended")


def test_a_figure_passes_on_its_limit_and_nan_is_not_judged():
    assert B._figure("idle_cpu_cores", 0.2, 5, "w", {}).passed is True
    assert B._figure("idle_cpu_cores", 0.3, 5, "w", {}).passed is False
    assert B._figure("stream_fps_min_default", 14.3, 4, "w", {}, limit=14.25).passed is True
    assert B._figure("stream_fps_min_default", 15.0, 4, "w", {}, limit=14.25, ok=False).passed is False
    assert B._figure("state_p99_ms", float("nan"), 0, "w", {}).passed is None
    missing = B._not_measured("product_cpu_cores_4_clients", "why", {})
    assert math.isnan(missing.value) and missing.passed is None and missing.extra["not_measured"] == "why"
