"""A test double of the part of harvesters' API (harvesters.core 1.4) that genicam_camera uses.

It is not the library and no camera is behind it: none is attached where these tests run. It
keeps the real objects' names and shapes, so the driver cannot tell:

- `Harvester()`: `add_file(path, check_existence=, check_validity=)`, `update()`,
  `device_info_list` (items with `.serial_number`, `.model`, `.property_dict`),
  `create(index | {"serial_number": ...})` → an ImageAcquirer (one owner per camera, as with
  exclusive access), `reset()`.
- `ImageAcquirer`: `remote_device.node_map.<Feature>` (value nodes `.value`, commands
  `.execute()`; a feature the camera lacks raises AttributeError, as genicam's node map does),
  `start()`, `stop()`, `destroy()`, `try_fetch(timeout=)` → a Buffer or None.
- `Buffer`: a context manager whose exit queues it back (its memory is then the producer's again:
  this double scribbles over it), `.timestamp_ns` (or `.timestamp` + `.timestamp_frequency` for a
  producer without ns stamps), `.payload.components[0]` with `.data` (1-D), `.width`, `.height`,
  `.data_format`.

Behind it, a `FakeCamera` per serial. Its clock is the test's ManualClock (ns) minus the epoch of
its last timestamp reset, plus `offset_ns`. Each command takes `command_latency_s` of clock time.
In software trigger mode TriggerSoftware queues a frame stamped when it arrives; on a line, the
lab's pulse generator fires every `pulse_period_s` while a fetch waits, queuing a frame on every
camera wired to it at the same instant. A frame's image is filled with its trigger count, so a test
sees which trigger it came from. `FakeLab.log` records commands and delivered frames in order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from drivers.clock import ManualClock

SFNC = "sfnc"            # current feature names
PROSILICA_GIGE = "gige"  # older Allied Vision Prosilica GigE firmware names


class FakeNodeMap:
    """Features as attributes; a missing one raises AttributeError."""

    def __init__(self, nodes: dict[str, Any]) -> None:
        self.__dict__["_nodes"] = nodes

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["_nodes"][name]
        except KeyError:
            raise AttributeError(name) from None


class FakeValue:
    def __init__(self, value: Any, *, allowed: tuple | None = None, kind: type | None = None,
                 minimum: float | None = None) -> None:
        self._value, self.allowed, self.kind, self.minimum = value, allowed, kind, minimum
        self.writes: list[Any] = []

    @property
    def value(self) -> Any:
        return self._value

    @value.setter
    def value(self, value: Any) -> None:
        if self.kind is not None and type(value) is not self.kind:
            raise TypeError(f"expected {self.kind.__name__}, got {value!r}")
        if self.allowed is not None and value not in self.allowed:
            raise ValueError(f"{value!r} is not one of {self.allowed}")
        if self.minimum is not None and value < self.minimum:
            raise ValueError(f"{value!r} is out of range")
        self.writes.append(value)
        self._value = value


class FakeCommand:
    def __init__(self, action) -> None:
        self._action = action

    def execute(self) -> None:
        self._action()


@dataclass
class FakeCamera:
    lab: FakeLab
    serial: str
    model: str = "Prosilica GC1350"
    names: str = SFNC
    offset_ns: int = 0
    width: int = 8
    height: int = 6
    pixel_format: str = "Mono8"
    has_clock_reset: bool = True
    also_legacy: bool = False     # an SFNC camera that also keeps the old ExposureTimeAbs/GainRaw
    ns_timestamps: bool = True
    drop_triggers: int = 0        # triggers/pulses to miss
    hold_next: bool = False       # the next frame arrives only when release_held() is called
    trigger_delay_s: float = 0.0  # host held up before this camera's TriggerSoftware goes out
    incomplete_next: bool = False
    fail_stop: bool = False
    epoch_ns: int = 0
    triggers: int = 0
    resets: int = 0
    acquiring: bool = False
    opened: bool = False
    queue: list[tuple[int, np.ndarray]] = field(default_factory=list)
    held: list[tuple[int, np.ndarray]] = field(default_factory=list)

    def __post_init__(self) -> None:
        nodes: dict[str, Any] = {
            "AcquisitionMode": FakeValue("SingleFrame", allowed=("Continuous", "SingleFrame")),
            "TriggerSelector": FakeValue("FrameStart", allowed=("FrameStart", "AcquisitionStart")),
            "TriggerMode": FakeValue("Off", allowed=("On", "Off")),
            "TriggerSource": FakeValue("Freerun", allowed=("Freerun", "Software", "Line1", "Line2")),
            "TriggerActivation": FakeValue("RisingEdge", allowed=("RisingEdge", "FallingEdge")),
            "TriggerSoftware": FakeCommand(self._software_trigger),
            "PixelFormat": FakeValue("Mono8", allowed=("Mono8", "Mono12", "BayerRG8", "RGB8")),
            "Width": FakeValue(self.width), "Height": FakeValue(self.height),
        }
        if self.names == SFNC:
            nodes.update(ExposureAuto=FakeValue("Continuous", allowed=("Off", "Continuous")),
                         ExposureTime=FakeValue(5000.0, kind=float, minimum=10.0),
                         GainAuto=FakeValue("Continuous", allowed=("Off", "Continuous")),
                         Gain=FakeValue(0.0, kind=float, minimum=0.0))
            if self.has_clock_reset:
                nodes["TimestampReset"] = FakeCommand(self._reset_clock)
        if self.names != SFNC or self.also_legacy:
            nodes.update(ExposureTimeAbs=FakeValue(5000.0, kind=float, minimum=10.0),
                         GainRaw=FakeValue(0, kind=int, minimum=0))
            if self.has_clock_reset and self.names != SFNC:
                nodes["GevTimestampControlReset"] = FakeCommand(self._reset_clock)
        self.node_map = FakeNodeMap(nodes)

    def value(self, feature: str) -> Any:
        return getattr(self.node_map, feature).value

    def has(self, feature: str) -> bool:
        return feature in self.node_map.__dict__["_nodes"]

    def clock_ns(self) -> int:
        return int(round(self.lab.clock.now_s() * 1e9)) - self.epoch_ns + self.offset_ns

    def _reset_clock(self) -> None:
        self.lab.clock.advance_s(self.lab.command_latency_s)
        self.epoch_ns = int(round(self.lab.clock.now_s() * 1e9))
        self.resets += 1
        self.lab.log.append(("reset", self.serial))

    def _software_trigger(self) -> None:
        self.lab.clock.advance_s(self.trigger_delay_s + self.lab.command_latency_s)
        self.lab.log.append(("TriggerSoftware", self.serial))
        if self.value("TriggerMode") == "On" and self.value("TriggerSource") == "Software":
            self.trigger()

    def wired_to(self, line: str) -> bool:
        return self.acquiring and self.value("TriggerMode") == "On" and self.value("TriggerSource") == line

    def trigger(self, pulse: int | None = None) -> None:
        """An exposure starts now (if acquiring and not told to miss it). The image is filled with
        the pulse number, or for a software trigger with this camera's trigger count."""
        if not self.acquiring:
            return
        if self.drop_triggers > 0:
            self.drop_triggers -= 1
            return
        self.triggers += 1
        fill = self.triggers if pulse is None else pulse
        shot = (self.clock_ns(), np.full(self.width * self.height, fill % 256, np.uint8))
        if self.hold_next:
            self.hold_next = False
            self.held.append(shot)
        else:
            self.queue.append(shot)

    def release_held(self) -> None:
        self.queue.extend(self.held)
        self.held.clear()


class FakeBuffer:
    def __init__(self, camera: FakeCamera, timestamp_ns: int, data: np.ndarray) -> None:
        self._camera, self._timestamp_ns, self.queued = camera, timestamp_ns, False
        component = SimpleNamespace(data=data, width=camera.width, height=camera.height,
                                    data_format=camera.value("PixelFormat"))
        self.payload = SimpleNamespace(components=[component])

    @property
    def timestamp_ns(self) -> int:
        if not self._camera.ns_timestamps:
            raise RuntimeError("GenTL: INFO_TIMESTAMP_NS not available")
        return self._timestamp_ns

    @property
    def timestamp(self) -> int:  # ticks of a 125 MHz clock (a GigE camera's)
        return self._timestamp_ns // 8

    @property
    def timestamp_frequency(self) -> int:
        return 125_000_000

    def queue(self) -> None:
        self.payload.components[0].data[:] = 0xAB  # the producer refills this memory
        self.queued = True

    def __enter__(self) -> FakeBuffer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.queue()


class FakeImageAcquirer:
    def __init__(self, lab: FakeLab, camera: FakeCamera) -> None:
        self.lab, self.camera = lab, camera
        self.remote_device = SimpleNamespace(node_map=camera.node_map)
        self.stopped = self.destroyed = False

    def start(self) -> None:
        self.camera.acquiring = True

    def stop(self) -> None:
        self.camera.acquiring = False
        self.stopped = True
        if self.camera.fail_stop:
            raise RuntimeError("GenTL: AcquisitionStop failed (device lost)")

    def destroy(self) -> None:
        self.destroyed = True  # only the driver's own call sets this
        self.release()

    def release(self) -> None:
        self.camera.acquiring = self.camera.opened = False

    def try_fetch(self, *, timeout: float, is_raw: bool = False) -> FakeBuffer | None:
        camera, lab = self.camera, self.lab
        if camera.incomplete_next and camera.queue:
            camera.incomplete_next = False
            camera.queue.pop(0)
            return None  # harvesters discards an incomplete buffer and gives up at once
        if not camera.queue and lab.pulse_period_s > 0 and lab.next_pulse_s - lab.clock.now_s() <= timeout:
            lab.clock.advance_s(max(0.0, lab.next_pulse_s - lab.clock.now_s()))
            lab.pulse(lab.pulse_line)
            lab.next_pulse_s += lab.pulse_period_s
        if not camera.queue:
            lab.clock.advance_s(timeout)
            return None
        timestamp_ns, data = camera.queue.pop(0)
        lab.log.append(("delivered", camera.serial))
        return FakeBuffer(camera, timestamp_ns, data)


class FakeDeviceInfo:
    def __init__(self, camera: FakeCamera) -> None:
        self.serial_number, self.model, self.vendor = camera.serial, camera.model, "Allied Vision"

    @property
    def property_dict(self) -> dict[str, Any]:
        return {"serial_number": self.serial_number, "model": self.model, "vendor": self.vendor}


class FakeHarvester:
    def __init__(self, lab: FakeLab) -> None:
        self.lab = lab
        self.files: list[str] = []
        self.device_info_list: list[FakeDeviceInfo] = []
        self.acquirers: list[FakeImageAcquirer] = []
        self.updates = 0
        self.was_reset = False

    def add_file(self, file_path: str, check_existence: bool = False, check_validity: bool = False) -> None:
        if check_existence and not os.path.exists(file_path):
            raise FileNotFoundError(file_path)
        self.files.append(file_path)

    def update(self) -> None:
        for acquirer in self.acquirers:  # as the real one: update() makes existing acquirers obsolete
            acquirer.release()
        self.updates += 1
        self.device_info_list = [FakeDeviceInfo(c) for c in self.lab.cameras.values()] if self.files else []

    def create(self, search_key: int | dict[str, str] | None = None) -> FakeImageAcquirer:
        if isinstance(search_key, int):
            info = self.device_info_list[search_key]
        else:
            matches = [i for i in self.device_info_list
                       if all(getattr(i, k) == v for k, v in (search_key or {}).items())]
            if len(matches) != 1:
                raise ValueError("no device found: provide sufficient search key")
            info = matches[0]
        camera = self.lab.cameras[info.serial_number]
        if camera.opened:
            raise RuntimeError("GenTL: device access denied (opened by another owner)")
        camera.opened = True
        acquirer = FakeImageAcquirer(self.lab, camera)
        self.acquirers.append(acquirer)
        return acquirer

    def reset(self) -> None:
        for acquirer in self.acquirers:
            acquirer.release()
        self.acquirers.clear()
        self.device_info_list = []
        self.was_reset = True


class FakeLab:
    """The cameras on the wire, one clock, a pulse generator, and every Harvester made (`harvesters`)."""

    def __init__(self, *cameras: dict[str, Any], command_latency_s: float = 100e-6) -> None:
        self.clock = ManualClock(1000.0)
        self.command_latency_s = command_latency_s
        self.log: list[tuple[str, str]] = []
        self.cameras = {c["serial"]: FakeCamera(self, **c) for c in cameras}
        self.harvesters: list[FakeHarvester] = []
        self.pulse_line, self.pulse_period_s, self.next_pulse_s, self.pulses = "Line1", 0.0, 0.0, 0

    def harvester(self) -> FakeHarvester:
        """The factory handed to the driver in place of harvesters.core.Harvester."""
        made = FakeHarvester(self)
        self.harvesters.append(made)
        return made

    def start_pulses(self, line: str = "Line1", period_s: float = 1 / 15) -> None:
        self.pulse_line, self.pulse_period_s = line, period_s
        self.next_pulse_s = self.clock.now_s() + period_s

    def pulse(self, line: str) -> None:
        self.pulses += 1
        self.log.append(("pulse", line))
        for camera in self.cameras.values():
            if camera.wired_to(line):
                camera.trigger(self.pulses)

    def __getitem__(self, serial: str) -> FakeCamera:
        return self.cameras[serial]
