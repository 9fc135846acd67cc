"""A grbl twin served on a real pty with a GrblLinearAxes driver connected to it (shared by the linear tests)."""

from __future__ import annotations

from dataclasses import dataclass, field

import serial

from drivers.grbl.driver import GrblLinearAxes
from drivers.sim.clock import ManualClock, RealTimeClock, SimClock
from drivers.sim.linear_physics import LinearAxesPhysics, LinearPhysicsConfig
from drivers.sim.linear_twin import GrblTwin
from drivers.sim.transport import TwinEndpoint
from tests.waiting import wait_for

DEADLINE_S = 10.0   # generous: a busy 2-core host is slow, the conditions are not


class Traffic:
    """Counts what the endpoint's serving thread does with a twin: its polls, the bytes handed to it, the
    connections it lost. Installed on the twin instance, so the endpoint calls the counting wrappers."""

    def __init__(self, twin: GrblTwin) -> None:
        self.polls = 0       # poll() calls entered
        self.received = 0    # bytes handed to data_received()
        self.lost = 0        # connection_lost() calls
        inner_poll, inner_data, inner_lost = twin.poll, twin.data_received, twin.connection_lost

        def poll() -> bytes:
            self.polls += 1
            return inner_poll()

        def data_received(data: bytes) -> bytes:
            self.received += len(data)
            return inner_data(data)

        def connection_lost() -> None:
            inner_lost()
            self.lost += 1

        twin.poll, twin.data_received, twin.connection_lost = poll, data_received, connection_lost

    def wait_polls(self, n: int = 2, timeout_s: float = DEADLINE_S) -> None:
        """Wait until `n` more polls have begun. With n >= 2 one whole poll began after this call and its
        output was written to the link (the next poll begins only after the write)."""
        target = self.polls + n
        wait_for(lambda: self.polls >= target, timeout_s, f"{n} more polls of the twin")


@dataclass
class LinearRig:
    driver: GrblLinearAxes
    twin: GrblTwin
    endpoint: TwinEndpoint
    clock: SimClock
    port: serial.SerialBase
    traffic: Traffic
    written: list[int] = field(default_factory=lambda: [0])   # [bytes the driver has written to its port]

    def close(self) -> None:
        self.driver.disconnect()
        self.endpoint.stop()

    def advance(self, seconds: float) -> None:
        """Advance a ManualClock and wait until the twin's poll loop has acted on the new time."""
        assert isinstance(self.clock, ManualClock)
        self.clock.advance_s(seconds)
        self.traffic.wait_polls(2)

    def settle(self, timeout_s: float = DEADLINE_S) -> None:
        """Wait until the twin has received every byte the driver wrote (a realtime byte too)."""
        wait_for(lambda: self.traffic.received >= self.written[0], timeout_s,
                 f"the twin to receive all {self.written[0]} bytes the driver wrote")


def open_rig(*, clock: SimClock | None = None, seed: int = 0, listen: str = "pty", connect: bool = True,
             physics: LinearPhysicsConfig | None = None, twin_options: dict | None = None,
             **driver_options) -> LinearRig:
    clock = clock or RealTimeClock(speed=40.0)
    twin = GrblTwin(LinearAxesPhysics(physics, seed=seed), clock, fault_seed=seed, **(twin_options or {}))
    traffic = Traffic(twin)
    endpoint = TwinEndpoint(twin, listen=listen)
    url = endpoint.start()
    twin.attach_endpoint(endpoint)
    port = serial.serial_for_url(url, baudrate=115200, timeout=0.2)
    written = [0]
    raw_write = port.write

    def counted_write(data):
        count = raw_write(data)
        written[0] += len(data)
        return count

    port.write = counted_write  # the driver's side of the count `LinearRig.settle` waits for
    options = dict(command_timeout_s=0.25, status_timeout_s=0.15, reset_timeout_s=0.5, retries=1, poll_interval_s=0.005)
    options.update(driver_options)
    driver = GrblLinearAxes(port, name="linear-test", **options)
    if connect:
        driver.connect()
    return LinearRig(driver, twin, endpoint, clock, port, traffic, written)
