"""The simulated cameras' faults (drivers/cameras/sim_camera.py): each kind on a camera's own read and on a
pair's, the error naming the camera, one-shot faults ending by themselves, lasting ones at clear_fault."""

import pytest

from drivers.cameras.sim_camera import FRAME_TIMEOUT_S, SimStereoPair
from drivers.errors import DeviceFaultError, DeviceNotConnectedError, DeviceProtocolError, DeviceTimeoutError
from drivers.sim.render.effects import Effects
from tests.drivers.sim.world_fixtures import default_world


@pytest.fixture(scope="module")
def pair():
    pair = SimStereoPair(default_world(), effects=Effects.clean())
    with pair.left, pair.right:
        yield pair


def test_a_timeout_waits_the_frame_timeout_on_the_clock_then_names_the_camera(pair):
    pair.inject_fault("right", "timeout")
    before = pair.clock.now_s()
    with pytest.raises(DeviceTimeoutError, match=r"^right: no frame \d+ within 0.20 s of its trigger"):
        pair.read_pair()
    assert pair.clock.now_s() - before == pytest.approx(FRAME_TIMEOUT_S, abs=1e-6)
    left, right = pair.read_pair()  # one frame lost, the next comes
    assert left.frame_id == right.frame_id


def test_an_incomplete_frame_is_refused_on_a_camera_read_and_the_next_one_delivered(pair):
    pair.inject_fault("left", "corrupt", count=2)
    for _ in range(2):
        with pytest.raises(DeviceProtocolError, match=r"^left: frame \d+ arrived incomplete \(\d+ of 128 stream"):
            pair.left.read()
    assert pair.left.read().image.shape == (1024, 1360)
    assert [kind for _, name, _, kind in pair.faults_seen[-2:]] == ["corrupt", "corrupt"]


@pytest.mark.parametrize("kind, error, words", [("unplugged", DeviceNotConnectedError, "connection lost"),
                                                ("alarm", DeviceFaultError, "DeviceTemperatureStatus")])
def test_a_lasting_fault_fails_every_read_until_cleared(pair, kind, error, words):
    pair.inject_fault("left", kind)
    for read in (pair.left.read, pair.read_pair, lambda: pair.render_pair_at(10_000, pair.clock.now_s())):
        with pytest.raises(error, match=f"^left: .*{words}"):
            read()
    pair.right.read()  # the other camera is fine on its own
    pair.clear_fault("left")
    left, right = pair.read_pair()
    assert left.frame_id == right.frame_id


def test_bad_fault_requests_name_the_field(pair):
    with pytest.raises(ValueError, match="side"):
        pair.inject_fault("middle", "timeout")
    with pytest.raises(ValueError, match="kind"):
        pair.inject_fault("left", "smoke")
    with pytest.raises(ValueError, match="count"):
        pair.inject_fault("left", "corrupt", count=0)
