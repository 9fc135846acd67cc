"""A twin on a real pty (or socket), a recorder of the bytes each side wrote, and a driver."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import serial

from drivers.epos.driver import EposServo
from drivers.sim.clock import RealTimeClock
from drivers.sim.epos_twin import EposTwin
from drivers.sim.servo_physics import ServoAxisPhysics
from drivers.sim.transport import TwinEndpoint
from tests.waiting import wait_for

# Short timeouts keep the fault tests fast; motion runs 50× faster than the wall clock.
READ_TIMEOUT_S = 0.05
CLOCK_SPEED = 50.0


class Recorder:
    """A TwinProtocol that passes everything to `inner` and keeps both directions' bytes."""

    def __init__(self, inner):
        self.inner = inner
        self.from_driver = bytearray()
        self.from_twin = bytearray()
        self.received = 0  # every byte from the driver so far, never cleared

    def data_received(self, data: bytes) -> bytes:
        self.from_driver += data
        self.received += len(data)
        reply = self.inner.data_received(data)
        self.from_twin += reply
        return reply

    def poll(self) -> bytes:
        return self.inner.poll()

    def connection_lost(self) -> None:
        self.inner.connection_lost()

    def clear(self) -> None:
        self.from_driver.clear()
        self.from_twin.clear()


@dataclass
class Rig:
    twin: EposTwin
    recorder: Recorder
    endpoint: TwinEndpoint
    clock: RealTimeClock
    servo: EposServo
    written: list[int]  # [bytes the driver has written to its port]

    def settle(self, timeout_s: float = 10.0) -> None:
        """Wait until the twin has received every byte the driver wrote (its last acknowledgement too)."""
        wait_for(lambda: self.recorder.received >= self.written[0], timeout_s,
                 f"the twin to receive all {self.written[0]} bytes the driver wrote")

    @property
    def physics(self) -> ServoAxisPhysics:
        return self.twin.physics

    def now_s(self) -> float:
        return self.clock.now_s()


def make_rig(*, listen="pty", axis_index=0, seed=7, initial_angle_rad=-0.3, retries=3, **driver_options) -> Rig:
    clock = RealTimeClock(CLOCK_SPEED)
    physics = ServoAxisPhysics(axis_index, seed, initial_angle_rad=initial_angle_rad)
    twin = EposTwin(physics, clock, node_id=1, rng=seed)
    recorder = Recorder(twin)
    endpoint = TwinEndpoint(recorder, listen=listen)
    url = endpoint.start()
    twin.drop_hook = endpoint.drop_requested.set
    port = serial.serial_for_url(url, baudrate=38400, timeout=READ_TIMEOUT_S)
    options = dict(name="servo1", node_id=1, min_angle_rad=-math.pi, max_angle_rad=math.pi, retries=retries,
                   resync_s=0.04, poll_interval_s=0.005)
    options.update(driver_options)
    written = [0]
    write = port.write

    def counted_write(data):
        written[0] += len(data)
        return write(data)

    port.write = counted_write  # the driver's side of the count `Rig.settle` waits for
    servo = EposServo(port, **options)
    return Rig(twin, recorder, endpoint, clock, servo, written)


@pytest.fixture
def rig():
    rig = make_rig()
    rig.servo.connect()
    yield rig
    rig.servo.disconnect()
    rig.endpoint.stop()


@pytest.fixture
def homed_rig(rig):
    rig.servo.enable()
    rig.servo.home(timeout_s=5)
    return rig


@pytest.fixture
def slow_homed_rig():
    """Moves of ~3 rad take ~0.2 s of wall clock: room to act mid-move even on a loaded machine."""
    rig = make_rig(speed_rad_s=0.3)
    rig.servo.connect()
    rig.servo.enable()
    rig.servo.home(timeout_s=5)
    yield rig
    rig.servo.disconnect()
    rig.endpoint.stop()
