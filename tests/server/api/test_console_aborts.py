"""Aborts through the console (issue 15): a job started by Apply on the live-tracked tips stops safely
when the teats jump mid-rise or the cow moves — it retracts clear of the legs band and accounts for
every cup. A real console (twins on ptys, rendered cameras, the live tracker); the world's truth
(`/api/v1/sim/*`, the effector's true joint state) moves the teats and scores, never decides."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from core.planning.envelope import envelope_violations, legs_envelope
from core.planning.limits import MotionLimits
from core.placement import plan_placement
from server.executor import return_cups_to_stand
from tests.server.api.conftest import call
from tests.waiting import wait_for

FINAL = ("done", "aborted", "fault", "estopped")
CONSOLE_SETTINGS = {"camera_min_period_s": 0.2}


def _job(console, job_id: str) -> dict:
    return call(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json()


def _select_on_a_new_pair(console, tag: str, seed: int) -> dict:
    """Clicks 0.5 px from the true holes of a pair rendered after the scene was set, then the tracker
    following all four tips in newer pairs."""
    before = console.frame_id()
    frame_id = wait_for(lambda: console.frame_id() > before + 1 and console.frame_id(), timeout_s=30.0,
                        what="a pair rendered after the scene was set", poll_s=0.05)
    truth = call(console, "GET", f"/api/v1/sim/projections?frame_id={frame_id}", "viewer").json()
    rng = np.random.default_rng(seed)
    body = {"frame_id": truth["frame_id"], "snap": False,
            "left": (np.array(truth["left"]) + rng.normal(0.0, 0.5, (4, 2))).tolist(),
            "right": (np.array(truth["right"]) + rng.normal(0.0, 0.5, (4, 2))).tolist()}
    selected = call(console, "POST", "/api/v1/selection", body=body)
    assert selected.status_code == 200, selected.text
    selection = selected.json()
    wait_for(lambda: (t := call(console, "GET", "/api/v1/state", "viewer").json()["tracking"])
             and t.get("cow") == tag and t.get("following") and t.get("time_s", -1.0) > selection["timestamp_s"]
             and all(t.get("measured", [])), timeout_s=60.0, what="the tracker following all four tips", poll_s=0.1)
    return selection


def _apply(console) -> str:
    started = call(console, "POST", "/api/v1/apply")
    assert started.status_code == 202, started.text
    assert started.json()["teats_tracked"] is True
    return started.json()["job_id"]


def _wait_rise(console, job_id: str) -> dict:
    """The job once its rise has begun: the "applying" phase (a step is in the record once it ended)."""
    def rising():
        job = _job(console, job_id)
        assert job["state"] not in FINAL, f"the job ended before its rise: {job['state']} {job.get('reason')}"
        return job["state"] == "applying" and job
    return wait_for(rising, timeout_s=120.0, what="the rise to begin", poll_s=0.02)


class EffectorSampler:
    """The effector's TRUE joint state every 20 ms (scoring only: where it really went)."""

    def __init__(self, lab) -> None:
        self.lab = lab
        self.samples: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-effector-sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.samples.append(self.lab.world.effector.joint_state(self.lab.clock.now_s()))

    def stop(self) -> list:
        self._stop.set()
        self._thread.join(5.0)
        return self.samples


def _legs_band_excess_mm(console, job: dict, samples: list) -> float:
    """The worst poke (mm) of the sampled effector out of the plan's legs band (≤ 0: inside)."""
    lab = console.services.lab
    limits = MotionLimits.from_mapping(lab.motion_table)
    tips = np.asarray(job["teats_robot_mm"], float)
    placement = plan_placement(tips, lab.effector, clearance_mm=limits.clearance_mm)
    band = legs_envelope(tips, placement.phi_rad, half_width_mm=limits.envelope_half_width_mm,
                         legs_from_behind_rear_teats_mm=limits.legs_from_behind_rear_teats_mm,
                         legs_to_behind_rear_teats_mm=limits.legs_to_behind_rear_teats_mm,
                         outer_half_width_mm=limits.legs_outer_half_width_mm)
    _, excess = envelope_violations(band, lab.effector, np.array([s.T_robot_flange for s in samples]),
                                    np.array([s.x_L_mm for s in samples]), np.array([s.theta_rad for s in samples]))
    return float(np.max(excess))


def _assert_every_cup_accounted_for(job: dict) -> None:
    outcome, cups = job["outcome"], job["cups"]
    assert outcome is not None and outcome["cups"] == 4, outcome
    assert outcome["cups_on"] == sum(c["state"] == "attached" for c in cups)
    assert [m["cup"] for m in outcome["missed"]] == [c["cup"] for c in cups if c["state"] != "attached"]
    assert all(m["reason"] for m in outcome["missed"]), outcome
    assert outcome["cups_on"] + len(outcome["missed"]) == 4


def test_the_teats_jumping_15_mm_mid_rise_abort_the_job_which_retracts_clear_of_the_legs(console):
    return_cups_to_stand(console.services.lab)
    assert call(console, "POST", "/api/v1/cows/JUMP-1/arrive").status_code == 200
    tips = np.array(call(console, "GET", "/api/v1/sim/truth", "viewer").json()["tips_mm"])
    assert call(console, "PUT", "/api/v1/sim/teats", body={"tips_mm": tips.tolist()}).status_code == 200  # the rig
    _select_on_a_new_pair(console, "JUMP-1", seed=11)
    job_id = _apply(console)
    _wait_rise(console, job_id)
    sampler = EffectorSampler(console.services.lab)
    jumped = call(console, "PUT", "/api/v1/sim/teats", body={"tips_mm": (tips + [15.0, 0.0, 0.0]).tolist()})
    assert jumped.status_code == 200, jumped.text
    try:
        job = wait_for(lambda: (j := _job(console, job_id))["state"] in FINAL and j, timeout_s=120.0,
                       what="the job's end", poll_s=0.1)
    finally:
        samples = sampler.stop()
    assert job["state"] == "aborted", (job["state"], job.get("reason"))
    # No camera sees a tip once its cup is under it (the floor pair loses them from the positioning on),
    # so what catches a jump mid-rise is the cups' sensors: all four missed together at the top, and the
    # job aborts instead of retrying around the stale estimate. A jump the tracker saw first would stop
    # it on the teat-movement abort ("moved … from where the plan put its cup") — either is right.
    assert "moved" in job["reason"], job["reason"]
    assert "missed together" in job["reason"] or "from where the plan put its cup" in job["reason"], job["reason"]
    assert job["outcome"]["cups_on"] == 0, job["outcome"]
    assert job["retracted"] is True, job
    assert samples, "no effector sample"
    assert _legs_band_excess_mm(console, job, samples) <= 0.0
    _assert_every_cup_accounted_for(job)


def test_the_cow_moving_mid_rise_aborts_the_job_on_the_cow_movement_input(console):
    return_cups_to_stand(console.services.lab)
    assert call(console, "POST", "/api/v1/sim/cow", body={"seed": 21}).status_code == 200
    assert call(console, "POST", "/api/v1/cows/STEP-21/arrive").status_code == 200
    refused = call(console, "POST", "/api/v1/sim/cow/movement", body={"displacement_mm": [0, 0, 500]})
    assert refused.status_code == 422 and "displacement_mm" in refused.text
    _select_on_a_new_pair(console, "STEP-21", seed=21)
    job_id = _apply(console)
    _wait_rise(console, job_id)
    # a small step (under the teat-movement threshold): what stops the job is the sensor, not the tracker
    moved = call(console, "POST", "/api/v1/sim/cow/movement",
                  body={"kind": "step", "displacement_mm": [3.0, 0.0, 0.0], "duration_s": 0.5})
    assert moved.status_code == 200, moved.text
    job = wait_for(lambda: (j := _job(console, job_id))["state"] in FINAL and j, timeout_s=120.0,
                   what="the job's end", poll_s=0.1)
    assert job["state"] == "aborted", (job["state"], job.get("reason"))
    assert "cow moved" in job["reason"] and "cow_movement" in job["reason"], job["reason"]
    assert job["retracted"] is True, job
    _assert_every_cup_accounted_for(job)


def test_a_movement_needs_a_cow_in_the_stall(console):
    tips = call(console, "GET", "/api/v1/sim/truth", "viewer").json()["tips_mm"]
    assert call(console, "PUT", "/api/v1/sim/teats", body={"tips_mm": tips}).status_code == 200  # the rig
    refused = call(console, "POST", "/api/v1/sim/cow/movement", body={"displacement_mm": [3, 0, 0]})
    assert refused.status_code == 409 and "no cow in the stall" in refused.text


def test_a_cow_swaying_3_mm_gets_her_cups_with_the_arms_following_her_tracked_tips(console):
    """Herd cow 15 sways 2.2 mm (x) and 2.4 mm (y) over 4.8 and 3.3 s: the udder is 3 mm from where the
    clicks saw it within a second. The cups go on because the arms follow the live tracker's tips and its
    fitted sway carries them across the rise, when no camera sees a tip (the job's record says so)."""
    return_cups_to_stand(console.services.lab)
    assert call(console, "POST", "/api/v1/sim/cow", body={"seed": 15}).status_code == 200
    assert call(console, "POST", "/api/v1/cows/SWAY-15/arrive").status_code == 200
    _select_on_a_new_pair(console, "SWAY-15", seed=15)
    job_id = _apply(console)
    job = wait_for(lambda: (j := _job(console, job_id))["state"] in FINAL and j, timeout_s=120.0,
                   what="the job's end", poll_s=0.1)
    _assert_every_cup_accounted_for(job)
    assert job["state"] == "done" and job["outcome"]["cups_on"] == 4, (job["state"], job.get("reason"), job["outcome"])
    follow = job["planned"]["arm_follow"]
    assert all(follow["updates"].get(drive, 0) > 0 for drive in ("linear", "servo1", "servo2", "servo3", "servo4")), follow
    watch = job["planned"]["teat_watch"]
    assert watch["aim"] == "measured" and watch["reads"] > 10, watch
    assert watch["sway"] is not None and watch["sway"]["axes"], watch["sway"]  # the sway fitted, axes named
