"""The GenICam stereo driver (drivers/cameras/genicam_camera.py) against a TEST DOUBLE of harvesters.

No camera is attached where these tests run and harvesters is not installed, so the driver is
handed `harvesters_double.FakeLab.harvester` in place of `harvesters.core.Harvester`: a fake with
the real API's names (add_file/update/device_info_list/create/reset, the image acquirer's
remote_device.node_map, start/stop/destroy/try_fetch, buffers as context managers with
timestamp_ns and payload.components). Passing here shows the driver's logic against our reading of
that API, not that it works with a real producer and camera.
"""

import re
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.cameras import genicam_features as features
from drivers.cameras.genicam_camera import GenicamFrame, GenicamStereoPair, PairSkewError
from drivers.errors import ConfigError, DeviceError, DeviceNotConnectedError, DeviceTimeoutError
from drivers.registry import config_from_table
from tests.drivers.cameras.harvesters_double import PROSILICA_GIGE, SFNC, FakeLab

LEFT, RIGHT = "02-2110A-06170", "02-2110A-06171"


def lab(**right: object) -> FakeLab:
    return FakeLab({"serial": LEFT}, {"serial": RIGHT, **right})


def pair_of(lab: FakeLab, tmp_path, **keys: object) -> GenicamStereoPair:
    cti = tmp_path / "FakeGigETL.cti"
    cti.write_bytes(b"")
    table = {"type": "genicam", "cti_file": str(cti), "left_serial": LEFT, "right_serial": RIGHT, **keys}
    config = config_from_table("camera", table, where="devices.cameras")
    return config.build(harvester_factory=lab.harvester, clock=lab.clock)


def events(lab: FakeLab, *kinds: str) -> list[tuple[str, str]]:
    return [event for event in lab.log if event[0] in kinds]


# -- triggered together ---------------------------------------------------------------------------

def test_software_trigger_fires_both_cameras_before_fetching_either(tmp_path):
    fake = lab()
    pair = pair_of(fake, tmp_path)
    with pair.left, pair.right:
        before = fake.clock.now_s()
        left, right = pair.read_pair()
        after = fake.clock.now_s()
        assert events(fake, "TriggerSoftware", "delivered") == [
            ("TriggerSoftware", LEFT), ("TriggerSoftware", RIGHT), ("delivered", LEFT), ("delivered", RIGHT)]
        assert isinstance(left, GenicamFrame) and (left.camera, right.camera) == ("left", "right")
        assert left.frame_id == right.frame_id == 1 and left.timestamp_s == right.timestamp_s
        assert before < left.timestamp_s < after
        # the images were copied out before the buffers went back to the producer (which scribbles on them)
        assert left.image.shape == (6, 8) and left.image.dtype == np.uint8
        assert (left.image == 1).all() and (right.image == 1).all()
        # the cameras' own timestamps are carried, and their difference is reported
        assert left.device_timestamp_ns > 0
        assert right.pair_skew_us == pytest.approx((right.device_timestamp_ns - left.device_timestamp_ns) / 1000)
        assert abs(pair.last_skew_us) < 50 and pair.last_trigger_span_us > 0
        ids = [pair.read_pair()[0].frame_id for _ in range(2)]
    assert ids == [2, 3]
    assert fake[LEFT].triggers == fake[RIGHT].triggers == 3  # one trigger per camera per capture


def test_reading_each_camera_uses_one_trigger_per_pair(tmp_path):
    fake = lab()
    pair = pair_of(fake, tmp_path)
    with pair.left as left, pair.right as right:
        a, b = left.read(), right.read()
        assert a.frame_id == b.frame_id == 1 and fake[LEFT].triggers == fake[RIGHT].triggers == 1
        c = left.read()  # left already had pair 1: a new pair for both
        d = right.read()
        assert c.frame_id == d.frame_id == 2 and fake[RIGHT].triggers == 2
        assert left.resolution == (8, 6)


def test_hardware_trigger_issues_no_software_trigger_and_repairs_a_missed_pulse(tmp_path):
    fake = lab(drop_triggers=1)  # the right camera misses the first pulse
    pair = pair_of(fake, tmp_path, trigger_source="Line1", trigger_activation="FallingEdge")
    with pair.left, pair.right:
        assert fake[LEFT].value("TriggerSource") == "Line1" and fake[RIGHT].value("TriggerActivation") == "FallingEdge"
        fake.start_pulses("Line1", period_s=1 / 15)
        left, right = pair.read_pair()
        # left's frame of pulse 1 had no partner: it was dropped for left's frame of pulse 2
        assert (left.image == 2).all() and (right.image == 2).all()
        assert abs(left.pair_skew_us) < 1000 and left.frame_id == right.frame_id == 1
        left, right = pair.read_pair()
        assert int(left.image[0, 0]) == int(right.image[0, 0]) == 3
    assert events(fake, "TriggerSoftware") == []


# -- skew ---------------------------------------------------------------------------------------

def test_a_software_pair_held_up_between_its_two_triggers_is_refused(tmp_path):
    fake = lab(trigger_delay_s=0.005)  # 5 ms between the left and the right trigger
    pair = pair_of(fake, tmp_path, max_pair_skew_us=1000.0)
    with pair.left, pair.right:
        with pytest.raises(PairSkewError, match="max_pair_skew_us = 1000"):
            pair.read_pair()
        fake[RIGHT].trigger_delay_s = 0.0
        left, right = pair.read_pair()
        assert left.frame_id == 1 and abs(left.pair_skew_us) < 1000  # the refused pair took no id
    # the host-side bound holds even where the cameras' clocks cannot be compared
    fake = lab(trigger_delay_s=0.005)
    pair = pair_of(fake, tmp_path, max_pair_skew_us=1000.0, clock_sync="none")
    with pair.left, pair.right:
        with pytest.raises(PairSkewError, match="software trigger to both cameras took 5[0-9]{3} µs"):
            pair.read_pair()


def test_hardware_pairs_whose_clocks_disagree_are_refused_unless_clocks_are_not_compared(tmp_path):
    fake = lab(offset_ns=5_000_000)  # right's clock 5 ms ahead, "synchronised" by PTP
    pair = pair_of(fake, tmp_path, trigger_source="Line1", clock_sync="ptp")
    with pair.left, pair.right:
        fake.start_pulses()
        with pytest.raises(PairSkewError, match="µs apart .*max_pair_skew_us = 2000"):
            pair.read_pair()
    fake = lab(offset_ns=5_000_000)
    pair = pair_of(fake, tmp_path, trigger_source="Line1", clock_sync="none")
    with pair.left, pair.right:
        fake.start_pulses()
        left, right = pair.read_pair()
        assert left.pair_skew_us is None and int(left.image[0, 0]) == int(right.image[0, 0])


def test_clocks_are_reset_back_to_back_before_the_first_capture_and_every_resync_s(tmp_path):
    fake = lab(epoch_ns=-7_000_000_000)  # the right camera was powered up 7 s before the left
    pair = pair_of(fake, tmp_path, resync_s=10.0)
    with pair.left, pair.right:
        assert fake[LEFT].resets == 0
        pair.read_pair()
        assert events(fake, "reset") == [("reset", LEFT), ("reset", RIGHT)]
        assert abs(pair.last_skew_us) < 50
        fake.clock.advance_s(5.0)
        pair.read_pair()
        assert fake[LEFT].resets == 1
        fake.clock.advance_s(6.0)
        pair.read_pair()
        assert fake[LEFT].resets == fake[RIGHT].resets == 2


def test_a_camera_without_a_clock_reset_must_be_told_how_its_clock_is_synchronised(tmp_path):
    fake = lab(has_clock_reset=False)
    pair = pair_of(fake, tmp_path)
    pair.left.connect()
    with pytest.raises(DeviceError, match="right.*clock_sync = 'reset'.*'ptp'.*'none'"):
        pair.right.connect()
    pair.left.disconnect()


# -- settings in config -------------------------------------------------------------------------

@pytest.mark.parametrize("names, exposure, gain, gain_value", [
    (SFNC, "ExposureTime", "Gain", 3.0),
    (PROSILICA_GIGE, "ExposureTimeAbs", "GainRaw", 3),
])
def test_exposure_and_gain_are_written_to_the_feature_the_camera_has(tmp_path, names, exposure, gain, gain_value):
    fake = FakeLab({"serial": LEFT, "names": names}, {"serial": RIGHT, "names": names})
    pair = pair_of(fake, tmp_path, exposure_us=8000.0, gain_db=3.0)
    with pair.left, pair.right:
        for serial in (LEFT, RIGHT):
            camera = fake[serial]
            assert camera.value(exposure) == 8000.0 and camera.value(gain) == gain_value
            assert type(camera.value(gain)) is type(gain_value)
            assert (camera.value("TriggerMode"), camera.value("TriggerSource")) == ("On", "Software")
            assert camera.value("AcquisitionMode") == "Continuous" and camera.value("PixelFormat") == "Mono8"
            if camera.has("ExposureAuto"):
                assert camera.value("ExposureAuto") == "Off" and camera.value("GainAuto") == "Off"
        assert pair.settings["left"]["exposure_feature"] == exposure and pair.settings["right"]["gain_feature"] == gain


def test_a_camera_with_both_namings_gets_the_current_ones(tmp_path):
    fake = FakeLab({"serial": LEFT, "also_legacy": True}, {"serial": RIGHT, "also_legacy": True})
    pair = pair_of(fake, tmp_path, exposure_us=8000.0, gain_db=3.0)
    with pair.left, pair.right:
        camera = fake[LEFT]
        assert camera.value("ExposureTime") == 8000.0 and camera.value("Gain") == 3.0
        assert camera.node_map.ExposureTimeAbs.writes == [] and camera.node_map.GainRaw.writes == []


def test_settings_the_camera_refuses_name_the_feature_and_the_key(tmp_path):
    fake = FakeLab({"serial": LEFT, "names": PROSILICA_GIGE}, {"serial": RIGHT, "names": PROSILICA_GIGE})
    pair = pair_of(fake, tmp_path, gain_db=2.5)
    with pytest.raises(DeviceError, match="GainRaw.*gain_db = 2.5"):
        pair.left.connect()
    assert not pair.left.is_connected and not fake[LEFT].opened
    pair = pair_of(FakeLab({"serial": LEFT}, {"serial": RIGHT}), tmp_path, exposure_us=5.0)
    with pytest.raises(DeviceError, match="ExposureTime = 5.0 \\(from exposure_us\\)"):
        pair.left.connect()


@pytest.mark.parametrize("key, value", [
    ("exposure_us", 0.0), ("gain_db", float("nan")), ("trigger_source", "Freerun"),
    ("trigger_activation", "Sideways"), ("pixel_format", "YUV422_8"), ("timeout_s", 0.001),
    ("max_pair_skew_us", 0.0), ("clock_sync", "gps"), ("resync_s", 0.0), ("right_serial", LEFT),
    ("left_serial", " "), ("right_name", "left"),
])
def test_config_errors_name_the_field(tmp_path, key, value):
    table = {"type": "genicam", "left_serial": LEFT, "right_serial": RIGHT, key: value}
    with pytest.raises(ConfigError, match=f"devices.cameras: .*{key.split('_serial')[0]}"):
        config_from_table("camera", table, where="devices.cameras")


# -- clear errors ---------------------------------------------------------------------------------

def test_without_harvesters_building_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "harvesters", None)  # import fails, installed or not
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    from drivers.lab import _build_cameras

    table = {"type": "genicam", "cti_file": str(tmp_path / "x.cti"), "left_serial": LEFT, "right_serial": RIGHT}
    with pytest.raises(ConfigError, match=r"type = \"genicam\".*pip install 'mothership\[genicam\]'"):
        _build_cameras({"cameras": table}, None)


def test_the_lab_builds_the_pair_as_its_stereo_source(tmp_path, monkeypatch):
    from drivers.cameras import genicam_camera
    from drivers.lab import _build_cameras

    fake = lab()
    monkeypatch.setattr(genicam_camera, "load_harvester", lambda: fake.harvester)
    (tmp_path / "x.cti").write_bytes(b"")
    table = {"type": "genicam", "cti_file": str(tmp_path / "x.cti"), "left_serial": LEFT, "right_serial": RIGHT,
             "max_pair_skew_us": 1e6}  # the driver's own clock is the host's here: no span check on a busy host
    stereo = _build_cameras({"cameras": table}, None)
    assert isinstance(stereo, GenicamStereoPair) and stereo.left.serial == LEFT
    with stereo.left, stereo.right:
        assert stereo.read_pair()[1].frame_id == 1


def test_a_missing_cti_file_names_the_key_and_the_path(tmp_path):
    missing = tmp_path / "VimbaGigETL.cti"
    config = config_from_table("camera", {"type": "genicam", "cti_file": str(missing), "left_serial": LEFT,
                                          "right_serial": RIGHT}, where="devices.cameras")
    with pytest.raises(ConfigError, match=re.escape(f"cti_file = '{missing}': no such file")):
        config.build(harvester_factory=lab().harvester)
    empty = config_from_table("camera", {"type": "genicam", "left_serial": LEFT, "right_serial": RIGHT},
                              where="devices.cameras")
    with pytest.raises(ConfigError, match="cti_file is empty.*GENICAM_GENTL64_PATH"):
        empty.build(harvester_factory=lab().harvester, environ={"GENICAM_GENTL64_PATH": str(tmp_path)})
    missing.write_bytes(b"")
    pair = empty.build(harvester_factory=lab().harvester, environ={"GENICAM_GENTL64_PATH": str(tmp_path)})
    assert pair.cti_files == [str(missing)]


def test_a_producer_that_cannot_be_loaded_at_connect_is_a_device_error_naming_cti_file(tmp_path):
    fake = lab()
    pair = pair_of(fake, tmp_path)
    (tmp_path / "FakeGigETL.cti").unlink()  # gone between start-up and connect
    with pytest.raises(DeviceError, match="left: the GenTL producer .*FakeGigETL.cti.* \\(cti_file\\) cannot be loaded"):
        pair.left.connect()
    assert fake.harvesters[-1].was_reset and not pair.left.is_connected


def test_an_unknown_serial_lists_the_serials_found_and_leaks_nothing(tmp_path):
    fake = lab()
    pair = pair_of(fake, tmp_path, right_serial="02-2110A-09999")
    with pytest.raises(DeviceError, match=f"right: no camera with serial '02-2110A-09999' \\(right_serial\\).*{LEFT} "
                                          f"\\(Prosilica GC1350\\), {RIGHT}"):
        pair.right.connect()
    assert fake.harvesters[-1].was_reset  # the only side failed: the producer was released
    pair.left.connect()
    with pytest.raises(DeviceError, match="no camera with serial"):
        pair.right.connect()
    assert pair.left.is_connected and not pair.right.is_connected and fake[LEFT].acquiring
    with pytest.raises(DeviceNotConnectedError, match="right: not connected: the pair is triggered together"):
        pair.left.read()
    pair.left.disconnect()
    assert not fake[LEFT].opened and fake.harvesters[-1].was_reset


def test_a_camera_that_does_not_deliver_is_a_timeout_naming_it_and_the_pair_recovers(tmp_path):
    fake = lab(drop_triggers=1)
    pair = pair_of(fake, tmp_path, timeout_s=0.5)
    with pair.left, pair.right:
        with pytest.raises(DeviceTimeoutError, match="right: no frame within timeout_s = 0.5 s"):
            pair.read_pair()
        left, right = pair.read_pair()
        assert left.frame_id == 1
        fake[RIGHT].hold_next = True  # this one arrives after the timeout...
        with pytest.raises(DeviceTimeoutError):
            pair.read_pair()
        fake[RIGHT].release_held()  # ...and must not be paired with the next trigger's left frame
        left, right = pair.read_pair()
        assert abs(left.pair_skew_us) < 50 and int(right.image[0, 0]) == fake[RIGHT].triggers
        fake[LEFT].incomplete_next = True
        with pytest.raises(DeviceError, match="left: delivered an incomplete frame"):
            pair.read_pair()


def test_closing_stops_and_destroys_both_cameras_and_releases_the_producer(tmp_path):
    fake = lab()
    pair = pair_of(fake, tmp_path)
    with pair.left, pair.right:
        pair.read_pair()
        harvester = fake.harvesters[-1]
        acquirers = list(harvester.acquirers)
        assert harvester.updates == 1  # a second update() would have made the first camera's acquirer obsolete
    assert all(a.stopped and a.destroyed for a in acquirers) and len(acquirers) == 2
    assert harvester.was_reset and not fake[LEFT].opened and not fake[RIGHT].opened
    with pytest.raises(DeviceNotConnectedError):
        pair.left.read()
    # a camera lost mid-run: closing still destroys it and frees the producer, then says what failed
    pair.left.connect()
    pair.right.connect()
    fake[LEFT].fail_stop = True
    with pytest.raises(DeviceError, match="left: closing did not go cleanly: stop\\(\\): .*device lost"):
        pair.left.disconnect()
    assert not pair.left.is_connected and fake.harvesters[-1].acquirers[0].destroyed
    pair.right.disconnect()
    assert fake.harvesters[-1].was_reset


# -- decoding ------------------------------------------------------------------------------------

def _component(fmt: str, data: np.ndarray, width: int = 4, height: int = 2) -> SimpleNamespace:
    return SimpleNamespace(data_format=fmt, data=data, width=width, height=height)


def test_buffers_decode_to_uint8_grey_or_bgr():
    mono12 = features.component_image("left", _component("Mono12", np.full(8, 4095, np.uint16)), greyscale=True)
    assert mono12.dtype == np.uint8 and mono12.shape == (2, 4) and (mono12 == 255).all()
    rgb = np.tile(np.array([200, 100, 10], np.uint8), 8)
    bgr = features.component_image("left", _component("RGB8", rgb), greyscale=False)
    assert bgr.shape == (2, 4, 3) and tuple(bgr[0, 0]) == (10, 100, 200)
    bayer = np.tile(np.array([[250, 0], [0, 0]], np.uint8), (4, 4)).reshape(-1)  # the R sites of RGGB lit
    colour = features.component_image("left", _component("BayerRG8", bayer, 8, 8), greyscale=False)
    assert colour.shape == (8, 8, 3)
    assert colour[2:6, 2:6, 2].mean() > 100 > colour[2:6, 2:6, 0].mean()  # red (BGR's third), not blue
    with pytest.raises(DeviceError, match="lost"):
        features.component_image("left", _component("Mono8", np.zeros(5, np.uint8)), greyscale=True)
    with pytest.raises(DeviceError, match="pixel format 'YUV422_8'.*pixel_format"):
        features.component_image("left", _component("YUV422_8", np.zeros(8, np.uint8)), greyscale=True)


def test_a_producer_without_ns_timestamps_is_read_from_ticks(tmp_path):
    fake = FakeLab({"serial": LEFT, "ns_timestamps": False}, {"serial": RIGHT, "ns_timestamps": False})
    pair = pair_of(fake, tmp_path)
    with pair.left, pair.right:
        left, right = pair.read_pair()
    assert left.device_timestamp_ns > 0 and abs(left.pair_skew_us) < 50


def test_the_hardware_example_genicam_table_is_a_valid_config():
    text = (Path(__file__).parents[3] / "config" / "hardware.example.toml").read_text()
    block = text[text.index("# [devices.cameras]"):].splitlines()
    table = tomllib.loads("\n".join(line.removeprefix("# ") for line in block))["devices"]["cameras"]
    config = config_from_table("camera", table, where="devices.cameras")
    assert config.trigger_source == "Software" and config.clock_sync == "reset"
