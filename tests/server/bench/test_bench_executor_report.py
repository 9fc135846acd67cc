"""The executor bench's honesty about cows it cannot click and about why cups were lost
(server/bench/bench_executor.py: `_tips_out_of_view`, `_clicked_tips`, `_attach_figures`, `_miss_causes`).

The lab is built on a ManualClock and never connected: only its world, software calibration and
effector constants are used (no twins, no ptys), so these run in a fraction of a second."""

import numpy as np
import pytest

from core.planning.limits import MotionLimits
from core.teat_pattern import TeatPattern
from drivers.lab import build_lab
from drivers.sim.clock import ManualClock
from server.bench import bench_executor as B

OUT_OF_VIEW_COW = 78  # the 200-cow run's cow 78 (seed 0): right[0] at v ≈ −10 px
IN_VIEW_COW = 0


@pytest.fixture(scope="module")
def lab():
    lab = build_lab(clock=ManualClock(0.0), seed=0)
    yield lab
    lab.close()


def test_a_tip_outside_a_floor_camera_image_is_named_and_placed_from_her_stored_pattern(lab):
    limits = MotionLimits.from_mapping(lab.motion_table)
    lab.world.new_cow(OUT_OF_VIEW_COW)
    outside = B._tips_out_of_view(lab.world, 0.0)  # noqa: SLF001
    assert outside and outside[0].startswith("right[0] at ("), outside
    assert B._unseen_teats({"out_of_view": outside}) == [0, 2]  # noqa: SLF001 - her rear teats, above the image
    tips, why = B._clicked_tips(lab, limits, np.random.default_rng(0), 0.0, OUT_OF_VIEW_COW)  # noqa: SLF001
    assert why is None and tips.shape == (4, 3)
    # the rear teats placed from the pattern: within a few mm of the truth (1 px clicks on the
    # other six points, a pattern from 20 milkings; a triangulated teat's own error is up to ~5 mm)
    error = np.linalg.norm(tips - lab.world.true_tips_robot(0.0), axis=1)
    assert np.all(error[[0, 2]] < 3.0), error
    lab.world.new_cow(IN_VIEW_COW)
    assert B._tips_out_of_view(lab.world, 0.0) == []  # noqa: SLF001
    tips, why = B._clicked_tips(lab, limits, np.random.default_rng(0), 0.0)  # noqa: SLF001
    assert why is None and tips.shape == (4, 3)


def test_the_stored_pattern_is_close_to_her_true_one(lab):
    lab.world.new_cow(OUT_OF_VIEW_COW)
    pattern = B._stored_pattern(lab, np.random.default_rng(3))  # noqa: SLF001
    truth = TeatPattern.from_tips(lab.world.true_tips_robot(0.0))
    error = np.linalg.norm(pattern.points_mm - truth.points_mm, axis=1)
    assert 0.05 < float(error.max()) < 2.0, error  # the stored estimates' own error: small, never zero


def _cups(states):
    return [{"cup": n + 1, "state": s} for n, s in enumerate(states)]


def _error(miss_xy, after_mm):
    return {"capture_miss_mm": float(np.hypot(*miss_xy)), "capture_miss_xy_mm": list(miss_xy),
            "capture_max_after_mm": after_mm, "horizontal_mm": 1.0, "dx_mm": miss_xy[0], "dy_mm": miss_xy[1]}


def _follow(servo_ms, **link_ms):
    link = {"linear": 25.0, **{f"servo{n}": servo_ms for n in range(1, 5)}, **link_ms}
    return {"updates": {k: 10 for k in link}, "span_s": 2.0, "link_ms": link, "lead_ms_mean": 120.0}


def _done(cow, states, errors, click, **extra):
    record = {"cow": cow, "schedule": "overlapped", "state": "done", "cups": _cups(states), "errors": errors,
              "click_error_mm": click, "out_of_view": [], "sway_speed_rise_mm_s": 2.0, "rise_overrun_s": 0.0,
              "sudden_movement": False, "arm_follow": _follow(servo_ms=40.0)}
    record.update(extra)
    return record


def test_attach_success_is_given_over_all_cows_and_over_the_cows_the_operator_could_click():
    ok = [_error((1.0, 0.0), 1.5)] * 4
    hidden = {"cow": 78, "schedule": "overlapped", "state": "refused", "cups": _cups(["held"] * 4),
              "reasons": ["the clicked pixels could not be triangulated: right[0]: pixel outside"],
              "out_of_view": ["right[0] at (495, -10) px of 1360×1024"]}
    records = {"overlapped": [hidden, _done(1, ["attached"] * 4, ok, [[0.0, 0.0, 0.0]] * 4)], "sequential": []}
    figures = {f.name: f for f in B._attach_figures(records, {})}  # noqa: SLF001
    assert figures["attach_success"].value == pytest.approx(50.0) and figures["attach_success"].samples == 8
    assert figures["attach_success_clickable"].value == pytest.approx(100.0)
    assert figures["attach_success_clickable"].samples == 4
    assert figures["cows_out_of_view"].value == 1.0
    assert figures["cows_out_of_view"].extra["jobs"][0]["outside"] == hidden["out_of_view"]


def test_each_cup_not_attached_gets_one_cause():
    ok = _error((1.0, 0.0), 1.5)
    click = [[0.0, 0.0, 0.0]] * 4
    rows = [
        {"cow": 78, "schedule": "sequential", "state": "refused", "cups": _cups(["on_stand"] * 4),
         "reasons": ["the clicked pixels could not be triangulated: …"], "out_of_view": ["left[1] at (3, 1029) px"]},
        # teat 4 lost at the crossing, the click 4.6 mm off in depth (x) and the rest 1 mm
        _done(1, ["attached"] * 3 + ["dropped"], [ok] * 3 + [_error((-5.6, 1.0), 5.8)],
              click[:3] + [[-4.6, 1.0, 0.0]]),
        # teat 2 lost at the crossing with a good click, its servo's commands 0.4 s each
        _done(2, ["attached", "dropped", "attached", "attached"], [ok, _error((5.0, 1.5), 5.3), ok, ok], click,
              arm_follow=_follow(servo_ms=40.0, servo2=400.0)),
        # teat 1 within 5 mm at the crossing, dragged off in the insertion while the udder swayed fast
        _done(3, ["dropped"] + ["attached"] * 3, [_error((4.0, 1.0), 5.4), ok, ok, ok], click,
              sway_speed_rise_mm_s=6.5),
    ]
    causes = B._miss_causes(rows)  # noqa: SLF001
    assert [c["cause"] for c in causes] == ["out of the floor cameras' view"] * 4 + [
        "click error", "late commands under load", "fast sway"]
    assert [c.get("where") for c in causes[4:]] == ["at the crossing", "at the crossing", "in the insertion"]
    assert causes[4]["teat"] == 4 and causes[4]["click_error_mm"] > causes[4]["rest_mm"]
    figures = {f.name: f for f in B._miss_figures({"overlapped": rows, "sequential": []})}  # noqa: SLF001
    assert figures["cups_not_attached_in_jobs_run"].value == 3.0
    assert figures["cups_not_attached_in_jobs_run"].extra["by_teat"] == {"teat1": 1, "teat2": 1, "teat3": 0, "teat4": 1}
    assert figures["cups_not_attached_out_of_the_floor_cameras_view"].value == 4.0


def test_the_retry_figures_count_the_first_rise_the_recovered_and_the_collateral_cups():
    retried = _done(1, ["attached", "attached", "attached", "dropped"], [], [[0.0] * 3] * 4,
                    reattach={"first_missed_cups": [2], "attempts": [{"attempt": 1}, {"attempt": 2}]})
    clean = _done(2, ["attached"] * 4, [], [[0.0] * 3] * 4)                     # all on at the first top
    no_retry = _done(3, ["attached", "dropped", "attached", "attached"], [], [[0.0] * 3] * 4)  # retries off
    figures = {f.name: f for f in B._reattach_figures([retried, clean, no_retry])}  # noqa: SLF001
    assert figures["attach_success_first_rise"].value == pytest.approx(100.0 * 10 / 12)  # cup 2 of job 1, cup 2 of job 3
    assert figures["reattach_jobs"].value == 1 and figures["reattach_jobs"].extra["attempts"] == [2]
    assert figures["reattach_cups_recovered"].value == 1   # cup 2 went on at a retry
    assert figures["reattach_cups_lost"].value == 1        # cup 4 was on, pulled off by the retry, not on again
