"""§5.6 Handling of misidentified teats (Fig. 5.14; discussed §6.6).

As the thesis: the rig's teats set to twenty arbitrary configurations, measured by the
Microscribe (the definitive pattern) and by the floor cameras. In the left image the four teats
are picked correctly; in the right image one teat — cycled 1, 2, 3, 4, 1, … — is replaced by the
upper corner of the doorframe on the lab's back wall (drivers/sim/scene.py's LabLayout), projected
through the true right camera; the pick is triangulated by the console's pipeline
(`server.estimation.estimate_selection`). Then the misidentified point is repaired three ways:
the thesis's four-point orthogonalisation (§4.6.3.1, 100 iterations) and three-point mapping
(§4.6.3.2), both after the eq. 4.29 detection, and our `check_against_pattern` (level fit with its
tilt prior, relabelling, a χ² test). The error of each is the 3-D distance of teat k's result from
the true tip.

`--long` (params `trials`): 1000 seeded configurations instead of twenty (takes ~1 min).
"""

from __future__ import annotations

import numpy as np

from core.frames import invert_transform, transform_points
from core.misid import check_against_pattern, detect_by_distances, four_point_orthogonalisation, three_point_mapping
from core.teat_pattern import TeatPattern
from server.estimation import estimate_selection
from server.experiments.framework import Experiment, ExperimentContext, Report, new_figure
from server.experiments.lab_session import open_lab

NAME = "misid"
LONG_TRIALS = 1000
USABLE_MM = 5.0


def doorframe_corners_robot(layout) -> np.ndarray:
    """(4, 3) candidate corners of the doorframe (robot frame): the opening's two upper corners on
    the frame's front face, then the frame's two outer upper corners."""
    x = layout.back_wall_x_mm - 30.0      # the frame stands 30 mm proud of the wall
    y0, y1 = layout.door_y_mm
    top = layout.door_top_z_mm
    return np.array([[x, y1, top], [x, y0, top], [x, y1 + 70.0, top + 70.0], [x, y0 - 70.0, top + 70.0]])


def doorframe_pixel_right(world, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(pixel (2,), corner (3,)): the first doorframe corner the right camera sees."""
    T_right = world.camera_poses(t_s)[1]
    camera = world.camera_model("right")
    for corner in doorframe_corners_robot(world.layout):
        p = transform_points(invert_transform(T_right), corner[None])
        if p[0, 2] <= 0:
            continue
        pixel = camera.project(p)
        if camera.contains_pixels(pixel)[0]:
            return pixel[0], corner
    raise ValueError("no corner of the doorframe is in the right camera's view; the misid test needs a background "
                     "point (check world.toml's floor camera pose)")


def _configuration(rng: np.random.Generator, base_tips: np.ndarray, height_mm: float = 10.0) -> np.ndarray:
    """An arbitrary teat configuration: each teat moved ±20 mm horizontally, ±height_mm vertically, the
    cluster shifted ±40 mm in y (the rig's universal joints and slider)."""
    tips = base_tips + rng.uniform([-20, -20, -height_mm], [20, 20, height_mm], (4, 3))
    tips[:, 1] += rng.uniform(-40, 40)
    return tips


def _one_test(lab, rng, base_tips, k: int, click_sigma_px: float, height_mm: float = 10.0) -> dict[str, float]:
    world = lab.world
    world.set_teats(_configuration(rng, base_tips, height_mm))
    t = lab.clock.now_s()
    truth = world.true_tips_robot(t)
    definitive = world.probe_tips(t)                       # the Microscribe: her pattern
    pattern = TeatPattern.from_tips(definitive)
    pixels = world.true_pixels(t)
    left = pixels["left"] + rng.normal(0, click_sigma_px, (4, 2))
    right = pixels["right"] + rng.normal(0, click_sigma_px, (4, 2))
    corner_px, _ = doorframe_pixel_right(world, t)
    right[k] = corner_px + rng.normal(0, click_sigma_px, 2)
    selection = estimate_selection(lab.rig, lab.effector, left, right, sigma_px=max(click_sigma_px, 0.1))
    measured = np.array([e.robot_mm for e in selection.teats])
    covs = np.array([e.covariance_robot_mm2 for e in selection.teats])

    # §5.6.1: the definitive positions are defined in a frame set up on the teats themselves.
    definitive_cow = pattern.points_mm
    detection = detect_by_distances(definitive_cow, measured)
    four = four_point_orthogonalisation(definitive_cow, measured, worst_index=detection.worst_index)
    three = three_point_mapping(definitive_cow, measured, worst_index=detection.worst_index)
    verdict = check_against_pattern(measured, pattern, measurement_cov_mm2=covs)
    ours = np.nan if verdict.tips_mm is None else float(np.linalg.norm(verdict.tips_mm[k] - truth[k]))
    others = [i for i in range(4) if i != k]
    # Why the four-point method fails here (§4.6.3.1 as printed): the same misidentified point with
    # exact good points and an exact pattern (only the method's own failure: reflections), the
    # reflection corrected, and the thesis's own simulated misidentification (+50 mm on one coordinate).
    exact_pattern = TeatPattern.from_tips(truth).points_mm
    exact = truth.copy()
    exact[k] = measured[k]
    four_exact = four_point_orthogonalisation(exact_pattern, exact, worst_index=k)
    four_corrected = four_point_orthogonalisation(definitive_cow, measured, worst_index=detection.worst_index,
                                                  correct_reflection=True)
    sim_rng = np.random.default_rng(int(1000 * abs(truth).sum()) % 2**32)   # own stream: the tests stay as they were
    sim = measured.copy()
    sim[k] = truth[k] + (measured[others] - truth[others]).std() * sim_rng.standard_normal(3)
    sim[k, int(sim_rng.integers(3))] += 50.0 * sim_rng.choice([-1.0, 1.0])
    sim_detection = detect_by_distances(definitive_cow, sim)
    four_sim = four_point_orthogonalisation(definitive_cow, sim, worst_index=sim_detection.worst_index)
    three_sim = three_point_mapping(definitive_cow, sim, worst_index=sim_detection.worst_index)
    return {
        "teat": k + 1,
        "misidentified_mm": float(np.linalg.norm(measured[k] - truth[k])),
        "four_point_mm": float(np.linalg.norm(four.repaired_mm[k] - truth[k])),
        "three_point_mm": float(np.linalg.norm(three.repaired_mm[k] - truth[k])),
        "ours_mm": ours,
        "ours_status": verdict.status,
        "ours_repaired_teat": verdict.repaired_teat or 0,
        "eq429_detected": int(detection.worst_index == k),
        "four_point_reflection": int(four.reflection),
        "other_teats_error_mm": float(np.linalg.norm(measured[others] - truth[others], axis=1).max()),
        "true_height_over_plane_mm": _height_over_plane(truth, k),
        "misidentified_height_over_plane_mm": _height_over_plane(exact, k),
        "four_point_exact_points_mm": float(np.linalg.norm(four_exact.repaired_mm[k] - truth[k])),
        "four_point_exact_points_reflection": int(four_exact.reflection),
        "four_point_reflection_corrected_mm": float(np.linalg.norm(four_corrected.repaired_mm[k] - truth[k])),
        "four_point_thesis_sim_50mm_mm": float(np.linalg.norm(four_sim.repaired_mm[k] - truth[k])),
        "three_point_thesis_sim_50mm_mm": float(np.linalg.norm(three_sim.repaired_mm[k] - truth[k])),
    }


def _height_over_plane(points: np.ndarray, k: int) -> float:
    """Signed distance (mm) of point k from the plane of the other three, normal oriented upwards (+z):
    the affine map of eq. 4.31 reverses orientation when the measured point's sign differs from the true one's."""
    others = [i for i in range(4) if i != k]
    a, b, c = points[others]
    normal = np.cross(b - a, c - a)
    normal = normal / np.linalg.norm(normal) * (1.0 if normal[2] >= 0 else -1.0)
    return float((points[k] - a) @ normal)


def _summarise(rows: list[dict], report: Report, prefix: str, compare: bool) -> None:
    mis = np.array([r["misidentified_mm"] for r in rows])
    four = np.array([r["four_point_mm"] for r in rows])
    three = np.array([r["three_point_mm"] for r in rows])
    ours = np.array([r["ours_mm"] for r in rows])
    n = len(rows)
    values = {
        "tests": n,
        "four_point_max_mm": float(four.max()),
        "four_point_unusable": int(np.sum(four > USABLE_MM)),
        "four_point_improves": int(np.sum(four < mis)),
        "four_point_beats_three_point": int(np.sum(four < three)),
        "three_point_unusable": int(np.sum(three > USABLE_MM)),
        "ours_unusable_or_rejected": int(np.sum(~(ours <= USABLE_MM))),
        "ours_rejected": int(sum(r["ours_status"] == "rejected" for r in rows)),
        "median_mm": {"misidentified": float(np.median(mis)), "four_point": float(np.median(four)),
                      "three_point": float(np.median(three)), "ours": float(np.nanmedian(ours)) if np.any(ours == ours) else None},
        "max_mm": {"three_point": float(three.max()), "ours": float(np.nanmax(ours)) if np.any(ours == ours) else None},
        "eq429_detected": int(sum(r["eq429_detected"] for r in rows)),
        # Why (see the notes): counts over the same tests.
        "four_point_over_mm": {f"{t:g}": int(np.sum(four > t)) for t in (5.0, 20.0, 50.0, 100.0)},
        "four_point_reflections": int(sum(r["four_point_reflection"] for r in rows)),
        "side_flipped": int(sum(np.sign(r["true_height_over_plane_mm"]) != np.sign(r["misidentified_height_over_plane_mm"])
                                for r in rows)),
        "median_abs_true_height_over_plane_mm": float(np.median([abs(r["true_height_over_plane_mm"]) for r in rows])),
        "four_point_exact_points_unusable": int(sum(r["four_point_exact_points_mm"] > USABLE_MM for r in rows)),
        "four_point_exact_points_reflections": int(sum(r["four_point_exact_points_reflection"] for r in rows)),
        "four_point_reflection_corrected_unusable": int(sum(r["four_point_reflection_corrected_mm"] > USABLE_MM for r in rows)),
        "four_point_thesis_sim_50mm_unusable": int(sum(r["four_point_thesis_sim_50mm_mm"] > USABLE_MM for r in rows)),
        "three_point_thesis_sim_50mm_unusable": int(sum(r["three_point_thesis_sim_50mm_mm"] > USABLE_MM for r in rows)),
    }
    report.values[prefix] = values
    if compare:
        scale = n / float(report.numbers.raw("fig_5_14.tests"))
        report.compare(f"{prefix}.four_point_max_mm", values["four_point_max_mm"], "fig_5_14.four_point_max",
                       better="lower")
        report.compare(f"{prefix}.four_point_thesis_sim_50mm_wrong_fraction", values["four_point_thesis_sim_50mm_unusable"] / n,
                       "sec_4_6_3_1.four_point_wrong_fraction", what="four-point > 5 mm with §4.6.3.1's simulated "
                       "misidentification (+50 mm on one coordinate) on this test's own noisy points")
        for key in ("four_point_unusable", "four_point_improves", "four_point_beats_three_point"):
            # counts out of 20; another number of tests is scaled to twenty
            report.compare(f"{prefix}.{key}_per_20", values[key] / scale, f"fig_5_14.{key}")
    report.table(f"{n} tests: errors of teat k's estimate, mm ({prefix})",
                 ["method", "median", "max", f"> {USABLE_MM:g} mm (unusable)"],
                 [["misidentified point", float(np.median(mis)), float(mis.max()), int(np.sum(mis > USABLE_MM))],
                  ["four-point (thesis)", float(np.median(four)), float(four.max()), values["four_point_unusable"]],
                  ["three-point (thesis)", float(np.median(three)), float(three.max()), values["three_point_unusable"]],
                  ["ours (check_against_pattern)", values["median_mm"]["ours"], values["max_mm"]["ours"],
                   values["ours_unusable_or_rejected"]]],
                 source="Fig. 5.14")
    report.table(f"{n} tests: why the four-point method fails (counts of {n})",
                 ["case", f"four-point > {USABLE_MM:g} mm", "reflections"],
                 [["as run (doorframe corner, noisy points)", values["four_point_unusable"], values["four_point_reflections"]],
                  ["same corner, exact good points and pattern", values["four_point_exact_points_unusable"],
                   values["four_point_exact_points_reflections"]],
                  ["as run, the polar factor's reflection corrected", values["four_point_reflection_corrected_unusable"], 0],
                  ["thesis §4.6.3.1 simulation: +50 mm on one coordinate, same noisy points",
                   values["four_point_thesis_sim_50mm_unusable"], ""]],
                 source="§4.6.3.1, Fig. 5.14")


def run(ctx: ExperimentContext) -> Report:
    report = Report(NAME, DESCRIPTION, ctx.seed)
    tests = int(ctx.param("tests", report.numbers.raw("fig_5_14.tests")))
    trials = int(ctx.param("trials", LONG_TRIALS if ctx.long else 0))
    sigma = float(ctx.param("click_sigma_px", 0.6))
    height = float(ctx.param("height_mm", 10.0))   # ± spread of the tips' heights (the thesis gives none)
    lab = open_lab(seed=ctx.seed, config_path=ctx.config_path)
    try:
        lab.world.use_rig()
        base = lab.world.true_tips_robot(lab.clock.now_s())
        rng = np.random.default_rng([ctx.seed, 5, 6])
        rows = []
        for i in range(tests):
            rows.append(_one_test(lab, rng, base, i % 4, sigma, height))
            ctx.progress(0.05 + (0.9 if not trials else 0.2) * (i + 1) / tests, f"test {i + 1}/{tests}")
        long_rows = []
        long_rng = np.random.default_rng([ctx.seed, 1000])
        for i in range(trials):
            long_rows.append(_one_test(lab, long_rng, base, i % 4, sigma, height))
            if (i + 1) % 25 == 0 or i + 1 == trials:
                ctx.progress(0.25 + 0.7 * (i + 1) / trials, f"long variant: trial {i + 1}/{trials}")
        corner_px, corner = doorframe_pixel_right(lab.world, lab.clock.now_s())
    finally:
        lab.close()
    _summarise(rows, report, "twenty", compare=True)
    if long_rows:
        _summarise(long_rows, report, "long", compare=True)
    report.values.update({"click_sigma_px": sigma, "height_mm": height, "doorframe_corner_robot_mm": corner,
                          "doorframe_corner_right_px": corner_px})
    keys = list(rows[0])
    report.csv("tests.csv", ["test", *keys], [[i + 1, *[r[k] for k in keys]] for i, r in enumerate(rows)])
    if long_rows:
        report.csv("long_trials.csv", ["trial", *keys], [[i + 1, *[r[k] for k in keys]] for i, r in enumerate(long_rows)])
    fig, ax = new_figure(figsize=(9, 4))
    x = np.arange(1, len(rows) + 1)
    for key, marker, label in (("misidentified_mm", "s", "misidentified teat"), ("four_point_mm", "o", "four-point"),
                               ("three_point_mm", "^", "three-point"), ("ours_mm", "x", "ours")):
        ax.semilogy(x, [max(r[key], 1e-3) if r[key] == r[key] else np.nan for r in rows], marker, ls="-", label=label)
    ax.axhline(USABLE_MM, color="grey", ls=":", label=f"{USABLE_MM:g} mm")
    ax.set_xlabel("test (misidentified teat cycles 1–4)")
    ax.set_ylabel("‖error‖ (mm)")
    ax.set_title("Misidentification repair (cf. Fig. 5.14)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    report.figure("fig_5_14_misid.png", fig)
    report.note("'Unusable' is an error above 5 mm, the cups' capture radius (§1.5.5); the thesis named tests 4, "
                "11, 14 and 17 unusable for four-point without a threshold.")
    report.note("Four-point and three-point are given eq. 4.29's detection (as the thesis); ours detects, "
                "relabels and repairs on its own, or rejects the frame (counted as unusable).")
    v = report.values["twenty"]
    report.note(f"Four-point (§4.6.3.1 as printed) fails here for two reasons, counted on the same {v['tests']} tests. "
                "(1) Reflections: eq. 4.31's affine map reverses orientation when the misidentified point lies on the other "
                f"side of the plane of the other three from the true teat ({v['side_flipped']} tests; the tips are "
                f"{v['median_abs_true_height_over_plane_mm']:.1f} mm from that plane (median), so any pick along the left "
                "ray makes the side a coin toss), and eq. 4.33's polar factor of a matrix with det < 0 is a reflection "
                "(Appendix A claims det R = 1; the formula keeps the sign), on which the loop settles. With exact good "
                f"points and pattern the method fails {v['four_point_exact_points_unusable']} times "
                f"({v['four_point_exact_points_reflections']} reflections). (2) Noise: the loop's fixed point is S·M_w = M_w "
                "(S = √(AᵀA), M_w the pattern's point), which moves by about noise × span / height over the plane, so 1–2 mm "
                f"noise on near-coplanar tips defeats it without any reflection: {v['four_point_reflection_corrected_unusable']} "
                "failures with the reflection corrected. The thesis's own simulated misidentification (+50 mm on one "
                f"coordinate, §4.6.3.1) fails {v['four_point_thesis_sim_50mm_unusable']} of the same tests: the gap to the "
                "thesis's ~1 in 4 lies in the points (their flatness and noise), not in the doorframe pick.")
    report.note("The thesis names tests 4, 11, 14 and 17 unusable, 'still out by up to 220mm' (test 11: 166 mm), and never "
                "gives a threshold: four_point_over_mm counts our errors above 5, 20, 50 and 100 mm.")
    if not long_rows:
        report.note(f"The long variant (--long, {LONG_TRIALS} seeded configurations, ~1 min) was not run.")
    return report


DESCRIPTION = ("§5.6: twenty tests, the misidentified teat cycled 1–4, the right image's pick moved to the "
               "doorframe corner; errors of the four-point, three-point and our method (Fig. 5.14); --long: 1000 trials.")

EXPERIMENTS = [Experiment(NAME, DESCRIPTION, run, needs_truth=True,
                          hardware_note="it needs the Microscribe's pattern and the teats' true positions",
                          long_variant=f"{LONG_TRIALS} seeded configurations instead of twenty",
                          params=("tests", "trials", "click_sigma_px", "height_mm"))]
