"""A stereo pair of GenICam cameras on one trigger, through harvesters (a GenTL consumer).

The VideoCapture of the opencv-python wheels cannot drive machine-vision cameras such as Allied
Vision's (OpenCV's PvAPI/Aravis backends exist only in custom builds). The thesis's Prosilica
EC1350s (§3.2.1) are IEEE 1394 cameras, their successors (Prosilica GC/GT) GigE Vision ones; a
GenICam camera is reached through its maker's GenTL producer, a `.cti` library (Vimba X's
`VimbaGigETL.cti` for Allied Vision GigE; FireWire models need classic Vimba's 1394 TL), which
harvesters loads: `pip install 'mothership[genicam]'`, then `[devices.cameras] type = "genicam"`
with `cti_file` and the two serial numbers (config/hardware.example.toml has an example).

Triggered together. A pair whose cameras expose at different instants turns the udder's sway into
depth error, so each camera runs in TriggerMode On and one capture is one trigger for both:

- `trigger_source = "Software"`: TriggerSoftware is executed on the left and right cameras back to
  back, then one frame is fetched from each. A capture whose two commands took the host longer
  than `max_pair_skew_us` to issue (it was held up between them) is refused.
- `trigger_source = "Line1"` (any `LineN`): one external pulse wired to both cameras' trigger inputs
  exposes them together; the driver only fetches. If one camera missed a pulse the two frames are
  of different pulses: the older frame is dropped and the next one of that camera fetched (up to
  REALIGN_FRAMES times) until their timestamps agree.

Timestamps. Each frame carries its camera's own timestamp (`device_timestamp_ns`) and the pair's
skew, right minus left in µs (`pair_skew_us`, also `pair.last_skew_us`); a pair further apart than
`max_pair_skew_us` raises PairSkewError. Two cameras' clocks agree only if made to: `clock_sync =
"reset"` (default) resets both clocks back to back (GevTimestampControlReset / TimestampReset)
before the first capture and every `resync_s`, bounding their drift; with a software trigger the
reset and the trigger travel the same way, so their timestamps then show the trigger's jitter,
not its latency (the host-side bound covers that). `"ptp"`: the cameras' clocks already run on IEEE
1588 (set up in the cameras); `"none"`: not comparable (no skew check, e.g. cameras without a reset).
`Frame.timestamp_s` is the project clock's time: the middle of issuing a software trigger, or when
a hardware-triggered pair was in hand (later than the exposure by its readout and transfer).

Fitting the camera interface. `GenicamStereoPair` owns the Harvester and both image acquirers;
its `left` and `right` are `GenicamCamera` devices (drivers/camera.py) that reference it, as the
sim and replay pairs' cameras do, so `lab.stereo.read_pair()` and the server's camera hub use it
unchanged. Connecting a camera opens its acquirer (the first opens the producer; the last
disconnect stops, destroys and resets everything). A camera's `read()` returns its half of the
newest pair, triggering a new pair when it has already delivered that one, so a loop reading
left then right gets one trigger and matching ids. Capturing needs both cameras connected. The
pair is one `[devices.cameras]` table (shared trigger, exposure, gain), not two per-camera ones.

The real library is imported only when a pair is built; tests inject a test double of its API
(`harvester_factory`), since no camera is attached to the machines this is developed on.
"""

from __future__ import annotations

import math
import os
import re
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.camera import Camera, Frame
from drivers.cameras import genicam_features as features
from drivers.clock import HOST_CLOCK, Clock
from drivers.errors import ConfigError, DeviceError, DeviceNotConnectedError, DeviceTimeoutError
from drivers.registry import register_device

SIDES = ("left", "right")
INSTALL_HINT = "pip install 'mothership[genicam]' (in a checkout: pip install -e '.[genicam]')"
CLOCK_SYNCS = ("reset", "ptp", "none")
TRIGGER_ACTIVATIONS = ("RisingEdge", "FallingEdge", "AnyEdge", "LevelHigh", "LevelLow")
REALIGN_FRAMES = 4         # hardware trigger: frames one camera may skip to re-pair a missed pulse
FLUSH_TIMEOUT_S = 0.001    # "is anything already delivered?" while flushing stale frames
FLUSH_MAX_FRAMES = 64
EARLY_GIVE_UP = 0.5        # try_fetch returning None this early: an incomplete frame, not a late one


class PairSkewError(DeviceError):
    """The two frames of a pair were not exposed together (more than max_pair_skew_us apart)."""


@dataclass(frozen=True, eq=False)
class GenicamFrame(Frame):
    """A Frame with its camera's own timestamp (ns) and the pair's skew (right − left, µs; None if
    the cameras' clocks are not comparable)."""

    device_timestamp_ns: int = 0
    pair_skew_us: float | None = None


def load_harvester() -> Callable[[], Any]:
    """harvesters' Harvester class, or a ConfigError saying how to install it."""
    try:
        from harvesters.core import Harvester
    except (ImportError, OSError) as error:
        raise ConfigError(f'[devices.cameras] type = "genicam" needs the harvesters package, which cannot be '
                          f"imported ({error}): {INSTALL_HINT}, and install your cameras' GenTL producer "
                          "(its .cti file goes in cti_file)") from error
    return Harvester


def _device_info(info: Any, key: str) -> Any:
    try:
        value = getattr(info, key)
    except Exception:  # noqa: BLE001 - a producer may not fill every field
        value = None
    if value is None:
        value = getattr(info, "property_dict", {}).get(key)
    return value


class GenicamStereoPair:
    """The left and right GenICam cameras of one trigger (see the module docstring)."""

    def __init__(self, config: GenicamCameraConfig, *, harvester_factory: Callable[[], Any] | None = None,
                 clock: Clock | None = None, environ: Mapping[str, str] = os.environ) -> None:
        self.config = config
        self._factory = harvester_factory or load_harvester()
        self.cti_files = features.resolve_cti_files(config.cti_file, environ)
        self.clock = clock or HOST_CLOCK
        self.serials = {"left": config.left_serial.strip(), "right": config.right_serial.strip()}
        self.left = GenicamCamera(config.left_name, self, "left")
        self.right = GenicamCamera(config.right_name, self, "right")
        self.settings: dict[str, dict[str, Any]] = {}  # per side: the feature names used, the values read back
        self.last_skew_us: float | None = None
        self.last_trigger_span_us: float | None = None
        self._lock = threading.RLock()
        self._harvester: Any = None
        self._acquirers: dict[str, Any] = {}
        self._synced_at_s: float | None = None
        self._frame_id = 0
        self._latest: dict[str, GenicamFrame] = {}
        self._delivered = {side: 0 for side in SIDES}

    def camera(self, side: str) -> GenicamCamera:
        return self.left if side == "left" else self.right

    # -- connect / disconnect (one side at a time; called by GenicamCamera) ----------------------

    def _open_side(self, side: str) -> None:
        with self._lock:
            camera = self.camera(side)
            if self._harvester is None:
                self._harvester = self._open_harvester(camera.name)
            acquirer = None
            try:
                acquirer = self._create_acquirer(camera.name, side)
                self.settings[side] = self._configure(camera, acquirer.remote_device.node_map)
                try:
                    acquirer.start()
                except Exception as error:
                    raise DeviceError(camera.name, f"cannot start acquisition: {error}") from error
            except BaseException:
                if acquirer is not None:
                    _quietly(acquirer.destroy)
                if not self._acquirers:
                    self._reset_harvester()
                raise
            self._acquirers[side] = acquirer
            self._synced_at_s = None  # reset both clocks together before the next capture

    def _close_side(self, side: str) -> None:
        with self._lock:
            camera = self.camera(side)
            problems = []
            acquirer = self._acquirers.pop(side, None)
            if acquirer is not None:
                for step in (acquirer.stop, acquirer.destroy):  # destroy even if stop failed
                    try:
                        step()
                    except Exception as error:  # noqa: BLE001 - closing must finish
                        problems.append(f"{step.__name__}(): {error}")
            self._latest.clear()
            if not self._acquirers:
                try:
                    self._reset_harvester()
                except Exception as error:  # noqa: BLE001
                    problems.append(f"reset(): {error}")
            if problems:
                raise DeviceError(camera.name, "closing did not go cleanly: " + "; ".join(problems))

    def _open_harvester(self, camera: str) -> Any:
        harvester = None
        try:
            harvester = self._factory()
            for path in self.cti_files:
                harvester.add_file(path, check_existence=True, check_validity=True)
            harvester.update()
        except Exception as error:
            if harvester is not None:
                _quietly(harvester.reset)
            raise DeviceError(camera, f"the GenTL producer {self.cti_files} (cti_file) cannot be loaded: {error}; "
                                      "check it is the producer for this OS and a 64-bit one for 64-bit Python"
                              ) from error
        return harvester

    def _reset_harvester(self) -> None:
        harvester, self._harvester = self._harvester, None
        if harvester is not None:
            harvester.reset()

    def _create_acquirer(self, camera: str, side: str) -> Any:
        serial = self.serials[side]
        infos = list(self._harvester.device_info_list)
        serials = [str(_device_info(info, "serial_number")) for info in infos]
        if serial not in serials:
            seen = ", ".join(f"{s} ({_device_info(info, 'model') or 'unknown model'})"
                             for s, info in zip(serials, infos)) or "no camera at all"
            raise DeviceError(camera, f"no camera with serial {serial!r} ({side}_serial); the GenTL producer sees "
                                      f"{seen}. Check the camera's power and cable, and on GigE that it is in the "
                                      "network card's subnet")
        try:  # by index: a camera seen through two producers is listed twice
            return self._harvester.create(serials.index(serial))
        except Exception as error:
            raise DeviceError(camera, f"cannot open the camera with serial {serial!r}: {error}; is another "
                                      "program (a camera viewer) holding it?") from error

    def _configure(self, camera: GenicamCamera, node_map: Any) -> dict[str, Any]:
        c, name = self.config, camera.name
        features.write_optional(name, node_map, "AcquisitionMode", "Continuous", "trigger_source")
        features.write_optional(name, node_map, "TriggerSelector", "FrameStart", "trigger_source")
        if features.find_node(node_map, "TriggerMode") is None:
            raise DeviceError(name, "has no TriggerMode: it cannot be triggered, and the pair must expose together")
        features.write_one_of(name, node_map, ("TriggerMode",), "On", "trigger_source")
        features.write_one_of(name, node_map, ("TriggerSource",), c.trigger_source, "trigger_source")
        if c.software_trigger and features.find_node(node_map, "TriggerSoftware") is None:
            raise DeviceError(name, "has no TriggerSoftware command; wire a hardware trigger to both cameras and "
                                    "set trigger_source to its line, e.g. \"Line1\"")
        if not c.software_trigger:
            features.write_optional(name, node_map, "TriggerActivation", c.trigger_activation, "trigger_activation")
        features.write_optional(name, node_map, "ExposureAuto", "Off", "exposure_us")
        exposure_feature, exposure = features.write_one_of(name, node_map, features.EXPOSURE_FEATURES,
                                                           float(c.exposure_us), "exposure_us")
        features.write_optional(name, node_map, "GainAuto", "Off", "gain_db")
        gain_feature, gain = features.set_gain(name, node_map, c.gain_db)
        features.write_one_of(name, node_map, ("PixelFormat",), c.pixel_format, "pixel_format")
        if c.clock_sync == "reset" and features.first_node(node_map, features.CLOCK_RESET_FEATURES) is None:
            raise DeviceError(name, f"has none of {list(features.CLOCK_RESET_FEATURES)} for clock_sync = 'reset'; "
                                    "use 'ptp' if its clock runs on IEEE 1588, or 'none' (no skew check)")
        width, height = (features.find_node(node_map, key) for key in ("Width", "Height"))
        if width is not None and height is not None:
            camera._resolution = (int(width.value), int(height.value))
        return {"exposure_feature": exposure_feature, "exposure_us": exposure,
                "gain_feature": gain_feature, "gain": gain}

    # -- capture -----------------------------------------------------------------------------------

    def read_pair(self) -> tuple[GenicamFrame, GenicamFrame]:
        """Trigger both cameras once and return (left, right) with one frame id."""
        with self._lock:
            left, right = self._capture()
            self._latest = {"left": left, "right": right}
            self._delivered = {side: self._frame_id for side in SIDES}
            return left, right

    def read_side(self, side: str) -> GenicamFrame:
        """This side's half of the newest pair; a new pair if this side already has that one."""
        with self._lock:
            if side not in self._latest or self._delivered[side] >= self._frame_id:
                left, right = self._capture()
                self._latest = {"left": left, "right": right}
            self._delivered[side] = self._frame_id
            return self._latest[side]

    def _capture(self) -> tuple[GenicamFrame, GenicamFrame]:
        for side in SIDES:
            if side not in self._acquirers:
                raise DeviceNotConnectedError(self.camera(side).name, "not connected: the pair is triggered "
                                              "together, so both cameras must be connected to capture either")
        c = self.config
        if c.clock_sync == "reset" and (self._synced_at_s is None
                                        or self.clock.now_s() - self._synced_at_s >= c.resync_s):
            for side in SIDES:  # back to back, as the trigger
                features.execute(self.camera(side).name, self._node_map(side), features.CLOCK_RESET_FEATURES,
                                 "reset its clock (clock_sync = 'reset')")
            self._synced_at_s = self.clock.now_s()
        for side in SIDES:
            self._flush(side)  # a late frame of an earlier capture must not pair with this one
        span_us = None
        if c.software_trigger:
            started = self.clock.now_s()
            for side in SIDES:
                features.execute(self.camera(side).name, self._node_map(side), ("TriggerSoftware",),
                                 "trigger a frame")
            ended = self.clock.now_s()
            span_us, timestamp_s = (ended - started) * 1e6, (started + ended) / 2
            shots = {side: self._fetch(side) for side in SIDES}
        else:
            shots = {side: self._fetch(side) for side in SIDES}
            shots = self._realign(shots)
            timestamp_s = self.clock.now_s()
        skew_us = self._skew_us(shots)
        self.last_skew_us, self.last_trigger_span_us = skew_us, span_us
        pair_name = f"{self.left.name}/{self.right.name}"
        if span_us is not None and span_us > c.max_pair_skew_us:
            raise PairSkewError(pair_name, f"issuing the software trigger to both cameras took {span_us:.0f} µs, "
                                           f"more than max_pair_skew_us = {c.max_pair_skew_us:g}: the host was held "
                                           "up between them; pair dropped")
        if skew_us is not None and abs(skew_us) > c.max_pair_skew_us:
            raise PairSkewError(pair_name, f"frames {skew_us:+.0f} µs apart (right − left, camera timestamps), more "
                                           f"than max_pair_skew_us = {c.max_pair_skew_us:g}; pair dropped. Check "
                                           "the trigger wiring, or the clock_sync setting if it persists")
        self._frame_id += 1
        left, right = (GenicamFrame(self.camera(side).name, self._frame_id, timestamp_s, shots[side][0],
                                    device_timestamp_ns=shots[side][1], pair_skew_us=skew_us) for side in SIDES)
        return left, right

    def _node_map(self, side: str) -> Any:
        return self._acquirers[side].remote_device.node_map

    def _skew_us(self, shots: dict[str, tuple[np.ndarray, int]]) -> float | None:
        if self.config.clock_sync == "none":
            return None
        return (shots["right"][1] - shots["left"][1]) / 1000.0

    def _realign(self, shots: dict[str, tuple[np.ndarray, int]]) -> dict[str, tuple[np.ndarray, int]]:
        """Hardware trigger: drop the older frame until both are of one pulse (or give up)."""
        for _ in range(REALIGN_FRAMES):
            skew_us = self._skew_us(shots)
            if skew_us is None or abs(skew_us) <= self.config.max_pair_skew_us:
                break
            older = "left" if skew_us > 0 else "right"
            shots[older] = self._fetch(older)
        return shots

    def _flush(self, side: str) -> None:
        acquirer = self._acquirers[side]
        for _ in range(FLUSH_MAX_FRAMES):
            buffer = acquirer.try_fetch(timeout=FLUSH_TIMEOUT_S)
            if buffer is None:
                return
            with buffer:  # leaving it queues the buffer back to the producer
                pass

    def _fetch(self, side: str) -> tuple[np.ndarray, int]:
        camera, timeout_s = self.camera(side), self.config.timeout_s
        started = self.clock.now_s()
        try:
            buffer = self._acquirers[side].try_fetch(timeout=timeout_s)
        except Exception as error:
            raise DeviceError(camera.name, f"fetching a frame failed: {error}; the camera may have been unplugged "
                                           "or reset: reconnect it") from error
        if buffer is None:
            if self.clock.now_s() - started < EARLY_GIVE_UP * timeout_s:
                raise DeviceError(camera.name, "delivered an incomplete frame (lost packets): on GigE enable jumbo "
                                               "frames on the network card or lower GevSCPSPacketSize")
            waited_for = ("the software trigger" if self.config.software_trigger
                          else f"a pulse on {self.config.trigger_source}")
            raise DeviceTimeoutError(camera.name, f"no frame within timeout_s = {timeout_s:g} s of waiting for "
                                                  f"{waited_for}: check the cable and the trigger wiring")
        with buffer:  # copy out before the buffer goes back to the producer
            if not buffer.payload.components:
                raise DeviceError(camera.name, "delivered a buffer without an image")
            image = features.component_image(camera.name, buffer.payload.components[0],
                                             greyscale=self.config.greyscale)
            timestamp_ns = features.buffer_timestamp_ns(buffer)
        camera._resolution = (int(image.shape[1]), int(image.shape[0]))
        return image, timestamp_ns


class GenicamCamera(Camera):
    """One side of a GenicamStereoPair (see the module docstring)."""

    def __init__(self, name: str, pair: GenicamStereoPair, side: str) -> None:
        super().__init__(name)
        self.pair = pair
        self.side = side
        self._resolution = (0, 0)

    @property
    def serial(self) -> str:
        return self.pair.serials[self.side]

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    def _connect(self) -> None:
        self.pair._open_side(self.side)

    def _disconnect(self) -> None:
        self.pair._close_side(self.side)

    def _read(self) -> Frame:
        return self.pair.read_side(self.side)


def _quietly(step: Callable[[], Any]) -> None:
    try:
        step()
    except Exception:  # noqa: BLE001 - already failing: the first error is the one to report
        pass


@register_device("camera", "genicam")
@dataclass(frozen=True)
class GenicamCameraConfig:
    """`[devices.cameras] type = "genicam"`: a GenicamStereoPair (.left, .right, read_pair()).

    Both cameras share the trigger, exposure (µs), gain (dB) and pixel format; `cti_file` empty means
    every producer in $GENICAM_GENTL64_PATH. `timeout_s` is the wait for a frame after its trigger.
    """

    left_serial: str
    right_serial: str
    cti_file: str = ""
    trigger_source: str = "Software"
    trigger_activation: str = "RisingEdge"
    exposure_us: float = 10000.0
    gain_db: float = 0.0
    pixel_format: str = "Mono8"
    greyscale: bool = True
    timeout_s: float = 1.0
    max_pair_skew_us: float = 2000.0
    clock_sync: str = "reset"
    resync_s: float = 10.0
    left_name: str = "left"
    right_name: str = "right"

    def __post_init__(self) -> None:
        for key in ("left_serial", "right_serial"):
            if not getattr(self, key).strip():
                raise ConfigError(f"{key}: empty; give the camera's serial number (connecting lists those found)")
        if self.left_serial.strip() == self.right_serial.strip():
            raise ConfigError(f"left_serial/right_serial: both are {self.left_serial!r}; a pair is two cameras")
        if not re.fullmatch(r"Software|Line\d+", self.trigger_source):
            raise ConfigError(f"trigger_source = {self.trigger_source!r}: give \"Software\" (the driver triggers "
                              "both) or the hardware line both cameras are wired to, e.g. \"Line1\"")
        if self.trigger_activation not in TRIGGER_ACTIVATIONS:
            raise ConfigError(f"trigger_activation = {self.trigger_activation!r}: one of {list(TRIGGER_ACTIVATIONS)}")
        if not (math.isfinite(self.exposure_us) and self.exposure_us > 0):
            raise ConfigError(f"exposure_us: must be > 0 µs, got {self.exposure_us}")
        if not math.isfinite(self.gain_db):
            raise ConfigError(f"gain_db: must be a finite number of dB, got {self.gain_db}")
        if self.pixel_format not in features.PIXEL_FORMATS:
            raise ConfigError(f"pixel_format = {self.pixel_format!r}: one of {list(features.PIXEL_FORMATS)}")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > self.exposure_us * 1e-6):
            raise ConfigError(f"timeout_s: must be longer than the exposure ({self.exposure_us * 1e-6:g} s), "
                              f"got {self.timeout_s}")
        if not (math.isfinite(self.max_pair_skew_us) and self.max_pair_skew_us > 0):
            raise ConfigError(f"max_pair_skew_us: must be > 0, got {self.max_pair_skew_us}")
        if self.clock_sync not in CLOCK_SYNCS:
            raise ConfigError(f"clock_sync = {self.clock_sync!r}: one of {list(CLOCK_SYNCS)}")
        if not (math.isfinite(self.resync_s) and self.resync_s > 0):
            raise ConfigError(f"resync_s: must be > 0 s, got {self.resync_s}")
        if not self.left_name.strip() or self.left_name == self.right_name:
            raise ConfigError(f"left_name/right_name: must be two different names, got {self.left_name!r} "
                              f"and {self.right_name!r}")

    @property
    def software_trigger(self) -> bool:
        return self.trigger_source == "Software"

    def build(self, *, harvester_factory: Callable[[], Any] | None = None, clock: Clock | None = None,
              environ: Mapping[str, str] = os.environ) -> GenicamStereoPair:
        return GenicamStereoPair(self, harvester_factory=harvester_factory, clock=clock, environ=environ)
