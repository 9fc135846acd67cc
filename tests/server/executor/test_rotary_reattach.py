"""On a rotary platform, cups that missed together at the top of the rise are lowered, the tips
re-measured and the rise made again (server/executor/reattach_rotary.py) — only when the platform's
remaining workspace holds the retry and the abort's reserve; else the job aborts saying so.

The udder is moved 7 mm sideways (a world edit: the sway the tracker could not predict) as the rise
starts, while the cups hide the tips: the first rise misses with all four cups. The teat watch is
the encoder-carried stand-in of the rotary bench (world truth + noise, used relatively), made
blind while the cups are near the tips under the udder, as the floor cameras are: so only the
retry's lowering lets it measure the tips again. On a virtual clock: the same on every host."""

from contextlib import contextmanager

import numpy as np
import pytest

from server.bench import bench_rotary
from server.executor import JobExecutor
from tests.server.executor.conftest import rotary_lab

COW = 50003
JUMP_Y_MM = 6.0          # beyond the 5 mm capture radius, inside the 10 mm teat-movement abort
HIDE_RADIUS_MM = 150.0   # the cups' centre this near the tips' centre (horizontally): under the udder
HIDE_BELOW_MM = 60.0     # ...and their openings less than this below the lowest tip: the tips are hidden
SLOW_MM_S = 50.0         # room for a retry in the workspace (the bench's slow band)
FAST_MM_S = 100.0        # none: the routine already ends near the downstream limit

_original_watch = bench_rotary.platform_teat_watch


def _watch_hidden_by_the_cups(*, visible_when_lowered: bool):
    def factory(world, clock, platform, **kw):
        inner = _original_watch(world, clock, platform, **kw)

        def watch():
            state = world.state(clock.now_s())
            tips = state.teats.tips_mm
            openings = np.array([c.opening_mm for c in state.cups], float)
            under = np.hypot(*(openings[:, :2].mean(axis=0) - tips[:, :2].mean(axis=0))) < HIDE_RADIUS_MM
            high = openings[:, 2].max() > tips[:, 2].min() - HIDE_BELOW_MM
            if under and (high or not visible_when_lowered):
                return None
            return inner()

        watch.latency_s = inner.latency_s
        watch.relative_only = True
        return watch
    return factory


@contextmanager
def _job_with_a_sway_during_the_rise(monkeypatch, speed_mm_s: float, *, visible_when_lowered: bool = True):
    monkeypatch.setattr(bench_rotary, "WATCH", "truth")
    monkeypatch.setattr(bench_rotary, "platform_teat_watch",
                        _watch_hidden_by_the_cups(visible_when_lowered=visible_when_lowered))
    with rotary_lab() as (lab, limits):
        executor = JobExecutor(lab, limits)
        events: list[dict] = []

        def on_event(event):
            events.append(event)
            if event.get("type") == "step_started" and event.get("step") == "rise":
                cow = lab.world.cow
                cow.stall_origin_robot_mm = cow.stall_origin_robot_mm + np.array([0.0, JUMP_Y_MM, 0.0])

        executor.on_event = on_event
        try:
            record = bench_rotary.run_rotary_cow(lab, executor, limits, COW, np.random.default_rng(1),
                                                 speed_mm_s=speed_mm_s, timeout_s=120.0)
            yield lab, executor, record, executor.job(record["job_id"]), events
        finally:
            executor.close()


def _of(events, kind):
    return [e for e in events if e.get("type") == kind]


def test_cups_missed_together_attach_after_the_tips_are_re_measured(monkeypatch):
    with _job_with_a_sway_during_the_rise(monkeypatch, SLOW_MM_S) as (lab, executor, record, job, events):
        retry = job["planned"]["reattach"]
        assert retry["first_missed_cups"] == [1, 2, 3, 4], retry       # the sway put every cup off
        assert record["state"] == "done", (record.get("reason"), retry)
        assert [c["state"] for c in job["cups"]] == ["attached"] * 4, (job["cups"], record.get("errors"))
        assert retry["all_engaged"] and retry["still_missed_cups"] == []
        attempt = retry["attempts"][0]
        assert attempt["fresh_samples"] >= 4                           # re-measured with the cups down
        assert attempt["drop_mm"] > 0.0                                # lowered below the rise's start
        assert np.hypot(*attempt["udder_shift_mm"][:2]) > 3.0           # and the tracker saw her move
        assert [e["attempt"] for e in _of(events, "reattach")] == list(range(1, len(retry["attempts"]) + 1))
        assert not _of(events, "abort")
        assert lab.robot.tracking_state()[0] == "OFF"
        y = lab.robot.pose()[1, 3]
        assert lab.robot.workspace.y_min_mm <= y <= lab.robot.workspace.y_max_mm


def test_without_room_in_the_workspace_the_job_aborts_saying_so(monkeypatch):
    with _job_with_a_sway_during_the_rise(monkeypatch, FAST_MM_S) as (lab, executor, record, job, events):
        retry = job["planned"]["reattach"]
        assert record["state"] == "aborted", record
        assert retry["attempts"] == [] and not _of(events, "reattach")   # nothing moved for a retry
        assert "re-attach attempt 1 not made" in retry["refused"] and "workspace" in retry["refused"], retry
        assert retry["room"]["retry"]["downstream_mm"] > 0.0 >= retry["room"]["plan"]["downstream_mm"]
        assert "re-attach attempt 1 not made" in job["reason"] and "missed together" in job["reason"], job["reason"]
        assert job["retracted"] and executor.state()["latched_by"] is None
        assert [c["state"] for c in job["cups"]].count("attached") == 0


def test_tips_never_seen_again_abort_instead_of_a_blind_rise(monkeypatch):
    with _job_with_a_sway_during_the_rise(monkeypatch, SLOW_MM_S, visible_when_lowered=False) as (
            lab, executor, record, job, events):
        retry = job["planned"]["reattach"]
        assert record["state"] == "aborted", record
        assert len(retry["attempts"]) == 1 and retry["attempts"][0]["fresh_samples"] == 0, retry
        assert "engaged_after" not in retry["attempts"][0]                # no rise made without a re-measure
        assert retry["still_missed_cups"] == [1, 2, 3, 4]
        assert "re-measure" in job["reason"] and job["retracted"], job["reason"]
        assert len(_of(events, "reattach")) == 1 and len(_of(events, "abort")) == 1
