"""Each experiment end to end on a tiny configuration: files, JSON keys with the thesis's values,
and numbers that respond to their inputs (a worse error model gives worse numbers).
components, pixel, kalman, misid run with seed 1; accuracy, approach, rotary with seed 2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from server.experiments.framework import ExperimentContext, discover_experiments, run_experiment
from server.experiments.rotary import schedule_stalls
from server.experiments.thesis_numbers import load_thesis_numbers

EXPERIMENTS = discover_experiments()
NUMBERS = load_thesis_numbers()


def _run(name, tmp_path, *, seed=1, **params):
    out = tmp_path / name
    report = run_experiment(EXPERIMENTS[name], ExperimentContext(seed=seed, out_dir=out, quick=True, params=params))
    return report, json.loads((out / "summary.json").read_text()), out


def _check_structure(summary, out, *, csv, png):
    assert (out / "report.md").exists()
    for name in [*csv, *png]:
        assert (out / name).stat().st_size > 0, name
    assert summary["comparisons"]
    for key, entry in summary["comparisons"].items():
        assert {"ours", "thesis", "difference", "source", "unit"} <= set(entry), key
        assert entry["ours"] is not None, key
        assert entry["difference"] == pytest.approx(entry["ours"] - entry["thesis"], abs=1e-5), key


def test_components_reports_tables_5_1_to_5_4_and_a_worse_twin_gives_worse_figures(tmp_path):
    small = dict(linear_steps=6, backlash_pairs=1, robot_points=4)
    report, summary, out = _run("components", tmp_path, **small)
    _check_structure(summary, out, csv=["linear_errors.csv", "revolute_errors.csv", "backlash.csv",
                                         "robot_errors.csv"], png=["fig_5_1_robot_errors.png"])
    c = summary["comparisons"]
    assert c["linear_4.mean_error_mm"]["thesis"] == 0.513
    assert c["revolute_3.sigma_deg"]["thesis"] == 2.568
    assert c["revolute_2.backlash_deg"]["thesis"] == 1.55
    assert c["robot.y.sigma_mm"]["thesis"] == 0.186
    assert c["linear_1.sigma_mm"]["source"] == "Table 5.1"
    # the thesis's own error models: the means land near the thesis's
    assert abs(c["linear_4.mean_error_mm"]["difference"]) < 0.3
    assert abs(c["revolute_3.mean_error_deg"]["difference"]) < 1.0
    for n in range(1, 5):
        assert abs(c[f"revolute_{n}.backlash_deg"]["difference"]) < 0.5
    worse = run_experiment(EXPERIMENTS["components"],
                           ExperimentContext(seed=1, quick=True, params={**small, "error_scale": 4.0})).summary()
    w = worse["comparisons"]
    for family in ("linear_{}.sigma_mm", "revolute_{}.sigma_deg"):
        base = np.mean([c[family.format(n)]["ours"] for n in range(1, 5)])
        assert np.mean([w[family.format(n)]["ours"] for n in range(1, 5)]) > 2.0 * base
    assert np.mean([w[f"robot.{a}.sigma_mm"]["ours"] for a in "xyz"]) > \
        1.5 * np.mean([c[f"robot.{a}.sigma_mm"]["ours"] for a in "xyz"])


def test_pixel_reports_fig_5_4_and_scales_with_the_shift(tmp_path):
    report, summary, out = _run("pixel", tmp_path)
    _check_structure(summary, out, csv=["pixel_shift.csv"], png=["fig_5_4_pixel_errors.png"])
    one = summary["comparisons"]["x_shift.dz_mean_mm"]
    assert one["thesis"] == NUMBERS.value("fig_5_4.x_shift_dz").value
    assert 0.5 < one["ours"] < 2.0          # "almost a millimetre"
    assert summary["comparisons"]["x_shift.dy_max_abs_mm"]["ours"] < 0.1
    two = run_experiment(EXPERIMENTS["pixel"], ExperimentContext(seed=1, params={"shift_px": 2.0})).summary()
    assert two["comparisons"]["x_shift.dz_mean_mm"]["ours"] == pytest.approx(2 * one["ours"], rel=0.1)


def test_kalman_reports_table_5_8_and_noisier_clicks_give_worse_figures(tmp_path):
    report, summary, out = _run("kalman", tmp_path, runs=2, method="midpoint")
    _check_structure(summary, out, csv=["six_step.csv", "twenty_one_step.csv", "hundred_one_step.csv"],
                     png=["fig_5_10_six_steps.png", "fig_5_11_twenty_one_steps.png", "fig_5_12_hundred_steps.png"])
    c = summary["comparisons"]
    assert c["kalman_ii.teat_1.x.sigma_mm"]["thesis"] == 0.36
    assert len([k for k in c if k.startswith("measurement.")]) == 12
    # the filters reduce the error, as in the thesis
    for name in ("kalman_i", "kalman_ii", "kalman_iii"):
        assert summary["values"][f"{name}_reduction_mean"] > 1.0
    # the lab's filter is the thesis's own §4.4.2 matrices: their run-in gives eq. 4.19 and Table 4.1
    for key in ("run_in_gain_100_steps.position", "run_in_gain_1000_steps.position", "run_in_gain_1000_steps.velocity"):
        assert c[key]["ours"] == pytest.approx(c[key]["thesis"], rel=0.02), key
    for key in ("kalman_i.teat_1.y.overshoot_end_step", "kalman_i.teat_1.y.overshoot_end_step_diagonal_q",
                "kalman_i.teat_1.y.overshoot_end_step_vs_low_end", "vs_truth.kalman_i.teat_1.y.sigma_mm",
                "with_hole_play.kalman_ii.teat_4.z.sigma_mm"):
        assert key in c, key
    values = summary["values"]
    # the probe's play in the hole shows on y, where the vision error is smallest (Table 5.8's y rows)
    scan = values["hole_play_scan_y_sigma_mean_mm"]
    assert scan["0.5"]["measurement"] > scan["0"]["measurement"] and scan["0.5"]["kalman_i"] > 2 * scan["0"]["kalman_i"]
    # Table 5.8's statistic is σ over the last 40 steps with N − 1 (Matlab's std)
    rows = (out / "hundred_one_step.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    table = np.array([[float(x) for x in r.split(",")[3:]] for r in rows[1:] if r.split(",")[1:3] == ["1", "y"]])
    col = {name: table[:, header.index(name) - 3] for name in ("microscribe_mm", "kalman_ii")}
    error = col["kalman_ii"][-40:] - col["microscribe_mm"][-40:]       # the CSV rounds; N − 1 vs N is 1.3 %
    assert c["kalman_ii.teat_1.y.sigma_mm"]["ours"] == pytest.approx(np.std(error, ddof=1), rel=3e-3)
    assert c["kalman_ii.teat_1.y.sigma_mm"]["ours"] != pytest.approx(np.std(error), rel=3e-3)
    runs21 = values["twenty_one_step_runs"]
    assert runs21["runs"] == 2 and 0 <= runs21["steady_beats_time_variant_vs_truth"]["mean"] <= 12
    six = values["six_step_mean_abs_error_mm"]
    assert set(six) == {"measurement", "thesis_lab", "thesis_offline_p0", "ours"}
    assert six["ours"][-1] < six["measurement"][-1]                      # ours settles within six steps
    assert six["thesis_offline_p0"][-1] > six["thesis_lab"][-1]          # the offline P0 drifts on 3 mm moves
    assert 0.0 < values["twenty_one_step_thesis_lab_fixed_gain_pole_radius"] < 1.0
    noisy_summary = run_experiment(EXPERIMENTS["kalman"], ExperimentContext(
        seed=1, params={"runs": 2, "overshoot_runs": 2, "click_sigma_px": 2.0, "method": "midpoint"})).summary()
    noisy = noisy_summary["comparisons"]
    for name in ("measurement", "kalman_i"):
        ours = np.mean([c[k]["ours"] for k in c if k.startswith(name + ".") and k.endswith(".sigma_mm")])
        worse = np.mean([noisy[k]["ours"] for k in noisy if k.startswith(name + ".") and k.endswith(".sigma_mm")])
        assert worse > 2.0 * ours, name
    for name in ("measurement", "thesis_lab", "ours"):       # the six- and 21-step tests respond too
        assert np.mean(noisy_summary["values"]["six_step_mean_abs_error_mm"][name]) > 2.0 * np.mean(six[name]), name
    lab = "time-variant (i), thesis lab"
    assert np.mean(noisy_summary["values"]["twenty_one_step_rms_last10_mm"][lab]) > \
        2.0 * np.mean(values["twenty_one_step_rms_last10_mm"][lab])


def test_misid_reports_fig_5_14_and_noisier_clicks_give_worse_repairs(tmp_path):
    report, summary, out = _run("misid", tmp_path, tests=8, click_sigma_px=0.3)
    _check_structure(summary, out, csv=["tests.csv"], png=["fig_5_14_misid.png"])
    c = summary["comparisons"]
    assert c["twenty.four_point_max_mm"]["thesis"] == 220.0
    assert c["twenty.four_point_beats_three_point_per_20"]["thesis"] == 2
    values = summary["values"]["twenty"]
    assert values["tests"] == 8
    assert values["median_mm"]["misidentified"] > 20.0       # the doorframe corner is far from any teat
    assert values["median_mm"]["ours"] < 5.0
    noisy = run_experiment(EXPERIMENTS["misid"],
                           ExperimentContext(seed=1, params={"tests": 8, "click_sigma_px": 3.0})).summary()
    # the four-point diagnosis is counted on the same tests
    assert 0 <= values["four_point_exact_points_reflections"] <= 8
    assert values["four_point_over_mm"]["5"] >= values["four_point_over_mm"]["100"]
    assert {"four_point_reflection_corrected_unusable", "four_point_thesis_sim_50mm_unusable", "side_flipped"} <= set(values)
    lines = (out / "tests.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 8 and "four_point_exact_points_mm" in lines[0]
    noisy = run_experiment(EXPERIMENTS["misid"],
                           ExperimentContext(seed=1, params={"tests": 8, "click_sigma_px": 3.0})).summary()
    worse = noisy["values"]["twenty"]
    assert worse["median_mm"]["three_point"] > values["median_mm"]["three_point"]
    assert worse["median_mm"]["ours"] > values["median_mm"]["ours"]
    assert worse["median_mm"]["four_point"] > values["median_mm"]["four_point"]


def test_misid_long_variant_runs_its_trials(tmp_path):
    summary = run_experiment(EXPERIMENTS["misid"], ExperimentContext(seed=2, params={"tests": 4, "trials": 8})).summary()
    assert summary["values"]["long"]["tests"] == 8
    assert "long.four_point_max_mm" in summary["comparisons"]


def test_accuracy_reports_tables_5_5_5_6_6_1_and_worse_clicks_give_worse_vision(tmp_path):
    tiny = dict(configurations=2, measurements=2, measure_components=False)
    report, summary, out = _run("accuracy", tmp_path, seed=2, **tiny)
    _check_structure(summary, out, csv=["vision_errors.csv", "positioning_errors.csv"],
                     png=["fig_5_5_positioning_x_teat1.png", "fig_5_6_vision_errors_in_order.png",
                          "fig_5_7_vision_errors_vs_position.png"])
    c = summary["comparisons"]
    assert c["teat_4.y.mean_mm"]["thesis"] == -3.44 and c["teat_4.y.mean_mm"]["source"] == "Table 5.5"
    assert c["teat_2.x.sigma_mm.corrected"]["thesis"] == 1.235
    assert c["vision.z.sigma_mm"]["thesis"] == 1.171 and c["vision.z.sigma_mm"]["source"] == "Table 5.6"
    assert c["propagated.teat_3.x.two_sigma_mm"]["thesis"] == 5.88
    # the twins carry the thesis's component σ's, so eq. 6.3 from them lands on Table 6.1's totals
    for n in range(1, 5):
        for a in "xy":
            entry = c[f"propagated.teat_{n}.{a}.two_sigma_mm"]
            assert abs(entry["difference"]) < 0.1 * entry["thesis"] + 0.05
    values = summary["values"]
    assert values["vision_points"] == 2 * 2 * 4 and values["positioning_points"] == 2 * 4
    # every cup, corrected, lands within the 5 mm capture radius of §1.5.5
    assert values["positioning_within_goal"]["corrected"] == 1.0
    lines = (out / "vision_errors.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 16

    worse = run_experiment(EXPERIMENTS["accuracy"],
                           ExperimentContext(seed=2, quick=True, params={**tiny, "click_sigma_px": 5.0})).summary()
    base_sigma = np.mean([c[f"vision.{a}.sigma_mm"]["ours"] for a in "xyz"])
    worse_sigma = np.mean([worse["comparisons"][f"vision.{a}.sigma_mm"]["ours"] for a in "xyz"])
    assert worse_sigma > 2.0 * base_sigma


def test_approach_reports_fig_5_8_and_worse_clicks_give_worse_errors(tmp_path):
    tiny = dict(tests=2, steps=3)
    report, summary, out = _run("approach", tmp_path, seed=2, **tiny)
    _check_structure(summary, out, csv=["approach_errors.csv"], png=["fig_5_8_approach_errors.png"])
    c = summary["comparisons"]
    assert [c[f"teat_{n}.best_x_step"]["thesis"] for n in range(1, 5)] == [3, 4, 4, 5]
    assert c["steps"]["source"] == "Fig. 5.8" and c["steps"]["ours"] == 3
    depth = summary["values"]["mean_depth_mm"]
    assert depth[0] > depth[-1] + 300.0          # it really approaches
    assert depth[0] > 1000.0
    errors = np.array(summary["values"]["mean_abs_error_mm"])
    assert errors.shape == (3, 4, 3)

    worse = run_experiment(EXPERIMENTS["approach"],
                           ExperimentContext(seed=2, quick=True, params={**tiny, "click_sigma_px": 5.0})).summary()
    assert np.mean(worse["values"]["mean_abs_error_mm"]) > 2.0 * np.mean(errors)


def test_schedule_takes_every_stall_when_fast_and_skips_when_slow():
    taken, busy = schedule_stalls([5.0, 5.0, 5.0], 9.0)
    assert taken == [0, 1, 2] and busy == pytest.approx(23.0)
    taken, _ = schedule_stalls([20.0, 20.0, 20.0], 9.0)
    assert taken == [0, 3, 6]


def test_rotary_reports_throughput_beside_the_thesis_context(tmp_path):
    report, summary, out = _run("rotary", tmp_path, seed=2, cows=1, speed_mm_s=25.0, clock_speed=20.0)
    _check_structure(summary, out, csv=["rotary_cows.csv"], png=["rotary_cycle_times.png"])
    c = summary["comparisons"]
    assert c["cows_per_hour"]["thesis"] == 300 and c["cows_per_hour"]["source"] == "§1.1"
    assert c["cows_per_hour_vs_amr"]["thesis"] == 90
    assert c["cycle_median_s"]["thesis"] == 60
    values = summary["values"]
    assert values["speed_used_mm_s"] <= 25.0
    assert values["cows"] == 1 and len(values["cycle_s"]) == 1 and values["cycle_s"][0] > 0
    assert values["stall_interval_s"] == pytest.approx(40 * 900.0 / values["speed_used_mm_s"] / 40, rel=1e-6)
    # attach success is over the cows the cameras saw; the others are counted apart
    assert values["cows_not_seen"] + sum(s != "not_seen" for s in values["states"]) == values["cows"]
    success = values["attach_success"]
    assert math.isnan(success) if values["cows_not_seen"] == values["cows"] else 0.0 <= success <= 1.0
