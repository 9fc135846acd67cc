"""An in-process serial link from a real driver to its twin, timed by the project's clock.

`InProcessEndpoint(protocol, clock).start()` returns a URL, `inproc://NAME`, that
`serial.serial_for_url` opens like any port (this module registers the scheme with pyserial). The
driver's bytes go to the twin's `data_received` the moment they are written; the twin's answer
becomes readable after the bytes' time on the wire at the port's baud rate (10 bits a byte), and
what the twin says by itself (`poll()`, an `EVT DONE`) is collected every `poll_s` of clock time
while the driver reads, as the pty endpoint's serving loop does in wall time — or, for a twin that
says when it next may speak (`next_event_s()`: the robot twin's move end), exactly then and at every
write, and otherwise when the driver's read times out. No thread of its own:
under a `VirtualClock` a read is a clock wait, so the whole link runs in clock time and the same
seed gives the same bytes at the same instants on any host. Ptys stay for the byte-level driver
tests and the real-time console (drivers/sim/transport.py).

A "drop" fault (`drop_requested.set()`) makes the twin go silent, as on a pty.
"""

from __future__ import annotations

import itertools
import math
import threading
import urllib.parse

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from drivers.clock import Clock
from drivers.sim.transport import TwinProtocol

SCHEME = "inproc"
POLL_S = 0.005            # clock s between the twin's unsolicited-output polls while a driver reads
BITS_PER_BYTE = 10        # start + 8 data + stop
MIN_WAIT_S = 0.0005       # clock s: a read never waits less than this for a twin's event (no spinning)

_ENDPOINTS: dict[str, InProcessEndpoint] = {}
_ENDPOINTS_LOCK = threading.Lock()
_NAMES = itertools.count(1)

if "drivers.sim.urlhandler" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("drivers.sim.urlhandler")


class InProcessEndpoint:
    """One twin reachable at `inproc://NAME` (same lifecycle as TwinEndpoint: start → url, stop)."""

    def __init__(self, protocol: TwinProtocol, clock: Clock, *, name: str = "twin", poll_s: float = POLL_S) -> None:
        if not (math.isfinite(poll_s) and poll_s > 0):
            raise ValueError(f"poll_s: must be a finite number > 0, got {poll_s!r}")
        self.protocol = protocol
        self.clock = clock
        self.poll_s = float(poll_s)
        self.name = name
        self.url = ""
        self.drop_requested = threading.Event()  # set: the twin goes silent (read by the port, never waited on)

    def start(self) -> str:
        key = f"{self.name}-{next(_NAMES)}"
        with _ENDPOINTS_LOCK:
            _ENDPOINTS[key] = self
        self.url = f"{SCHEME}://{key}"
        return self.url

    def stop(self) -> None:
        with _ENDPOINTS_LOCK:
            for key in [k for k, v in _ENDPOINTS.items() if v is self]:
                del _ENDPOINTS[key]

    def __enter__(self) -> InProcessEndpoint:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def endpoint_for(url: str) -> InProcessEndpoint:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != SCHEME or not parts.netloc:
        raise SerialException(f"expected {SCHEME}://NAME, got {url!r}")
    with _ENDPOINTS_LOCK:
        endpoint = _ENDPOINTS.get(parts.netloc)
    if endpoint is None:
        raise SerialException(f"{url!r}: no in-process twin of that name is running (was its lab closed?)")
    return endpoint


class InProcessSerial(SerialBase):
    """pyserial's port interface over an InProcessEndpoint: read timeouts are clock seconds."""

    def __init__(self, *args, **kwargs) -> None:
        self._endpoint: InProcessEndpoint | None = None
        self._rx = bytearray()
        self._deliveries: list[tuple[float, bytes]] = []  # (clock time readable, bytes), in time order
        self._changed = None
        self._polled_at: float | None = None  # the clock time the twin was last asked what it says by itself
        self._reader_wakes_at = -math.inf     # while a read waits: when it will look again by itself
        super().__init__(*args, **kwargs)

    # -- pyserial's lifecycle --------------------------------------------------------------------

    def open(self) -> None:
        if self.is_open:
            raise SerialException("port is already open")
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        self._endpoint = endpoint_for(self.portstr)
        self._changed = self._endpoint.clock.event()
        self._rx.clear()
        self._deliveries.clear()
        self.is_open = True

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            if self._endpoint is not None:
                self._endpoint.protocol.connection_lost()
            if self._changed is not None:
                self._changed.set()
        super().close()

    def _reconfigure_port(self, *args, **kwargs) -> None:
        if not (isinstance(self._baudrate, int) and self._baudrate > 0):
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    # -- bytes -------------------------------------------------------------------------------------

    def _wire_s(self, count: int) -> float:
        return BITS_PER_BYTE * count / float(self._baudrate)

    def write(self, data: bytes) -> int:
        if not self.is_open or self._endpoint is None:
            raise PortNotOpenError()
        data = bytes(data)
        endpoint = self._endpoint
        if endpoint.drop_requested.is_set():
            return len(data)
        reply = endpoint.protocol.data_received(data)
        self._polled_at = None  # what the twin says by itself may have changed
        if reply:
            at = endpoint.clock.now_s() + self._wire_s(len(data) + len(reply))
            self._deliveries.append((at, reply))
            if at < self._reader_wakes_at:  # a reader waiting past it must wake then (not now: nothing is in yet)
                set_at = getattr(self._changed, "set_at", None)  # a virtual clock's event: wake it just then
                if set_at is not None:
                    set_at(at)
                else:
                    self._changed.set()
        return len(data)

    def _collect(self) -> None:
        """Move the bytes due by now into the input buffer, and ask the twin what it says by itself."""
        endpoint = self._endpoint
        now = endpoint.clock.now_s()
        while self._deliveries and self._deliveries[0][0] <= now:
            self._rx += self._deliveries.pop(0)[1]
        # once per instant (and after each write): a twin's unsolicited output depends on time and on what it
        # was told, so asking again at the same instant with nothing written between cannot say more
        if not endpoint.drop_requested.is_set() and self._polled_at != now:
            self._polled_at = now
            self._rx += endpoint.protocol.poll()

    @property
    def in_waiting(self) -> int:
        if not self.is_open or self._endpoint is None:
            raise PortNotOpenError()
        self._collect()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open or self._endpoint is None:
            raise PortNotOpenError()
        clock = self._endpoint.clock
        timeout = self._timeout
        deadline = math.inf if timeout is None else clock.now_s() + max(0.0, float(timeout))
        while True:
            self._collect()
            if len(self._rx) >= size or clock.now_s() >= deadline or not self.is_open:
                break
            wake = min(deadline, self._next_poll_s(clock.now_s()))
            if self._deliveries:
                wake = min(wake, self._deliveries[0][0])
            self._changed.clear()
            self._reader_wakes_at = wake
            try:
                self._changed.wait(max(0.0, wake - clock.now_s()))
            finally:
                self._reader_wakes_at = -math.inf
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def _next_poll_s(self, now: float) -> float:
        """When to ask the twin again: its own word if it gives one (never a spin), else every poll_s."""
        hint = getattr(self._endpoint.protocol, "next_event_s", None)
        if hint is None:
            return now + self._endpoint.poll_s
        at = hint()
        return math.inf if at is None else max(at, now + MIN_WAIT_S)

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        self._collect()
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def out_waiting(self) -> int:
        return 0


__all__ = ["InProcessEndpoint", "InProcessSerial", "POLL_S", "SCHEME", "endpoint_for"]
