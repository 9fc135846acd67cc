"""A real camera through OpenCV capture: a device index ("0"), a video/image-sequence file, or a URL.

The thesis's Prosilica EC1350 FireWire cameras (§3.2.1) are reached today through whatever
backend OpenCV was built with (V4L2, GStreamer, FFMPEG for RTSP/HTTP streams, or a vendor's
GenICam bridge). Frames are counted here; a stereo pair driven by one loop that reads left then
right gets matching ids, as the thesis's 'Grab and Snap' VI did.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drivers.clock import HOST_CLOCK
from drivers.camera import Camera, Frame
from drivers.errors import ConfigError, DeviceError, DeviceTimeoutError
from drivers.registry import register_device


class OpenCvCamera(Camera):
    """cv2.VideoCapture on `source`. `width_px`/`height_px` (0 = the device's default) are asked of
    the device at connect; the resolution reported is what it actually delivers."""

    def __init__(self, name: str, source: str | int, *, width_px: int = 0, height_px: int = 0,
                 greyscale: bool = True, loop: bool = False) -> None:
        super().__init__(name)
        self.source = source
        self._wanted = (int(width_px), int(height_px))
        self.greyscale = greyscale
        self.loop = loop
        self._capture: cv2.VideoCapture | None = None
        self._resolution = (0, 0)
        self._frame_id = 0
        self._origin = HOST_CLOCK.now_s()  # a camera on the host stamps frames in host time

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    def _connect(self) -> None:
        capture = cv2.VideoCapture(_as_capture_source(self.source))
        if not capture.isOpened():
            capture.release()
            raise DeviceError(self.name, f"cannot open capture source {self.source!r}: check the camera is "
                                         "plugged in and not used by another program, or that the file/URL exists")
        width, height = self._wanted
        if width > 0 and height > 0:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._capture = capture
        self._resolution = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self._frame_id = 0

    def _disconnect(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def _read(self) -> Frame:
        assert self._capture is not None
        ok, image = self._capture.read()
        if not ok and self.loop:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self._capture.read()
        if not ok or image is None:
            raise DeviceTimeoutError(self.name, f"no frame from {self.source!r} (end of the file, or the camera "
                                                "stopped delivering): check the cable and the trigger")
        if self.greyscale and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        image = np.ascontiguousarray(image, dtype=np.uint8)
        self._resolution = (image.shape[1], image.shape[0])
        self._frame_id += 1
        return Frame(self.name, self._frame_id, HOST_CLOCK.now_s() - self._origin, image)


def _as_capture_source(source: str | int) -> str | int:
    """An all-digit string is a device index (cv2 wants an int for that), anything else a path/URL."""
    if isinstance(source, int):
        return source
    return int(source) if source.strip().isdigit() else source


@register_device("camera", "opencv")
@dataclass(frozen=True)
class OpenCvCameraConfig:
    """`[devices.camera_left] type = "opencv"  source = "0"` (index, file or URL)."""

    name: str
    source: str
    width_px: int = 0
    height_px: int = 0
    greyscale: bool = True
    loop: bool = False

    def __post_init__(self) -> None:
        if not self.source.strip():
            raise ConfigError("source: empty; give a device index such as \"0\", a file path or a URL")
        if self.width_px < 0 or self.height_px < 0:
            raise ConfigError(f"width_px/height_px: must be ≥ 0, got {self.width_px}×{self.height_px}")

    def build(self) -> OpenCvCamera:
        return OpenCvCamera(self.name, self.source, width_px=self.width_px, height_px=self.height_px,
                            greyscale=self.greyscale, loop=self.loop)
