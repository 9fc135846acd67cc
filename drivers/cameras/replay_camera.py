"""Replay a folder of recorded stereo image pairs (`left*.png|jpg…` with `right*` beside them).

The files are matched by the text after the prefix (`left07.jpg` ↔ `right07.jpg`), sorted
naturally (2 before 10). Frame N of the left and of the right replay camera is pair N, so the
ids match as a live stereo pair's do. `ReplayStereoPair` owns the folder index; its `left` and
`right` cameras each play their side. At the end: loop (default) or raise DeviceTimeoutError.

As the console's stereo pair (`[devices.cameras] type = "replay"`), `read_pair()` delivers both sides
of the next pair at `fps`, paced and stamped by the lab's clock, like a live pair; `cache = true`
decodes each image once (for a short loop: a benchmark of the product without its renderer).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from drivers.camera import Camera, Frame
from drivers.clock import HOST_CLOCK, Clock
from drivers.errors import ConfigError, DeviceError, DeviceTimeoutError
from drivers.registry import register_device

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def find_image_pairs(folder: str | Path, *, left_prefix: str = "left", right_prefix: str = "right"
                     ) -> list[tuple[Path, Path]]:
    """The (left, right) image paths of `folder`, paired by the name after the prefix, in natural order.

    Raises ConfigError naming the folder if it is missing, unreadable or holds no complete pair.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(f"replay folder {str(root)!r} does not exist or is not a folder")
    try:
        names = [p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    except OSError as error:
        raise ConfigError(f"replay folder {str(root)!r} cannot be read: {error}") from error
    lefts = {p.name[len(left_prefix):]: p for p in names if p.name.startswith(left_prefix)}
    rights = {p.name[len(right_prefix):]: p for p in names if p.name.startswith(right_prefix)}
    keys = sorted(set(lefts) & set(rights), key=_natural_key)
    if not keys:
        raise ConfigError(f"replay folder {str(root)!r} holds no image pairs named {left_prefix}*/{right_prefix}* "
                          f"with the same ending (found {len(lefts)} left and {len(rights)} right images)")
    return [(lefts[k], rights[k]) for k in keys]


def _natural_key(text: str) -> list[object]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


class ReplayStereoPair:
    """The shared index of one recorded folder: pair N is frame id N+1 for both cameras."""

    def __init__(self, folder: str | Path, *, loop: bool = True, period_s: float = 1.0 / 15.0,
                 greyscale: bool = True, left_prefix: str = "left", right_prefix: str = "right",
                 clock: Clock = HOST_CLOCK, cache: bool = False) -> None:
        self.folder = Path(folder)
        self.clock = clock
        self.cache = bool(cache)
        self._decoded: dict[tuple[int, int], Any] = {}
        self._pair_lock = threading.Lock()
        self._pairs_read = 0
        self._next_due_s: float | None = None
        self.pairs = find_image_pairs(folder, left_prefix=left_prefix, right_prefix=right_prefix)
        self.loop = loop
        self.period_s = float(period_s)
        self.greyscale = greyscale
        self.left = ReplayCamera("left", self, side=0)
        self.right = ReplayCamera("right", self, side=1)

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, camera: str, side: int, index: int) -> Frame:
        """Frame `index` (0-based, counting loops) of one side; DeviceTimeoutError past the end."""
        if index >= len(self.pairs) and not self.loop:
            raise DeviceTimeoutError(camera, f"replay of {str(self.folder)!r} has ended after {len(self.pairs)} "
                                             "pairs; set loop = true to play it again")
        return Frame(camera, index + 1, index * self.period_s, self._image(camera, side, index % len(self.pairs)))

    def _image(self, camera: str, side: int, position: int) -> Any:
        key = (side, position)
        image = self._decoded.get(key)
        if image is not None:
            return image
        path = self.pairs[position][side]
        flag = cv2.IMREAD_GRAYSCALE if self.greyscale else cv2.IMREAD_COLOR
        image = cv2.imread(str(path), flag)
        if image is None:
            raise DeviceError(camera, f"cannot decode image {str(path)!r}: the file is damaged or not an image")
        if self.cache:
            image.setflags(write=False)  # shared by every frame that replays it
            self._decoded[key] = image
        return image

    def read_pair(self) -> tuple[Frame, Frame]:
        """Both sides of the next pair, `period_s` of clock time after the last (never a burst after a
        late read), stamped with the clock's time: the folder played as a live stereo pair."""
        for camera in (self.left, self.right):
            if not camera.is_connected:
                camera.read()  # raises DeviceNotConnectedError naming it
        with self._pair_lock:
            now = self.clock.now_s()
            if self._next_due_s is not None and self._next_due_s > now:
                self.clock.sleep_s(self._next_due_s - now)
                now = self.clock.now_s()
            self._next_due_s = (now if self._next_due_s is None else max(now, self._next_due_s)) + self.period_s
            index = self._pairs_read
            self._pairs_read += 1
        left = self.load(self.left.name, 0, index)
        right = self.load(self.right.name, 1, index)
        return (Frame(left.camera, index + 1, now, left.image), Frame(right.camera, index + 1, now, right.image))


class ReplayCamera(Camera):
    """One side of a `ReplayStereoPair`. Each read returns the next pair's image of this side."""

    def __init__(self, name: str, pair: ReplayStereoPair, *, side: int) -> None:
        super().__init__(name)
        self.pair = pair
        self.side = side
        self._next = 0
        self._resolution = (0, 0)

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    def _connect(self) -> None:
        # Fail at connect, not at the first read, if the first image cannot be decoded.
        first = self.pair.load(self.name, self.side, 0)
        self._resolution = first.resolution
        self._next = 0

    def _disconnect(self) -> None:
        pass

    def _read(self) -> Frame:
        frame = self.pair.load(self.name, self.side, self._next)
        self._next += 1
        self._resolution = frame.resolution
        return frame

    def seek(self, frame_id: int) -> None:
        """Make the next read return frame `frame_id` (1-based)."""
        if frame_id < 1:
            raise ValueError(f"frame_id: must be ≥ 1, got {frame_id}")
        self._next = frame_id - 1


@register_device("camera", "replay")
@dataclass(frozen=True)
class ReplayCameraConfig:
    """`[devices.cameras] type = "replay"  folder = "..."`: builds a ReplayStereoPair (.left, .right)."""

    folder: str
    loop: bool = True
    fps: float = 15.0
    greyscale: bool = True
    left_prefix: str = "left"
    right_prefix: str = "right"
    cache: bool = False   # decode each image once (a short loop replayed for a long time)

    def __post_init__(self) -> None:
        if not self.fps > 0:
            raise ConfigError(f"fps: must be > 0, got {self.fps}")

    def build(self, clock: Clock = HOST_CLOCK) -> ReplayStereoPair:
        return ReplayStereoPair(self.folder, loop=self.loop, period_s=1.0 / self.fps, greyscale=self.greyscale,
                                left_prefix=self.left_prefix, right_prefix=self.right_prefix, clock=clock,
                                cache=self.cache)
