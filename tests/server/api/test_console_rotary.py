"""A console on a rotary parlour (issue 15 item 3): `[platform] kind = "rotary"`, the platform's ω read from
its encoder through the robot controller, the stall predicted from it, the application run with the
controller tracking the platform (TRACK ON), the live tracker in the platform's frame. A real console
(twins on ptys, rendered cameras); the simulated carousel turns at 0.1 m/s. The world's truth
(`/api/v1/sim/*`) brings the cow and gives the test its clicks, never a decision."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.config_files import config_dir
from tests.server.api.conftest import call, start_console
from tests.waiting import wait_for

FINAL = ("done", "aborted", "fault", "estopped")
RADIUS_MM = 8000.0
STALL_SPEED_MM_S = 100.0
STALL_ORIGIN_XY_MM = (1660.0, 57.0)   # config/world.toml [world.cow] stall_origin_mm


def rotary_config(folder: Path) -> Path:
    """The shipped config with the carousel turning and the console told it is a rotary parlour."""
    shipped = config_dir()
    world = (shipped / "world.toml").read_text()
    world = world.replace("carousel_radius_mm = 0.0", f"carousel_radius_mm = {RADIUS_MM}")
    world = world.replace("carousel_omega_rad_s = 0.0", f"carousel_omega_rad_s = {STALL_SPEED_MM_S / RADIUS_MM}")
    assert str(RADIUS_MM) in world, "config/world.toml no longer has the carousel keys this test sets"
    (folder / "world.toml").write_text(world)
    motion = (shipped / "motion.toml").read_text().replace("follow_stall = false", "follow_stall = true")
    (folder / "motion.toml").write_text(motion)
    lab = (shipped / "default.toml").read_text()
    for old, new in [('world_file = "world.toml"', f'world_file = "{folder / "world.toml"}"'),
                     ('file = "motion.toml"', f'file = "{folder / "motion.toml"}"'),
                     ('kind = "static"', 'kind = "rotary"\ncentre_robot_mm = '
                                         f'[{STALL_ORIGIN_XY_MM[0] + RADIUS_MM}, {STALL_ORIGIN_XY_MM[1]}]')]:
        assert old in lab, f"config/default.toml no longer has {old!r}"
        lab = lab.replace(old, new)
    path = folder / "rotary.toml"
    path.write_text(lab)
    return path


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    config = rotary_config(tmp_path_factory.mktemp("rotary-config"))
    console, client = start_console(tmp_path_factory, config=config, camera_min_period_s=0.1)
    try:
        yield console
    finally:
        client.__exit__(None, None, None)


def _bring_in_cow(console, seed: int) -> dict:
    cow = call(console, "POST", "/api/v1/sim/cow", body={"seed": seed, "upstream_mm": 85.0}).json()
    assert cow["carousel"]["stall_speed_mm_s"] == pytest.approx(STALL_SPEED_MM_S, rel=1e-6)
    arrived = call(console, "POST", f"/api/v1/cows/R-{seed}/arrive", body={"hock_width_mm": cow["hock_width_mm"]})
    assert arrived.status_code == 200, arrived.text
    return cow


def _select_in_view(console, seed: int) -> dict:
    """0.5 px clicks on the true tips of the first new pair with all four tips in both images."""
    before = console.frame_id()

    def pair_in_view():
        frame_id = console.frame_id()
        if frame_id <= before:
            return None
        truth = call(console, "GET", f"/api/v1/sim/projections?frame_id={frame_id}", "viewer").json()
        pixels = [np.asarray(truth[side], float) for side in ("left", "right")]
        inside = all(np.all(np.isfinite(p)) and p.min() > 10 and p[:, 0].max() < 1350 and p[:, 1].max() < 1014
                     for p in pixels)
        return inside and truth
    truth = wait_for(pair_in_view, timeout_s=30.0, what="a pair with the stall's four tips in both images", poll_s=0.05)
    rng = np.random.default_rng(seed)
    body = {"frame_id": truth["frame_id"], "snap": False,
            "left": (np.array(truth["left"]) + rng.normal(0.0, 0.5, (4, 2))).tolist(),
            "right": (np.array(truth["right"]) + rng.normal(0.0, 0.5, (4, 2))).tolist()}
    selected = call(console, "POST", "/api/v1/selection", body=body)
    assert selected.status_code == 200, selected.text
    return selected.json()


def test_the_console_knows_its_platform_and_reads_the_encoder(console):
    platform = call(console, "GET", "/api/v1/state", "viewer").json()["platform"]
    assert platform["kind"] == "rotary"
    assert platform["centre_robot_mm"] == [STALL_ORIGIN_XY_MM[0] + RADIUS_MM, STALL_ORIGIN_XY_MM[1]]
    _bring_in_cow(console, 1)  # the simulated encoder reads the turning stall's carousel
    model = console.services.platform.read()  # what Apply reads: the controller's ENCODER reply
    assert model.omega_rad_s == pytest.approx(STALL_SPEED_MM_S / RADIUS_MM, rel=1e-6)


def test_apply_after_the_selection_says_how_much_earlier_the_cups_must_be_ready(console):
    """At 0.1 m/s a retrieval started once the stall is in view cannot catch it inside the workspace:
    refused with the planner's reason (nothing moved), which names the way out."""
    _ready_to_apply(console)
    _bring_in_cow(console, 1)
    _select_in_view(console, 1)
    refused = call(console, "POST", "/api/v1/apply")
    assert refused.status_code == 422, refused.text
    detail = refused.json()["detail"]
    assert "conveyor" in detail and "earlier" in detail, detail


def test_cups_retrieved_ahead_go_on_the_passing_stall_with_the_controller_tracking_it(console):
    _ready_to_apply(console)
    ahead = call(console, "POST", "/api/v1/apply", body={"wait_for_selection": True})
    assert ahead.status_code == 202, ahead.text
    job_id = ahead.json()["job_id"]
    assert ahead.json()["waiting_for_selection"] is True
    wait_for(lambda: call(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json()["state"] == "waiting_for_teats",
             timeout_s=90.0, what="the cups retrieved, the job waiting for teats", poll_s=0.1)
    _bring_in_cow(console, 1)
    selection = _select_in_view(console, 1)
    handed = selection["job"]
    assert handed["job_id"] == job_id and handed["accepted"] is True, handed
    assert handed["platform"]["stall_speed_mm_s"] == pytest.approx(STALL_SPEED_MM_S, rel=0.01)
    assert handed["platform"]["hock_width_mm"] is not None  # her record's band between the legs
    job = wait_for(lambda: (j := call(console, "GET", f"/api/v1/jobs/{job_id}", "viewer").json())["state"] in FINAL
                   and j, timeout_s=120.0, what="the rotary job to end", poll_s=0.2)
    planned = job["planned"]
    assert planned.get("conveyor_t_on_s") is not None, planned   # the controller tracked the platform
    assert abs(planned["conveyor_t_on_late_s"]) < 1.0
    outcome, cups = job["outcome"], job["cups"]
    assert outcome["cups"] == 4 and outcome["cups_on"] == sum(c["state"] == "attached" for c in cups)
    assert outcome["cups_on"] + len(outcome["missed"]) == 4 and all(m["reason"] for m in outcome["missed"])
    assert job["state"] == "done" or job["reason"], job  # an abort says why
    assert call(console, "GET", "/api/v1/state", "viewer").json()["platform"]["encoder_reads"] >= 2


def _ready_to_apply(console) -> None:
    """A job before may have ended latched (a fault on a loaded host): reset, then wait for the lab."""
    if call(console, "GET", "/api/v1/state", "viewer").json()["estop"].get("latched"):
        assert call(console, "POST", "/api/v1/reset").status_code == 200
    wait_for(lambda: (s := call(console, "GET", "/api/v1/state", "viewer").json())["bringup"].get("state") != "running"
             and not s.get("apply_blockers") and not s["estop"].get("latched"), timeout_s=120.0,
             what="the lab ready to apply", poll_s=0.2)


def test_an_unreadable_encoder_refuses_apply_naming_the_device(console):
    _ready_to_apply(console)
    robot_physics = console.services.lab.twins["robot"].physics
    world = console.services.lab.world
    _bring_in_cow(console, 2)
    _select_in_view(console, 2)
    robot_physics.attach_platform_encoder(None)
    try:
        refused = call(console, "POST", "/api/v1/apply")
    finally:
        robot_physics.attach_platform_encoder(world.platform_angle_rad)
    assert refused.status_code == 503, refused.text
    assert "robot" in refused.json()["detail"] and "encoder" in refused.json()["detail"]
