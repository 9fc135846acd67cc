"""A slow MJPEG client over a real socket skips frames; the server never queues them (issue 6).

The real app on uvicorn (127.0.0.1, a free port) over the simulated lab, its cameras replaced by a
30 frames/s source of noisy (hard to compress, ~1 MB JPEG) frames so the kernel's socket buffers
fill after a few frames. The client reads one frame, stalls for 3 s, then reads on: it must see
a jump in frame ids (latest-frame-only), not the ~90 frames made meanwhile one after another.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
import uvicorn

from drivers.lab import build_lab
from server.app import create_app
from server.bench.console_server import RecordedPair, free_port
from server.settings import Settings
from drivers.camera import Frame
from tests.waiting import wait_for


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    lab = build_lab()
    lab.connect()
    noise = np.random.default_rng(1).integers(0, 256, (1024, 1360), dtype=np.uint8)
    frames = [(Frame("left", 1, 0.0, noise), Frame("right", 1, 0.0, noise[::-1].copy()))]
    lab.stereo.read_pair = RecordedPair(frames, 30.0, lab.clock).read_pair
    data_dir = tmp_path_factory.mktemp("live")
    port = free_port()
    app = create_app(Settings(data_dir=data_dir, bring_up=False, viser_port=None), lab=lab)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 60.0, "uvicorn to start")
    yield port, (data_dir / "admin-token").read_text().strip(), app
    server.should_exit = True
    thread.join(30)
    lab.close()


def _read_part_id(sock: socket.socket, buffer: bytearray) -> int:
    """Read until one whole part's header is in; return its frame id and drop it from the buffer."""
    while True:
        start = buffer.find(b"X-Frame-Id: ")
        end = buffer.find(b"\r\n\r\n", start) if start >= 0 else -1
        if end >= 0:
            frame_id = int(buffer[start + 12:end])
            del buffer[:end + 4]
            return frame_id
        chunk = sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("stream ended")
        buffer.extend(chunk)


def test_a_stalled_client_skips_to_the_newest_frames(live_server):
    port, token, app = live_server
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
    sock.settimeout(30)
    sock.connect(("127.0.0.1", port))
    sock.sendall(f"GET /api/v1/cameras/left/stream HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n\r\n".encode())
    buffer = bytearray()
    first = _read_part_id(sock, buffer)
    hub = app.state.services.hub
    # a slow browser: it reads nothing until the grabber has demonstrably made 60 more frames
    wait_for(lambda: hub.grabbed - first >= 60, 60.0, f"60 frames grabbed after frame {first}")
    ids = [first] + [_read_part_id(sock, buffer) for _ in range(12)]
    sock.close()
    gaps = np.diff(ids)
    assert np.all(gaps >= 1)
    assert gaps.max() >= 20, ids  # it skipped: nothing was queued for it


def test_a_fast_client_gets_every_frame_at_the_source_rate(live_server):
    port, token, app = live_server
    hub = app.state.services.hub
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.sendall(f"GET /api/v1/cameras/right/stream HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n\r\n".encode())
    buffer = bytearray()
    _read_part_id(sock, buffer)
    grabbed_before = hub.grabbed
    ids = [_read_part_id(sock, buffer) for _ in range(30)]
    grabbed = hub.grabbed - grabbed_before
    sock.close()
    assert np.all(np.diff(ids) >= 1), ids  # each part a newer frame
    # against the source, not the wall clock: a client that reads at once keeps pace with the grabber (the
    # stalled client above skips 20 and more; a machine too busy to encode each frame may skip one or two)
    assert np.diff(ids).max() <= 5 and len(ids) >= grabbed / 3, (ids, grabbed)
