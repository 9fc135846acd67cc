"""Device-fault matrix, the cameras (issue 18, docs/device_faults.md): each fault of the left and of the
right camera (drivers/cameras/sim_camera.py `inject_fault`) during the tracked approach.

The teat watch is the console's live tracker (server/live_tracking.py) fed on the lab's virtual clock by
`OnDemandTracking` (server/tracking_on_demand.py), as the executor benchmark runs it: every instant both
images are rendered through the cameras' read path, a failed read loses that instant (as the console's
camera hub loses a pair), and the tracker predicts across it. A camera that stops delivering — a
trigger timeout, unplugged, its over-temperature alarm — leaves no pair for the tracker's
`frames_lost_limit_s` (2 s): the watch says the cameras are lost, naming the camera's last error, and
the job aborts and retracts (a blind tracker must not hide a moving cow). An incomplete frame is refused
by the driver, never measured; one or two of them are a lost frame the tracker predicts across."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.cameras.sim_camera import CAMERA_FAULT_KINDS
from server.estimation import estimate_selection
from server.tracking_on_demand import OnDemandTracking
from tests.server.executor.fault_matrix import (
    assert_console_answers,
    assert_cups_accounted,
    assert_event_names,
    assert_retracted_clear,
    inject_and_finish,
    restored,  # noqa: F401 - with rig: the module's lab, restored after every cell
    rig,  # noqa: F401
    start,
    wait_in_use,
)

SIDES = ("left", "right")
CAMERA_PERIOD_S = 0.2       # clock s between the tracker's instants (the console's slowest rate: 5 Hz)
WATCHED = ("idle", "waiting_for_teats", "retrieving", "approaching", "positioning", "applying")
STOPS_DELIVERING = {"timeout": ("DeviceTimeoutError", "no frame"),
                    "unplugged": ("DeviceNotConnectedError", "connection lost"),
                    "alarm": ("DeviceFaultError", "DeviceTemperatureStatus")}


def _tracked_job(rig) -> tuple[str, OnDemandTracking]:
    """A job whose teats come from an exact operator's selection (the true pixels, triangulated) made once its
    retrieval has brought the cups (overlapped: the bench's order), the live tracker following from there."""
    lab, executor = rig.lab, rig.executor
    tracking = OnDemandTracking(lab.stereo, lambda: lab.rig, lab.clock, period_s=CAMERA_PERIOD_S, latency_s=0.08,
                                wanted=lambda: executor.state()["job_state"] in WATCHED)
    job_id = start(rig, teats_robot_mm=None, teat_watch=tracking.watch)
    wait_in_use(rig, job_id, lambda: True, "the cups retrieved", phases=("waiting_for_teats",))
    t0 = lab.clock.now_s()
    pixels = lab.world.true_pixels(t0)
    result = estimate_selection(lab.rig, lab.effector, pixels["left"], pixels["right"], method="optimal", sigma_px=0.3)
    tips = np.asarray(result.tips_robot_mm)
    tracking.follow(tips, np.array([s.covariance_robot_mm2 for s in result.teats]), t0)
    executor.provide_teats(job_id, tips, observed_at_s=t0)
    return job_id, tracking


def _mid_approach(rig) -> tuple[str, OnDemandTracking]:
    job_id, tracking = _tracked_job(rig)
    wait_in_use(rig, job_id, lambda: len(tracking.pairs) >= 3, "the tracked approach", phases=("approaching",))
    return job_id, tracking


def test_every_camera_fault_kind_has_its_cell_here():
    assert set(CAMERA_FAULT_KINDS) == set(STOPS_DELIVERING) | {"corrupt"}


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("kind", sorted(STOPS_DELIVERING))
def test_a_camera_that_stops_delivering_mid_approach_aborts_the_job_which_retracts(rig, side, kind):
    lab = rig.lab
    job_id, tracking = _mid_approach(rig)
    measured = len(tracking.pairs)
    job = inject_and_finish(rig, job_id, lambda: lab.stereo.inject_fault(side, kind, count=None))
    assert job["state"] == "aborted", (job["state"], job["reason"])
    error, words = STOPS_DELIVERING[kind]
    assert_event_names(rig, ("abort",), "cameras", "no frame pair measured", error, f"{side}:", words)
    assert len(tracking.pairs) == measured  # nothing measured after the camera stopped
    assert all(name == side and seen == kind for _, name, _, seen in lab.stereo.faults_seen[-3:])
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
    assert_console_answers(rig, latched=False)  # an abort: nothing latched, the console ready


@pytest.mark.parametrize("side", SIDES)
def test_corrupt_frames_mid_approach_are_refused_not_measured_and_the_job_rides_through(rig, side):
    """Two incomplete frames in a row are two lost instants (0.4 s): the tracker predicts across them, as it
    does across any lost frame, and measures the next; the job goes on to done. Stopping a cow's
    application for a frame the driver refused would make every network glitch an abort."""
    lab = rig.lab
    job_id, tracking = _mid_approach(rig)
    lab.stereo.inject_fault(side, "corrupt", count=2)
    job = rig.executor.wait(job_id, 120.0)
    assert job["state"] == "done", (job["state"], job["reason"])
    refused = [(t, m) for t, m in tracking.camera_faults if "incomplete" in m]
    assert len(refused) == 2 and all(f"{side}: frame" in m and "DeviceProtocolError" in m for _, m in refused)
    measured_at = {t for t, *_ in tracking.pairs}
    assert not measured_at & {t for t, _ in refused}  # refused, not measured
    assert any(t > refused[-1][0] for t in measured_at)  # and the tracker measured the pairs after them
    assert job["outcome"]["cups_on"] == 4, job["outcome"]
    assert_cups_accounted(rig, job)


@pytest.mark.parametrize("side", SIDES)
def test_a_camera_plugged_back_in_gives_the_next_tracked_job_its_cups(rig, side):
    lab = rig.lab
    job_id, _ = _mid_approach(rig)
    job = inject_and_finish(rig, job_id, lambda: lab.stereo.inject_fault(side, "unplugged"))
    assert job["state"] == "aborted", (job["state"], job["reason"])
    lab.stereo.clear_fault(side)  # the cable back in
    job_id, tracking = _tracked_job(rig)  # the operator selects again
    job = rig.executor.wait(job_id, 120.0)
    assert job["state"] == "done" and job["outcome"]["cups_on"] == 4, (job["state"], job["reason"], job["outcome"])
    assert_cups_accounted(rig, job)
    assert len(tracking.pairs) > 5 and not tracking.camera_faults
