"""The live tracker's "cameras lost" (server/live_tracking.py): no pair measured for `frames_lost_limit_s` of
clock time AND the cameras' reads failing — a slow grabber on a busy host is not a lost camera."""

from types import SimpleNamespace

import numpy as np
import pytest

from drivers.calibration_files import load_stereo_rig
from drivers.sim.clock import ManualClock
from server.live_tracking import FRAMES_LOST_LIMIT_S, CamerasLostError, LiveTracking

TIPS_MM = np.array([[1500.0, 40.0, 600.0], [1560.0, 45.0, 605.0], [1500.0, -40.0, 600.0], [1560.0, -45.0, 605.0]])


def test_the_cameras_count_as_lost_only_once_their_reads_fail_for_the_limit():
    clock = ManualClock()
    hub = SimpleNamespace(last_error=None, newest_grabbed_id=lambda: None)
    rig = load_stereo_rig("calibration/sim_lab.yaml")
    live = LiveTracking(hub, lambda: rig, clock)
    assert live.cameras_lost() is None  # nothing followed: nothing to lose
    live.follow(TIPS_MM, np.broadcast_to(np.eye(3), (4, 3, 3)), clock.now_s(), 1, None)
    clock.advance_s(FRAMES_LOST_LIMIT_S + 1.0)
    assert live.cameras_lost() is None and live.watch() is None  # only slow: no read failed
    hub.last_error = "DeviceTimeoutError: left: no frame 7 within 0.20 s of its trigger"
    assert live.cameras_lost().endswith("left: no frame 7 within 0.20 s of its trigger")
    with pytest.raises(CamerasLostError, match=r"^cameras: no frame pair measured for 3.0 s \(> 2 s\): "
                                               r"DeviceTimeoutError: left"):
        live.watch()
    live.follow(TIPS_MM, np.broadcast_to(np.eye(3), (4, 3, 3)), clock.now_s(), 2, None)
    assert live.cameras_lost() is None  # a new selection starts the count again
    live.stop_following("test")
    clock.advance_s(FRAMES_LOST_LIMIT_S + 1.0)
    assert live.cameras_lost() is None  # not following: the executor reads no watch
