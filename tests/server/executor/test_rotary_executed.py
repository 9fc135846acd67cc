"""The rotary routine executed on the twins end to end: a stall coming in from upstream, clicked when the
floor cameras see it, met where it will be, inside the workspace —
with the controller tracking the platform (TRACK ON): the static routine in the platform's frame, at
the issue's typical 0.1 m/s."""

from contextlib import contextmanager

import numpy as np
import pytest

from server.bench.bench_rotary import run_rotary_cow
from server.executor import JobExecutor
from tests.server.executor.conftest import rotary_lab

CONVEYOR_STALL_MM_S = 100.0


@contextmanager
def _rotary_lab():
    with rotary_lab() as (lab, limits):
        executor = JobExecutor(lab, limits)
        try:
            yield lab, executor, limits
        finally:
            executor.close()


def _when_the_rise_starts(executor, act) -> dict:
    """Run act() once, from the executor's event thread, when the first rise step starts."""
    fired: dict = {}

    def on_event(event, chained=executor.on_event):
        if event.get("type") == "step_started" and event.get("step") == "rise" and not fired:
            fired["at"] = executor.clock.now_s()
            act()
        if chained is not None:
            chained(event)

    executor.on_event = on_event
    return fired


def test_a_stall_at_0_1_m_s_is_served_with_the_controller_tracking_the_platform():
    with _rotary_lab() as (lab, executor, limits):
        record = run_rotary_cow(lab, executor, limits, 50003, np.random.default_rng(1),
                                speed_mm_s=CONVEYOR_STALL_MM_S, timeout_s=120.0)
        assert record["state"] == "done", record.get("reason") or record.get("reasons")
        planned = executor.jobs()[-1]["planned"]
        assert planned["conveyor_t_on_s"] > record["start_s"]       # TRACK ON was sent and its instant known
        assert planned["conveyor_t_on_late_s"] < 2.0   # after the retrieval, which may run late on a fast clock
        assert planned["arm_follow_updates"] > 0                    # the arms followed the teats, in C
        assert record["clicked_upstream_mm"] > 0.0
        assert record["band"].startswith("own hock width")
        attached = sum(c["state"] == "attached" for c in record["cups"])
        assert attached == 4, (record["cups"], record.get("errors"))
        assert lab.robot.tracking_state()[0] == "OFF"               # TRACK OFF behind the cow, then parked
        y = lab.robot.pose()[1, 3]
        assert lab.robot.workspace.y_min_mm <= y <= lab.robot.workspace.y_max_mm
        lo, hi = record["conveyor"]["y_range_mm"]
        assert hi - lo > 500.0                                      # the platform did carry the arm along y


@pytest.mark.parametrize("stall_mm_s", [CONVEYOR_STALL_MM_S])
def test_an_abort_under_a_tracked_cow_retracts_in_her_frame(stall_mm_s):
    """The cow-movement input while the cups rise: STOP keeps the arm following the platform, the retract
    runs in C (down, fold, out behind her), then TRACK OFF — the job ends aborted and retracted."""
    with _rotary_lab() as (lab, executor, limits):
        fired = _when_the_rise_starts(executor, lambda: lab.world.robot_io.set_input("cow_movement", True))
        # lead 12 s: the first job's retrieval starts from home (≈ 10 s), so the stall is met near her origin
        record = run_rotary_cow(lab, executor, limits, 50004, np.random.default_rng(2), speed_mm_s=stall_mm_s,
                                lead_s=12.0, timeout_s=120.0)
        lab.world.robot_io.set_input("cow_movement", False)
        assert fired, ("the rise never started", record.get("state"), record.get("reason") or record.get("reasons"))
        assert record["state"] == "aborted", record
        job = executor.jobs()[-1]
        assert job["retracted"] and "cow moved" in (job["reason"] or ""), job["reason"]
        assert lab.robot.tracking_state()[0] == "OFF"
        assert executor.state()["latched_by"] is None              # an abort is not a fault: no latch


def test_an_estop_under_a_tracked_cow_holds_the_arm_with_her_until_reset():
    """The API E-stop while the cups rise: every device stops; the robot's STOP keeps it following the
    platform (still relative to the cow), the job ends aborted without a retract, the latch holds, and
    the reset ends the tracking (the parlour's E-stop has stopped the platform)."""
    with _rotary_lab() as (lab, executor, limits):
        fired = _when_the_rise_starts(
            executor, lambda: lab.clock.start_thread(executor.estop, name="test-estop", args=("test",)))
        physics = lab.world.robot_io
        record = run_rotary_cow(lab, executor, limits, 50005, np.random.default_rng(3),
                                speed_mm_s=CONVEYOR_STALL_MM_S, lead_s=12.0, timeout_s=120.0, recover=False)
        assert fired, ("the rise never started", record.get("state"), record.get("reason") or record.get("reasons"))
        job = executor.job(record["job_id"])
        assert job["state"] == "aborted" and "E-stop" in (job["reason"] or "") and not job["retracted"], job["reason"]
        assert executor.state()["latched_by"] is not None
        t = lab.clock.now_s()
        assert physics.tracking_state(t) == "ON"           # held in C: moving with the platform, not with the legs
        C_before = lab.robot.pose()[:3, 3]
        lab.clock.sleep_s(0.3)
        np.testing.assert_allclose(lab.robot.pose()[:3, 3], C_before, atol=1e-6)
        executor.reset()
        assert lab.robot.tracking_state()[0] == "OFF"

