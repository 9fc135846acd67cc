"""The console's live tracker fed by its reader on a virtual clock (server/tracking_on_demand.py): the
benchmarks' teat watch. A real sim lab (cameras rendered by its SimStereoPair); the world's truth
only scores what the tracker saw."""

from __future__ import annotations

import numpy as np
import pytest

from server.estimation import estimate_selection
from server.tracking_on_demand import OnDemandTracking
from tests.server.executor.conftest import virtual_lab

COW = 7
READ_S = 0.05     # the executor's teat track reads its watch at 20 Hz


def _selected(lab) -> tuple[np.ndarray, np.ndarray, float]:
    """The clicks of an exact operator on the instant now: the true pixels, triangulated."""
    t = lab.clock.now_s()
    pixels = lab.world.true_pixels(t)
    result = estimate_selection(lab.rig, lab.effector, pixels["left"], pixels["right"], method="optimal", sigma_px=0.3)
    return np.asarray(result.tips_robot_mm), np.array([s.covariance_robot_mm2 for s in result.teats]), t


def _read_for(lab, tracking: OnDemandTracking, duration_s: float) -> list[tuple[float, np.ndarray, float]]:
    """(read time, tips, frame time) of every read that gave an estimate, reading every READ_S."""
    out = []
    end = lab.clock.now_s() + duration_s
    while lab.clock.now_s() < end:
        lab.clock.sleep_s(READ_S)
        sample = tracking.watch()
        if sample is not None:
            out.append((lab.clock.now_s(), sample[0], sample[1]))
    return out


def test_the_watch_follows_a_swaying_cow_at_the_camera_rate_with_its_latency():
    with virtual_lab() as lab:
        lab.world.new_cow(COW)
        tracking = OnDemandTracking(lab.stereo, lambda: lab.rig, lab.clock, period_s=0.1, latency_s=0.08)
        assert tracking.watch() is None  # nothing followed yet: nothing rendered
        assert tracking.pairs_rendered == 0
        tips, cov, t0 = _selected(lab)
        tracking.follow(tips, cov, t0, cow="C7")
        reads = _read_for(lab, tracking, 3.0)
        assert reads, tracking.as_json()
        frames = sorted({frame for _, _, frame in reads})
        # an instant per camera period (the reads come every 50 ms: each instant is on a read)
        assert np.all(np.diff(frames) >= 0.1 - 1e-9) and len(frames) >= 20, frames
        assert all(read >= frame + 0.08 - 1e-9 for read, _, frame in reads)  # never before its latency
        assert tracking.pairs_rendered == pytest.approx(30, abs=2)
        # what it saw is where the teats were at each frame (truth scores, never decides)
        errors = [np.linalg.norm(seen - lab.world.true_tips_robot(frame), axis=1).max() for _, seen, frame in reads[5:]]
        assert max(errors) < 1.0, max(errors)
        moved = np.linalg.norm(lab.world.true_tips_robot(frames[-1]) - lab.world.true_tips_robot(t0), axis=1).max()
        assert moved > 1.0, "the cow did not sway: the test shows nothing"  # the sway was followed, not held


def test_nothing_is_rendered_while_no_decision_wants_the_watch():
    with virtual_lab() as lab:
        lab.world.new_cow(COW)
        wanted = {"now": True}
        tracking = OnDemandTracking(lab.stereo, lambda: lab.rig, lab.clock, period_s=0.1, latency_s=0.0,
                                    wanted=lambda: wanted["now"])
        tips, cov, t0 = _selected(lab)
        tracking.follow(tips, cov, t0)
        _read_for(lab, tracking, 1.0)
        rendered = tracking.pairs_rendered
        last = tracking.watch()
        wanted["now"] = False
        _read_for(lab, tracking, 1.0)
        assert tracking.pairs_rendered == rendered and rendered >= 9
        assert tracking.watch()[1] == last[1]  # the last estimate stays (a reader tells a new one by its time)


@pytest.mark.parametrize("kwargs, field", [({"period_s": 0.0}, "period_s"), ({"period_s": float("nan")}, "period_s"),
                                           ({"latency_s": -0.1}, "latency_s")])
def test_bad_timing_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        OnDemandTracking(object(), object(), object(), **kwargs)
