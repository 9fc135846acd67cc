"""GenICam feature access and buffer decoding for `genicam_camera.py`, through harvesters' objects.

A camera's features are nodes of its node map (`ia.remote_device.node_map.<Feature>`): a value
node has `.value`, a command node `.execute()`, and a feature the camera lacks raises
AttributeError (harvesters' genicam binding). Camera generations name some features differently,
so each setting lists the names it may have, newest first (SFNC, then the older Allied Vision
Prosilica GigE names):

| setting | names tried |
|---|---|
| exposure (µs) | `ExposureTime`, `ExposureTimeAbs` |
| gain | `Gain` (dB, float), `GainRaw` (an integer; whole dB on Prosilica GigE models) |
| clock reset | `GevTimestampControlReset`, `TimestampReset` |

Every failure is a DeviceError naming the camera, the feature, the value and the config key.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import ConfigError, DeviceError

EXPOSURE_FEATURES = ("ExposureTime", "ExposureTimeAbs")
GAIN_FEATURES = ("Gain", "GainRaw")
CLOCK_RESET_FEATURES = ("GevTimestampControlReset", "TimestampReset")
GENTL_PATH_VARIABLE = "GENICAM_GENTL64_PATH"  # where GenTL producers' installers put their .cti

MONO_BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}
BAYER_TO_BGR = {  # GenICam names the first two pixels of the first row; so do these OpenCV codes
    "BayerRG8": cv2.COLOR_BayerRGGB2BGR, "BayerGR8": cv2.COLOR_BayerGRBG2BGR,
    "BayerGB8": cv2.COLOR_BayerGBRG2BGR, "BayerBG8": cv2.COLOR_BayerBGGR2BGR,
}
COLOUR_FORMATS = ("RGB8", "BGR8")
PIXEL_FORMATS = (*MONO_BITS, *BAYER_TO_BGR, *COLOUR_FORMATS)


def find_node(node_map: Any, name: str) -> Any | None:
    """The feature `name`, or None when the camera does not have it."""
    try:
        return getattr(node_map, name)
    except AttributeError:
        return None
    except Exception as error:  # genicam's LogicalErrorException("Node not existing") on some versions
        if "not exist" in str(error).lower():
            return None
        raise


def first_node(node_map: Any, names: Sequence[str]) -> tuple[str, Any] | None:
    """(name, node) of the first of `names` the camera has, or None."""
    for name in names:
        node = find_node(node_map, name)
        if node is not None:
            return name, node
    return None


def write(camera: str, node: Any, name: str, value: Any, key: str) -> Any:
    """Set `node` to `value`, return what the camera then reports (cameras round to their steps)."""
    try:
        node.value = value
        return node.value
    except Exception as error:  # the binding's OutOfRange/AccessException: say which setting
        raise DeviceError(camera, f"cannot set {name} = {value!r} (from {key}): {error}; check the value is in "
                                  "the camera's range and that no other program holds the camera") from error


def write_optional(camera: str, node_map: Any, name: str, value: Any, key: str) -> bool:
    """Set `name` if the camera has it (True), else leave it (False)."""
    node = find_node(node_map, name)
    if node is None:
        return False
    write(camera, node, name, value, key)
    return True


def write_one_of(camera: str, node_map: Any, names: Sequence[str], value: Any, key: str) -> tuple[str, Any]:
    """Set the first of `names` the camera has; a DeviceError naming all of them if it has none."""
    found = first_node(node_map, names)
    if found is None:
        raise DeviceError(camera, f"has none of the features {list(names)} that {key} sets; is this a GenICam "
                                  "camera of a kind this driver knows?")
    name, node = found
    return name, write(camera, node, name, value, key)


def execute(camera: str, node_map: Any, names: Sequence[str], purpose: str) -> str:
    """Run the first command of `names` the camera has; a DeviceError if none or if it fails."""
    found = first_node(node_map, names)
    if found is None:
        raise DeviceError(camera, f"has none of the commands {list(names)} needed to {purpose}")
    name, node = found
    try:
        node.execute()
    except Exception as error:
        raise DeviceError(camera, f"{name} failed ({purpose}): {error}") from error
    return name


def set_gain(camera: str, node_map: Any, gain_db: float) -> tuple[str, Any]:
    """Gain in dB where the camera has `Gain`; `GainRaw` (whole dB on Prosilica GigE) otherwise."""
    found = first_node(node_map, GAIN_FEATURES)
    if found is None:
        raise DeviceError(camera, f"has none of the features {list(GAIN_FEATURES)} that gain_db sets")
    name, node = found
    if name == "GainRaw":
        if gain_db != round(gain_db):
            raise DeviceError(camera, f"has only GainRaw, in whole steps (dB on Prosilica GigE models): "
                                      f"gain_db = {gain_db} must be a whole number")
        return name, write(camera, node, name, int(round(gain_db)), "gain_db")
    return name, write(camera, node, name, float(gain_db), "gain_db")


def buffer_timestamp_ns(buffer: Any) -> int:
    """The device's timestamp of a fetched buffer, in ns of the camera's clock."""
    try:
        return int(buffer.timestamp_ns)
    except Exception:  # a producer without ns timestamps: its ticks and their frequency
        ticks, frequency = int(buffer.timestamp), int(buffer.timestamp_frequency or 1_000_000_000)
        return int(round(ticks * 1e9 / frequency))


def component_image(camera: str, component: Any, *, greyscale: bool) -> NDArray[np.uint8]:
    """A copy of the 2-D image of a harvesters component as uint8 greyscale (H, W) or BGR (H, W, 3).

    A copy: the buffer's memory is the producer's and is refilled once the buffer is queued back.
    """
    fmt = str(component.data_format)
    width, height = int(component.width), int(component.height)
    data = np.asarray(component.data)
    channels = 3 if fmt in COLOUR_FORMATS else 1
    if fmt not in PIXEL_FORMATS:
        raise DeviceError(camera, f"delivers pixel format {fmt!r}, which this driver does not decode; set "
                                  f"pixel_format to one of {list(PIXEL_FORMATS)}")
    if width <= 0 or height <= 0 or data.size < width * height * channels:
        raise DeviceError(camera, f"delivered a short {fmt} buffer ({data.size} values for {width}×{height}): "
                                  "packets were lost; check the link (jumbo frames / packet size on GigE)")
    flat = data.reshape(-1)[: width * height * channels]
    if fmt in MONO_BITS:
        image = flat.reshape(height, width)
        shift = MONO_BITS[fmt] - 8
        image = (image >> shift).astype(np.uint8) if shift else image.astype(np.uint8, copy=True)
    elif fmt in BAYER_TO_BGR:
        image = cv2.cvtColor(flat.astype(np.uint8).reshape(height, width), BAYER_TO_BGR[fmt])
    else:
        image = flat.astype(np.uint8).reshape(height, width, 3)
        image = image[:, :, ::-1] if fmt == "RGB8" else image.copy()
    if greyscale and image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(image, dtype=np.uint8)


def resolve_cti_files(cti_file: str, environ: Mapping[str, str] = os.environ) -> list[str]:
    """The GenTL producer files to load: `cti_file`, or when empty every .cti on GENICAM_GENTL64_PATH."""
    if cti_file.strip():
        path = Path(cti_file).expanduser()
        if not path.is_file():
            raise ConfigError(f"cti_file = {cti_file!r}: no such file; give the path of your cameras' GenTL "
                              "producer, e.g. Allied Vision Vimba X's VimbaGigETL.cti")
        return [str(path)]
    folders = [folder for folder in environ.get(GENTL_PATH_VARIABLE, "").split(os.pathsep) if folder.strip()]
    found = sorted({str(p) for folder in folders for p in Path(folder).glob("*.cti") if p.is_file()})
    if not found:
        raise ConfigError(f"cti_file is empty and no .cti file is in ${GENTL_PATH_VARIABLE} "
                          f"({environ.get(GENTL_PATH_VARIABLE, 'not set')!r}); set cti_file to your cameras' "
                          "GenTL producer, e.g. Vimba X's VimbaGigETL.cti")
    return found
