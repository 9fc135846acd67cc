"""Serve a twin's byte protocol on a pty or a TCP socket, so real drivers talk to it unchanged.

A twin implements `TwinProtocol`: it is handed the bytes a driver wrote and returns the
bytes to answer; `poll()` lets it emit unsolicited bytes (events such as `EVT DONE`).
`TwinEndpoint(protocol).start()` returns the URL to hand `serial.serial_for_url`:
a pty slave path (`/dev/pts/N`) or `socket://127.0.0.1:PORT`.
"""

from __future__ import annotations

import os
import select
import socket
import threading
import tty
from typing import Protocol


class TwinProtocol(Protocol):
    def data_received(self, data: bytes) -> bytes: ...

    def poll(self) -> bytes: ...

    def connection_lost(self) -> None: ...


class TwinEndpoint:
    """Runs one twin protocol in a background thread on a pty (default) or a listening socket."""

    POLL_INTERVAL_S = 0.005   # wall s between polls of a twin that gives no hint of its next event
    IDLE_WAIT_S = 0.25        # wall s at most between looks at the stop flag while the twin has nothing to say
    MIN_WAIT_S = 0.0005       # wall s: never a spin, even for an event due now

    def __init__(self, protocol: TwinProtocol, *, listen: str = "pty") -> None:
        if listen != "pty" and not listen.startswith("socket://"):
            raise ValueError(f"listen: expected 'pty' or 'socket://HOST:PORT', got {listen!r}")
        self.protocol = protocol
        self.listen = listen
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None
        self.url = ""
        # Set to True by a fault injector to drop the connection (socket) or go silent (pty).
        self.drop_requested = threading.Event()

    def start(self) -> str:
        if self.listen == "pty":
            self._master_fd, self._slave_fd = os.openpty()
            tty.setraw(self._master_fd)
            tty.setraw(self._slave_fd)
            self.url = os.ttyname(self._slave_fd)
            target = self._serve_pty
        else:
            host, _, port = self.listen.removeprefix("socket://").rpartition(":")
            self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._server.bind((host or "127.0.0.1", int(port or 0)))
            self._server.listen(1)
            bound_host, bound_port = self._server.getsockname()[:2]
            self.url = f"socket://{bound_host}:{bound_port}"
            target = self._serve_socket
        self._thread = threading.Thread(target=target, name=f"twin-{type(self.protocol).__name__}", daemon=True)
        self._thread.start()
        return self.url

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master_fd, self._slave_fd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master_fd = self._slave_fd = None
        for sock in (self._client, self._server):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass

    def __enter__(self) -> TwinEndpoint:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- serving loops -------------------------------------------------------------------

    def _wait_s(self) -> float:
        """How long to wait for the driver's bytes before polling the twin again: until the twin's own
        next event if it says when (`next_event_s()`, clock time; None: only when spoken to), else
        POLL_INTERVAL_S. An idle console then wakes a few times a second, not 200 times per twin."""
        hint = getattr(self.protocol, "next_event_s", None)
        clock = getattr(self.protocol, "clock", None)
        if hint is None or clock is None:
            return self.POLL_INTERVAL_S
        at = hint()
        if at is None:
            return self.IDLE_WAIT_S
        ahead_s = max(0.0, float(at) - clock.now_s())
        to_real = getattr(clock, "real_seconds", None)
        wall_s = to_real(ahead_s) if to_real is not None else ahead_s
        if ahead_s > 0.0 and wall_s <= 0.0:
            return self.POLL_INTERVAL_S  # a manual clock (a test moves it): its time cannot be waited for
        return min(max(wall_s, self.MIN_WAIT_S), self.IDLE_WAIT_S)

    def _serve_pty(self) -> None:
        assert self._master_fd is not None
        fd = self._master_fd
        while not self._stop.is_set():
            readable, _, _ = select.select([fd], [], [], self._wait_s())
            if readable:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    data = b""
                if data and not self.drop_requested.is_set():
                    self._write_pty(fd, self.protocol.data_received(data))
            if not self.drop_requested.is_set():
                self._write_pty(fd, self.protocol.poll())

    @staticmethod
    def _write_pty(fd: int, data: bytes) -> None:
        if data:
            try:
                os.write(fd, data)
            except OSError:
                pass

    def _serve_socket(self) -> None:
        assert self._server is not None
        self._server.settimeout(self.POLL_INTERVAL_S * 20)
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            self._client = client
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._serve_client(client)
            self.protocol.connection_lost()
            self.drop_requested.clear()

    def _serve_client(self, client: socket.socket) -> None:
        with client:
            while not self._stop.is_set():
                if self.drop_requested.is_set():
                    return
                readable, _, _ = select.select([client], [], [], self._wait_s())
                if readable:
                    try:
                        data = client.recv(4096)
                    except OSError:
                        return
                    if not data:
                        return
                    reply = self.protocol.data_received(data)
                    if reply:
                        client.sendall(reply)
                pending = self.protocol.poll()
                if pending:
                    try:
                        client.sendall(pending)
                    except OSError:
                        return
