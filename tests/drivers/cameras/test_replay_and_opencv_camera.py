"""The replay camera on the real XIMEA pairs, and the OpenCV capture driver on a written file."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.cameras.opencv_camera import OpenCvCamera, OpenCvCameraConfig
from drivers.cameras.replay_camera import ReplayStereoPair, find_image_pairs
from drivers.errors import ConfigError, DeviceError, DeviceNotConnectedError, DeviceTimeoutError
from drivers.registry import config_from_table

XIMEA = Path("/work/shared/data/stereo_ximea_9x6")


@pytest.mark.skipif(not XIMEA.is_dir(), reason="shared data folder not present")
def test_replay_plays_the_ximea_pairs_in_order_with_shared_ids():
    pair = ReplayStereoPair(XIMEA, loop=False)
    assert len(pair) == 25
    assert pair.pairs[1][0].name == "left02.jpg" and pair.pairs[1][1].name == "right02.jpg"
    with pair.left as left, pair.right as right:
        assert left.resolution == (640, 512)
        a, b = left.read(), right.read()
        assert (a.frame_id, b.frame_id) == (1, 1) and a.timestamp_s == b.timestamp_s
        assert a.image.shape == (512, 640) and a.image.dtype == np.uint8
        # the first left image really is a checkerboard with 9×6 inner corners
        found, _ = cv2.findChessboardCornersSB(a.image, (9, 6))
        assert found
        for _ in range(24):
            a = left.read()
        assert a.frame_id == 25
        with pytest.raises(DeviceTimeoutError, match="ended"):
            left.read()


def test_replay_errors_name_the_folder(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        ReplayStereoPair(tmp_path / "missing")
    (tmp_path / "left01.png").write_bytes(b"not an image")
    with pytest.raises(ConfigError, match="no image pairs"):
        ReplayStereoPair(tmp_path)
    (tmp_path / "right01.png").write_bytes(b"not an image")
    pair = ReplayStereoPair(tmp_path)
    with pytest.raises(DeviceError, match="cannot decode"):
        pair.left.connect()
    assert not pair.left.is_connected


def test_replay_loops_and_reading_disconnected_raises(tmp_path):
    for i in (1, 2, 10):
        for side in ("left", "right"):
            cv2.imwrite(str(tmp_path / f"{side}{i}.png"), np.full((4, 6), i, np.uint8))
    assert [p[0].name for p in find_image_pairs(tmp_path)] == ["left1.png", "left2.png", "left10.png"]
    pair = config_from_table("camera", {"type": "replay", "folder": str(tmp_path)}, where="devices.cameras").build()
    with pytest.raises(DeviceNotConnectedError):
        pair.left.read()
    with pair.left as left:
        values = [int(left.read().image[0, 0]) for _ in range(4)]
    assert values == [1, 2, 10, 1]


def _write_video(path: Path, frames: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(frames):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()


def test_opencv_camera_reads_a_file_and_ends_with_a_timeout(tmp_path):
    video = tmp_path / "clip.avi"
    _write_video(video, 3)
    camera = config_from_table("camera", {"type": "opencv", "name": "left", "source": str(video)},
                               where="devices.camera_left").build()
    assert isinstance(camera, OpenCvCamera)
    with pytest.raises(DeviceNotConnectedError):
        camera.read()
    with camera:
        assert camera.resolution == (64, 48)
        frames = [camera.read() for _ in range(3)]
        assert [f.frame_id for f in frames] == [1, 2, 3]
        assert frames[0].image.shape == (48, 64)
        assert abs(int(frames[2].image.mean()) - 40) <= 3
        with pytest.raises(DeviceTimeoutError, match="no frame"):
            camera.read()
    assert not camera.is_connected


def test_opencv_camera_loops_a_file(tmp_path):
    video = tmp_path / "clip.avi"
    _write_video(video, 2)
    with OpenCvCamera("left", str(video), loop=True) as camera:
        ids = [camera.read().frame_id for _ in range(5)]
    assert ids == [1, 2, 3, 4, 5]


def test_opencv_camera_unopenable_source_is_a_clear_error(tmp_path):
    camera = OpenCvCamera("left", str(tmp_path / "nothing.avi"))
    with pytest.raises(DeviceError, match="cannot open capture source"):
        camera.connect()
    assert not camera.is_connected
    with pytest.raises(ConfigError, match="source"):
        OpenCvCameraConfig(name="left", source=" ")


def _small_folder(tmp_path, count=3):
    for i in range(1, count + 1):
        for side in ("left", "right"):
            cv2.imwrite(str(tmp_path / f"{side}{i}.png"), np.full((4, 6), 10 * i + (side == "right"), np.uint8))
    return tmp_path


def test_replay_as_a_stereo_pair_paces_and_stamps_by_the_clock(tmp_path):
    from drivers.clock import ManualClock

    clock = ManualClock(100.0)
    table = {"type": "replay", "folder": str(_small_folder(tmp_path)), "fps": 10.0, "cache": True}
    pair = config_from_table("camera", table, where="devices.cameras").build(clock=clock)
    with pytest.raises(DeviceNotConnectedError):
        pair.read_pair()
    pair.left.connect()
    pair.right.connect()
    frames = [pair.read_pair() for _ in range(4)]
    assert [(l.frame_id, r.frame_id) for l, r in frames] == [(1, 1), (2, 2), (3, 3), (4, 4)]
    np.testing.assert_allclose([l.timestamp_s for l, _ in frames], [100.0, 100.1, 100.2, 100.3])
    assert [int(l.image[0, 0]) for l, _ in frames] == [10, 20, 30, 10]      # looped
    assert [int(r.image[0, 0]) for _, r in frames] == [11, 21, 31, 11]
    assert frames[3][0].image is frames[0][0].image  # cached: decoded once
    clock.advance_s(5.0)  # a late read is not followed by a burst of catch-up pairs
    late, _ = pair.read_pair()
    following, _ = pair.read_pair()
    assert late.timestamp_s == pytest.approx(105.3) and following.timestamp_s == pytest.approx(105.4)


def test_the_lab_takes_a_replay_folder_as_its_stereo_pair(tmp_path):
    from drivers.clock import ManualClock
    from drivers.lab import _build_cameras

    clock = ManualClock()
    stereo = _build_cameras({"cameras": {"type": "replay", "folder": str(_small_folder(tmp_path))}}, None, clock)
    assert isinstance(stereo, ReplayStereoPair) and stereo.clock is clock
