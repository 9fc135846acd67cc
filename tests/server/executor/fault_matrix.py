"""The device-fault matrix's shared rig and checks (issue 18, docs/device_faults.md).

One simulated lab per test module on a virtual clock (drivers in-process to their twins: the same bytes),
with one executor; every cell starts a job, injects its fault in a twin while the device is in use, and
checks the same things: how the job ended and why (an event naming the device and the fault), every cup
accounted for, the effector's TRUE path from the fault on never in the legs band, nothing moving after a
stop it could not follow with a retract, and the executor answering afterwards (state, reset). `restore`
then puts the rig back as the next cell needs it (faults cleared, reset, arms homed, robot at neutral,
cups on the stand), so the cells are independent of their order.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest

from core.planning.envelope import envelope_violations, legs_envelope
from core.planning.limits import MotionLimits
from core.planning.mothership import PAD_OUTPUTS, neutral_pose
from core.placement import plan_placement
from server.executor import JobExecutor, prepare_lab, return_cups_to_stand
from server.executor.cups import CUP_STATES
from tests.server.executor.conftest import Recorder, frozen, virtual_lab, wait_until

FINAL = ("done", "aborted", "fault")
MOTION_PHASES = ("approaching", "positioning")


@dataclass
class MatrixRig:
    lab: Any
    executor: JobExecutor
    recorder: Recorder
    limits: MotionLimits
    mark: int = 0                              # the recorder's events before this cell
    samples: list = field(default_factory=list)

    def events(self, kind: str) -> list[dict]:
        with self.recorder.lock:
            return [e for e in self.recorder.events[self.mark:] if e["type"] == kind]


@contextmanager
def matrix_rig(seed: int = 0):
    """The module's rig. A done job does not park at the stand here (`park_at_stand` off): every cell starts
    from neutral, as a session's first job does, and the park is no part of any fault's handling."""
    with virtual_lab(seed) as lab:
        recorder = Recorder()
        limits = replace(MotionLimits.from_mapping(lab.motion_table), park_at_stand=False)
        executor = JobExecutor(lab, limits, on_event=recorder)
        try:
            yield MatrixRig(lab, executor, recorder, executor.limits)
        finally:
            executor.close()


class EffectorSampler:
    """The effector's TRUE joint state every `period_s` of clock time, in a clock participant (scoring only)."""

    def __init__(self, lab: Any, period_s: float = 0.02) -> None:
        self.lab, self.period_s = lab, float(period_s)
        self.samples: list = []
        self._stop = lab.clock.event()
        self._thread = lab.clock.start_thread(self._run, name="test-effector-sampler")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(self.lab.world.effector.joint_state(self.lab.clock.now_s()))
            self._stop.wait(self.period_s)

    def stop(self) -> list:
        self._stop.set()
        self._thread.join(5.0)
        return self.samples


def start(rig: MatrixRig, **job_kwargs: Any) -> str:
    """A job on the rig's teats (their true tips unless given), its cups on the stand."""
    lab = rig.lab
    return_cups_to_stand(lab)
    with rig.recorder.lock:
        rig.mark = len(rig.recorder.events)
    job_kwargs.setdefault("teats_robot_mm", lab.world.true_tips_robot())
    return rig.executor.start_job(**job_kwargs)


def wait_in_use(rig: MatrixRig, job_id: str, in_use, what: str, *, phases=MOTION_PHASES,
                timeout_s: float = 30.0) -> None:
    """Clock time passes until the job is in `phases` and `in_use()` holds (the device mid-move)."""
    executor = rig.executor

    def ready() -> bool:
        state = executor.job(job_id)["state"]
        assert state not in FINAL, f"the job ended before {what}: {executor.job(job_id)['reason']}"
        return state in phases and bool(in_use())

    wait_until(rig.lab, ready, timeout_s, what)


def inject_and_finish(rig: MatrixRig, job_id: str, inject, *, timeout_s: float = 60.0) -> dict:
    """Inject now, sample the effector's true path until the job has ended; the job."""
    sampler = EffectorSampler(rig.lab)
    try:
        inject()
        job = rig.executor.wait(job_id, timeout_s)
    finally:
        rig.samples = sampler.stop()
    assert job["state"] in FINAL, f"the job did not end within {timeout_s} s of clock time: {job['state']}"
    return job


def legs_band_excess_mm(rig: MatrixRig, job: dict) -> float:
    """The worst poke (mm) of the sampled effector out of the job's legs band (≤ 0: inside)."""
    lab, limits = rig.lab, rig.limits
    assert rig.samples, "no effector sample"
    tips = np.asarray(job["teats_robot_mm"], float)
    placement = plan_placement(tips, lab.effector, clearance_mm=limits.clearance_mm)
    band = legs_envelope(tips, placement.phi_rad, half_width_mm=limits.envelope_half_width_mm,
                         legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
                         legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
                         outer_half_width_mm=limits.legs_outer_half_width_mm)
    samples = rig.samples
    _, excess = envelope_violations(band, lab.effector, np.array([s.T_robot_flange for s in samples]),
                                    np.array([s.x_L_mm for s in samples]), np.array([s.theta_rad for s in samples]))
    return float(np.max(excess))


def assert_cups_accounted(rig: MatrixRig, job: dict) -> None:
    """Each cup on the stand, on its pad, on a teat or dropped — and each not on a teat with its reason."""
    cups, outcome = job["cups"], job["outcome"]
    assert [c["cup"] for c in cups] == [1, 2, 3, 4], cups
    assert all(c["state"] in CUP_STATES for c in cups), cups
    assert outcome is not None and outcome["cups"] == 4, outcome
    assert outcome["cups_on"] == sum(c["state"] == "attached" for c in cups), outcome
    assert [m["cup"] for m in outcome["missed"]] == [c["cup"] for c in cups if c["state"] != "attached"], outcome
    assert all(m["reason"] for m in outcome["missed"]), outcome
    rig.recorder.check_cups_always_accounted()


def assert_event_names(rig: MatrixRig, kinds: tuple[str, ...], *words: str) -> dict:
    """An event of one of `kinds` ("fault", "abort") since the cell began whose reason holds every word
    (case-insensitive): the device and its fault named to the operator."""
    events = [e for kind in kinds for e in rig.events(kind)]
    for event in events:
        reason = str(event.get("reason", "")).lower()
        if all(w.lower() in reason for w in words):
            return event
    raise AssertionError(f"no {'/'.join(kinds)} event naming {words}: {[e.get('reason') for e in events]}")


def assert_retracted_clear(rig: MatrixRig, job: dict) -> None:
    """Retracted: at neutral, arms folded on their home sensors, never in the legs band on the way."""
    lab = rig.lab
    assert job["retracted"] is True, (job["state"], job["reason"])
    np.testing.assert_allclose(lab.robot.pose()[:3, 3], neutral_pose(rig.limits)[:3, 3], atol=0.5)
    assert legs_band_excess_mm(rig, job) <= 0.0


def assert_stopped_in_place(rig: MatrixRig, job: dict) -> None:
    """Not retracted (a device it needs does not answer): the arms stopped, nothing moves once the robot's
    move has ended (a controller that cannot hear the stop finishes the move it has), never in the band."""
    lab = rig.lab
    assert job["retracted"] is False, (job["state"], job["reason"])
    wait_until(lab, lambda: not lab.twins["robot"].physics.is_moving(lab.clock.now_s()), 30.0,
               "the robot at rest")
    lab.clock.sleep_s(0.5)  # the stop ramps have ended
    robot_mm, linear_mm, servo_rad = frozen(lab)
    assert robot_mm < 1e-6 and linear_mm < 1e-6 and servo_rad < 1e-9, (robot_mm, linear_mm, servo_rad)
    assert legs_band_excess_mm(rig, job) <= 0.0


def assert_console_answers(rig: MatrixRig, *, latched: bool) -> None:
    state = rig.executor.state()
    assert not state["busy"], state
    assert state["state"] == ("fault" if latched else "idle"), state


def restore(rig: MatrixRig) -> None:
    """The devices healthy (every twin's and camera's injected faults gone, the links back), the executor
    reset, and — if the arms are not home or the robot not at neutral — the rig brought up again."""
    lab = rig.lab
    twins = lab.twins
    for side in ("left", "right"):
        lab.stereo.clear_fault(side)
    lab.stereo.faults_seen.clear()
    twins["robot"].clear_faults()
    twins["linear"].clear_faults()
    for i in range(1, 5):
        twin = twins[f"servo_{i}"]
        twin.clear_faults()
        twin.restore_link()
    state = rig.executor.reset()
    assert state["state"] == "idle", state
    for name in PAD_OUTPUTS:  # a retract brings held cups out on their pads: let go (`start` refills the stand)
        lab.io.set_output(name, False)
    at_neutral = np.allclose(lab.robot.pose()[:3, 3], neutral_pose(rig.limits)[:3, 3], atol=0.5)
    homed = (lab.linear.status().state == "Idle" and np.allclose(lab.linear.positions_mm(), 0.0, atol=0.05)
             and all(s.is_homed() and abs(s.angle_rad()) < 1e-3 for s in lab.servos))
    if not (at_neutral and homed):
        _fold_to_neutral(rig)
    rig.executor.actions.note_servos_homed()


def _fold_to_neutral(rig: MatrixRig) -> None:
    """The operator's clean-up after a cell that could not retract: the arms folded onto their home sensors
    (angle 0, position 0: the drives count from there) and the robot to neutral — a new bring-up (homing)
    only if a servo lost its home."""
    lab, limits = rig.lab, rig.limits
    if not all(servo.is_homed() for servo in lab.servos):
        prepare_lab(lab, limits)
        return
    for servo in lab.servos:
        servo.move_to_angle_rad(0.0)
    for servo in lab.servos:
        servo.wait_target_reached(timeout_s=10.0)
    lab.linear.move_to_mm([0.0] * 4, feed_mm_min=limits.linear_speed_mm_s * 60.0, wait=True, timeout_s=20.0)
    lab.robot.move_linear(neutral_pose(limits), speed=limits.robot_fast_speed_mm_s, wait=True, timeout_s=60.0)


@pytest.fixture(scope="module")
def rig():
    """The module's rig (import it with `restored` into a test module: one lab for all its cells)."""
    with matrix_rig() as made:
        yield made


@pytest.fixture(autouse=True)
def restored(rig):
    """After every cell, passed or failed: `restore` (so one cell's failure is not the next one's)."""
    yield
    restore(rig)


def run_to_done(rig: MatrixRig, **job_kwargs: Any) -> dict:
    """A new job after a reconnection: it runs to done with its four cups on."""
    job_id = start(rig, **job_kwargs)
    job = rig.executor.wait(job_id, 120.0)
    assert job["state"] == "done", (job["state"], job["reason"])
    assert job["outcome"]["cups_on"] == 4, job["outcome"]
    assert_cups_accounted(rig, job)
    return job
