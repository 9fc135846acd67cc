"""Benchmark: a misidentified teat (thesis §4.6, §5.6, §6.6) over seeded simulated cows.

Each trial: a plausible udder (`simulated_udders`), her stored pattern (the truth measured with
0.3 mm error), four measured tips with noise, and one tip replaced by a background point
20–250 mm from the true teat in a random direction. On the same trials:
- detection by eq. 4.29 (thesis) and by our check;
- our repair (`check_against_pattern`) within 5 mm of the truth (3-D, and horizontal — the
  cups' capture criterion of §1.5.5);
- the thesis's four-point orthogonalisation (100 iterations) and three-point mapping, given the
  eq. 4.29 detection, within 5 mm; the four-point failures that end in a reflection, the same on
  noise-free points, and with the reflection corrected;
- clean trials (no misidentification): verdict `ok`;
- relabelled trials: the clean tips mirrored left/right (1↔3, 2↔4) and randomly permuted, and a
  misidentified teat under a random permutation — never `ok` with wrong tips, never `repaired`
  into a wrong teat.
"1 mm noise" is run two ways: σ = 1 mm on each axis (1.73 mm RMS in 3-D), and 1 mm RMS in 3-D
(σ = 0.577 mm per axis). The same σ gives the same seeded trials, so every axis1mm row below is
the same 1000 cows, noise and background points, checked by:
- axis1mm: our default, the level fit (core.misid.level_fit: yaw + translation free, Gaussian
  tilt prior σ 1°) on the stored TeatPattern — whose cluster frame (core.teat_pattern) makes z
  perpendicular to the sloping rear→front centreline, so her pitch is lost and left free;
- axis1mm_heights: the same with the stored tips' heights kept (pitch known: full prior);
- axis1mm_rigid: the full 6-DOF rigid fit, as before (F's ranking, 4° soft prior);
- axis1mm_held: tilt held level (4-DOF closed form);
- *_tilt2to3*: today's udder tilted 2–3° from the stored one about a random horizontal axis —
  the prior's cost when her tilt does change (held: fails; rigid: unaffected).
Also the thesis's own §4.6.3.1 simulation (thesis_sim_sigma*): a constant 50 mm on one coordinate
of one teat, noise σ 0, 0.5, 1 mm per axis. Noise-free it reproduces the thesis's "wrong in
approximately 25% of cases", every failure a reflection; with noise the fixed point of the loop
moves with noise × span / height (see core/misid/four_point.py) and most trials fail.
The 6-DOF fit is at the information limit of three 1 mm-per-axis points ~100 mm apart at a
~130 mm lever (~94% within 5 mm, error mostly vertical); the tilt prior adds the missing
information from physics, not from the data.
"""

from __future__ import annotations

import itertools

import numpy as np

from scipy.spatial.transform import Rotation

from core.misid import (
    OrientationPrior,
    check_against_pattern,
    detect_by_distances,
    four_point_orthogonalisation,
    three_point_mapping,
)
from core.teat_pattern import TeatPattern
from server.bench.registry import BenchContext, Benchmark, Figure
from server.bench.simulated_udders import background_point, random_udder

MIRROR = (2, 3, 0, 1)
PERMUTATIONS = [p for p in itertools.permutations(range(4)) if p != (0, 1, 2, 3)]
WRONG_TEAT_MM = 15.0  # a repaired/relabelled tip this far from its true teat is the wrong teat


def _within(a, b, mm=5.0, horizontal=False):
    d = (a - b)[..., :2] if horizontal else (a - b)
    return bool(np.linalg.norm(d) < mm)


def _tilted(rng: np.random.Generator, tips: np.ndarray, tilt_deg: tuple[float, float]) -> np.ndarray:
    """The udder turned about a random horizontal axis through its centroid by a tilt in the range."""
    if tilt_deg[1] == 0:
        return tips
    axis = np.append(rng.standard_normal(2), 0.0)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(rng.uniform(*tilt_deg)) * axis).as_matrix()
    centre = tips.mean(axis=0)
    return (tips - centre) @ R.T + centre


def _trials(ctx: BenchContext, sigma_axis_mm: float, *, thesis_methods: bool, n: int | None = None,
            fit: str = "level", prior: OrientationPrior = OrientationPrior(), raw_pattern: bool = False,
            tilt_deg: tuple[float, float] = (0.0, 0.0)) -> dict[str, float]:
    """Seeded trials; the same σ gives the same cows, noise and background points whatever the fit.

    raw_pattern: hand the check the stored tips in the robot frame (heights kept, her pitch
    known) instead of the TeatPattern; tilt_deg: today's udder tilted from the stored one.
    """
    rng = np.random.default_rng(ctx.seed + int(sigma_axis_mm * 1000))
    tilt_rng = np.random.default_rng(ctx.seed + 7919)  # separate stream: the cows stay the same
    n = n or (150 if ctx.quick else 1000)
    cov = sigma_axis_mm**2 * np.eye(3)

    def check(measured, stored):
        return check_against_pattern(measured, stored, measurement_cov_mm2=cov, fit=fit, prior=prior)
    c = dict.fromkeys(
        [
            "eq429_detect", "our_detect", "our_right_teat", "our_wrong_repair", "our_rejected", "our_within5", "our_within5_h", "clean_ok",
            "relabel_wrong", "relabel_resolved", "relabel_trials", "relabel_false_repair", "four_point", "three_point",
            "four_point_fail", "four_point_fail_reflection", "four_point_exact", "four_point_exact_fail",
            "four_point_exact_fail_reflection", "four_point_corrected_exact", "our_tilt_flagged",
        ],
        0.0,
    )
    predicted_sigma = []
    for _ in range(n):
        truth = random_udder(rng)
        stored_tips = truth + rng.normal(0, 0.3, (4, 3))
        pattern = TeatPattern.from_tips(stored_tips)
        stored = stored_tips if raw_pattern else pattern
        truth = _tilted(tilt_rng, truth, tilt_deg)
        noise = rng.normal(0, sigma_axis_mm, (4, 3))
        clean = truth + noise
        k = int(rng.integers(4))
        bad = clean.copy()
        bad[k] = background_point(rng, truth[k])

        c["clean_ok"] += check(clean, stored).status == "ok"
        detection = detect_by_distances(pattern.points_mm, bad)
        c["eq429_detect"] += detection.worst_index == k
        verdict = check(bad, stored)
        c["our_detect"] += verdict.status != "ok"
        c["our_rejected"] += verdict.status == "rejected"
        if verdict.status != "rejected" and np.max(np.linalg.norm(verdict.tips_mm - truth, axis=1)) > WRONG_TEAT_MM:
            c["our_wrong_repair"] += 1
        if verdict.status == "repaired" and verdict.repaired_teat == k + 1:
            c["our_right_teat"] += 1
            c["our_within5"] += _within(verdict.tips_mm[k], truth[k])
            c["our_within5_h"] += _within(verdict.tips_mm[k], truth[k], horizontal=True)
            predicted_sigma.append(verdict.repaired_error_mm)
        c["our_tilt_flagged"] += verdict.status == "repaired" and verdict.tilt_beyond_prior

        # Relabelled: mirror and a random permutation of the clean tips, and a permuted misid.
        perm = PERMUTATIONS[int(rng.integers(len(PERMUTATIONS)))]
        for measured, expect_repair in ((clean[list(MIRROR)], False), (clean[list(perm)], False), (bad[list(perm)], True)):
            c["relabel_trials"] += 1
            v = check(measured, stored)
            if v.status == "rejected":
                continue
            # Wrong = some tip handed on is not at its teat (wrong labelling or a repair into
            # the wrong place). A repair of a clean tip that lands on its teat is a false
            # alarm of the χ² test (counted in clean_ok's complement), not a wrong teat.
            wrong = np.max(np.linalg.norm(v.tips_mm - truth, axis=1)) > WRONG_TEAT_MM
            c["relabel_wrong"] += wrong
            c["relabel_resolved"] += not wrong
            c["relabel_false_repair"] += v.status == "repaired" and not expect_repair

        if thesis_methods:
            w = detection.worst_index
            four = four_point_orthogonalisation(pattern.points_mm, bad, worst_index=w)
            ok4 = w == k and _within(four.repaired_mm[k], truth[k])
            c["four_point"] += ok4
            if not ok4:
                c["four_point_fail"] += 1
                c["four_point_fail_reflection"] += four.reflection
            three = three_point_mapping(pattern.points_mm, bad, worst_index=w)
            c["three_point"] += w == k and _within(three.repaired_mm[k], truth[k])
            # The same geometry without any noise: the four-point method's own failure mode.
            exact_pattern = TeatPattern.from_tips(truth).points_mm
            exact_bad = truth.copy()
            exact_bad[k] = bad[k]
            exact = four_point_orthogonalisation(exact_pattern, exact_bad, worst_index=k)
            if _within(exact.repaired_mm[k], truth[k], mm=1.0):
                c["four_point_exact"] += 1
            else:
                c["four_point_exact_fail"] += 1
                c["four_point_exact_fail_reflection"] += exact.reflection
            corrected = four_point_orthogonalisation(exact_pattern, exact_bad, worst_index=k, correct_reflection=True)
            c["four_point_corrected_exact"] += _within(corrected.repaired_mm[k], truth[k], mm=1.0)
    c["n"] = n
    c["predicted_sigma_rms"] = float(np.sqrt(np.mean(np.square(predicted_sigma)))) if predicted_sigma else float("nan")
    return c


def _thesis_simulation(ctx: BenchContext, sigma_axis_mm: float, n: int) -> dict[str, float]:
    """§4.6.3.1's own simulation: the definitive points measured (noise-free, the stored pattern),
    noise σ on every coordinate, and the misidentification a constant 50 mm on one coordinate of
    one teat; eq. 4.29 detection, then the four-point loop (and three-point) within 5 mm."""
    rng = np.random.default_rng(ctx.seed + 4631 + int(sigma_axis_mm * 1000))
    c = {"four_point": 0, "four_point_fail_reflection": 0, "three_point": 0, "detected": 0}
    for _ in range(n):
        truth = random_udder(rng)
        pattern = TeatPattern.from_tips(truth).points_mm
        measured = truth + rng.normal(0, sigma_axis_mm, (4, 3))
        k = int(rng.integers(4))
        measured[k, int(rng.integers(3))] += 50.0 * rng.choice([-1.0, 1.0])
        w = detect_by_distances(pattern, measured).worst_index
        c["detected"] += w == k
        four = four_point_orthogonalisation(pattern, measured, worst_index=w)
        ok = w == k and _within(four.repaired_mm[k], truth[k])
        c["four_point"] += ok
        c["four_point_fail_reflection"] += (not ok) and four.reflection
        c["three_point"] += w == k and _within(three_point_mapping(pattern, measured, worst_index=w).repaired_mm[k], truth[k])
    return c


# (label, σ per axis, thesis methods too, _trials options, what the setting is). The same σ gives
# the same seeded cows, so every axis1mm row is the same 1000 trials.
_RIGID = {"fit": "rigid"}  # the 6-DOF fit and its ranking (soft 4° prior on absolute tilt), as before
_TILT = {"tilt_deg": (2.0, 3.0)}
_HELD = {"prior": OrientationPrior(tilt_sigma_deg=0.0), "raw_pattern": True}
CONFIGURATIONS = [
    ("axis1mm", 1.0, True, {}, "level fit (tilt prior 1°), stored TeatPattern"),
    ("axis1mm_heights", 1.0, False, {"raw_pattern": True}, "level fit, stored tips with their heights (pitch known)"),
    ("axis1mm_rigid", 1.0, False, _RIGID, "full 6-DOF rigid fit (before)"),
    ("axis1mm_held", 1.0, False, _HELD, "tilt held level (4-DOF yaw + translation), heights kept"),
    ("axis1mm_tilt2to3", 1.0, False, _TILT, "level fit, TeatPattern, udder tilted 2–3° since stored"),
    ("axis1mm_tilt2to3_heights", 1.0, False, _TILT | {"raw_pattern": True}, "level fit, heights kept, tilted 2–3°"),
    ("axis1mm_tilt2to3_rigid", 1.0, False, _TILT | _RIGID, "6-DOF rigid fit, tilted 2–3°"),
    ("axis1mm_tilt2to3_held", 1.0, False, _TILT | _HELD, "tilt held level (4-DOF), tilted 2–3°"),
    ("rms1mm", 1.0 / np.sqrt(3), False, {}, "level fit, stored TeatPattern"),
]


def run(ctx: BenchContext) -> list[Figure]:
    figures: list[Figure] = []
    b = "misid"
    for label, sigma, thesis, options, setting in CONFIGURATIONS:
        c = _trials(ctx, sigma, thesis_methods=thesis, **options)
        n = int(c["n"])
        where = f"σ {sigma:.3g} mm/axis, {setting}"

        def fig(name, value, what, target=None, passed=None, samples=n, **extra):
            figures.append(Figure(b, f"{label}.{name}", float(value), "fraction", samples, f"{what} ({where})", target, passed, extra))

        fig("our_detection", c["our_detect"] / n, "misidentified teat detected by our check (verdict not ok)", "1.0", c["our_detect"] == n)
        fig("our_right_teat", c["our_right_teat"] / n, "our verdict 'repaired' naming the right teat", "1.0", c["our_right_teat"] == n)
        fig("our_repair_within_5mm", c["our_within5"] / n, "our repaired tip within 5 mm of the truth (3-D)", "≥ 0.99",
            c["our_within5"] >= 0.99 * n, predicted_sigma_3d_mm=round(c["predicted_sigma_rms"], 2))
        fig("our_repair_within_5mm_horizontal", c["our_within5_h"] / n, "our repaired tip within 5 mm horizontally (§1.5.5)")
        fig("our_tilt_flagged", c["our_tilt_flagged"] / n, "repairs flagged: the fit pulls her tilt beyond the prior (5% check)")
        fig("clean_ok", c["clean_ok"] / n, "no misidentification: verdict ok", "≥ 0.995", c["clean_ok"] >= 0.995 * n)
        t = int(c["relabel_trials"])
        fig("relabel_wrong", c["relabel_wrong"] / t, "mirrored/permuted labellings accepted or repaired wrongly", "0",
            c["relabel_wrong"] == 0, samples=t)
        fig("relabel_resolved", c["relabel_resolved"] / t, "mirrored/permuted labellings resolved (rest rejected)", samples=t,
            false_repairs_of_clean_tips=int(c["relabel_false_repair"]))
        fig("our_rejected", c["our_rejected"] / n, "misidentified trials rejected (ambiguous: a relabelled triangle fits too)")
        fig("our_wrong_repair", c["our_wrong_repair"] / n, "misidentified trials handed on with a tip > 15 mm from its teat",
            "0", c["our_wrong_repair"] == 0)
        if thesis:
            fig("eq429_detection", c["eq429_detect"] / n, "thesis eq. 4.29 names the misidentified teat", "1.0", c["eq429_detect"] == n)
            fig("four_point_success", c["four_point"] / n, "thesis four-point orthogonalisation within 5 mm")
            fails = max(1.0, c["four_point_fail"])
            fig("four_point_failures_reflected", c["four_point_fail_reflection"] / fails,
                "share of four-point failures ending in a reflection", samples=int(c["four_point_fail"]))
            fig("three_point_success", c["three_point"] / n, "thesis three-point mapping within 5 mm")
            fig("four_point_noise_free_success", c["four_point_exact"] / n, "four-point on exact points within 1 mm (thesis: ~75%)")
            exact_fails = max(1.0, c["four_point_exact_fail"])
            fig("four_point_noise_free_failures_reflected", c["four_point_exact_fail_reflection"] / exact_fails,
                "share of noise-free four-point failures that are reflections", samples=int(c["four_point_exact_fail"]))
            fig("four_point_noise_free_reflection_corrected", c["four_point_corrected_exact"] / n,
                "four-point on exact points with the polar factor's reflection corrected: within 1 mm")
    n = 150 if ctx.quick else 1000
    for sigma in (0.0, 0.5, 1.0):
        c = _thesis_simulation(ctx, sigma, n)
        where = f"§4.6.3.1's simulation: +50 mm on one coordinate, σ {sigma:g} mm/axis"
        fails = max(1, n - c["four_point"])
        figures.append(Figure(b, f"thesis_sim_sigma{sigma:g}.four_point_success", c["four_point"] / n, "fraction", n,
                              f"thesis four-point within 5 mm ({where}; thesis: wrong in ~25% of cases)",
                              extra={"failures_reflected": round(c["four_point_fail_reflection"] / fails, 3)}))
        figures.append(Figure(b, f"thesis_sim_sigma{sigma:g}.three_point_success", c["three_point"] / n, "fraction", n,
                              f"thesis three-point within 5 mm ({where})"))
    return figures


BENCHMARKS = [Benchmark("misid", "1000 seeded misidentified-teat trials: detection, repair, four-/three-point, relabelling", run)]
