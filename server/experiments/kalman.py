"""§5.5 Kalman filtering on the slider rig (Figs. 5.10–5.12, Tables 5.7–5.8; discussed §6.5).

The rig's four teats move together on the graduated slider (robot y, whole-millimetre readings);
the floor cameras measure them — the true tips projected through the true cameras, each click
off by N(0, σ_click) px in u and v, triangulated by the console's own pipeline
(`server.estimation.estimate_selection` with the calibration in use) — and the Microscribe
measures them (Tables 6.2/6.3 noise, the tip's play in the 2 mm hole).

1. Six steps × twenty runs (§5.5.2, Fig. 5.10): 5 moves of 3 mm per run; the filter as it ran in
   the lab and ours (exact two-point initialisation, the triangulation's own covariance); mean
   |error| per step against the true tips and against the Microscribe (the thesis's statistic).
2. Twenty-one steps (Fig. 5.11): 20 moves of 3 mm; the time-variant filter, then a second pass
   over the same data with the final gains of the first held fixed (the thesis's steady state).

The lab runs (1, 2) used "the covariance matrices used in the simulation" (§5.5.2), i.e. §4.4.2's:
P₀ = I, measurement σ 0.2 mm on every axis, process σ 1e-7 (Fig. 4.2b on), dt = 1, the two-point
start of Fig. 4.5b. That these are the thesis's numbers is checked: the run-in of exactly those
matrices gives eq. 4.19's K = [0.0394, 0.0006] after 100 steps and Table 4.1's "Tzafestas"
K = [0.004, 6.02e-6] after 1000 (`table_4_1` below). P₀ = 0.001·I and σ 1e-4 belong to the
offline 101-step analysis of §6.5.3 only (test 3).
3. 101 steps (Table 5.8, Fig. 5.12): 100 moves of 1 mm; filters (i), (ii), (iii) of Table 5.7 as
   §6.5.3 ran them (`thesis_filters`), scored as Table 5.8 is: σ (N − 1) of estimate − Microscribe
   over the last 40 steps; also against the true tips, with the world's probe as configured, and
   ours (the tracking benchmark's `run_filters`). Fig. 5.12a's overshoot over several runs.

The Microscribe here is the thesis's for its Table 5.8 run: Tables 6.2/6.3 noise, without the
world's per-reading play of the tip in the hole (`run`'s notes say why; `_hole_play_scan` shows it).

`method` (param): the triangulation, "midpoint" or "optimal"; by default the console's own default.
σ_click defaults to 0.6 px: with it the measurement σ lands on Table 5.8's first row (§6.3.2 says
"about one pixel", which on this rig gives ≈1.6× the thesis's measurement σ; `click_sigma_px=1`).
"""

from __future__ import annotations

import numpy as np

from core.tracking import (AccelerationProcessNoise, SteadyStateFilter, TeatTracker, closed_loop_poles,
                           constant_velocity_prediction, dare_gains, measurement_cov_from_errors,
                           process_cov_from_model_error, process_cov_from_stationary_repeats, run_in_gains)
from core.tracking.steady_state import fixed_gain_error_cov
from drivers.sim.microscribe import Microscribe
from core.tracking.constant_velocity import noise_input_matrix
from core.tracking.constant_velocity import measurement_matrix, state_from, transition_matrix
from server.bench.bench_tracking import LAST, STEPS, run_filters
from server.estimation import estimate_selection
from server.experiments.framework import Experiment, ExperimentContext, Report, new_figure
from server.experiments.lab_session import open_lab

NAME = "kalman"
FILTERS = ("kalman_i", "kalman_ii", "kalman_iii")
# §5.5.2 / §4.4.2: the matrices of the lab runs (thesis_numbers.toml [sec_4_4_2]).
LAB_PROCESS_SIGMA = 1e-7
LAB_MEASUREMENT_SIGMA_MM = 0.2
LAB_P0_SCALE = 1.0
OFFLINE_P0_SCALE = 1e-3          # §6.5.3 (101 steps, offline)
SHORT_SETUPS = (("thesis_lab", "the lab's filter (§5.5.2: P₀ = I, σ_meas 0.2, σ_proc 1e-7)"),
                ("thesis_offline_p0", "same with §6.5.3's P₀ = 0.001·I (not what the lab ran)"),
                ("ours", "ours: two-point P₀, stereo covariance, σ_proc 1e-4"))


class SliderRig:
    """Measure the slider rig: vision (clicks with noise → console pipeline) and Microscribe."""

    def __init__(self, lab, rng: np.random.Generator, click_sigma_px: float, method: str | None = None) -> None:
        self.lab, self.rng, self.sigma, self.method = lab, rng, float(click_sigma_px), method

    def set(self, reading_mm: float) -> None:
        self.lab.world.set_slider_mm(reading_mm)

    def truth(self) -> np.ndarray:
        return self.lab.world.true_tips_robot(self.lab.clock.now_s())

    def vision(self) -> tuple[np.ndarray, np.ndarray]:
        """(tips (4, 3), per-teat covariance (4, 3, 3)) in the robot frame."""
        pixels = self.lab.world.true_pixels(self.lab.clock.now_s())
        left = pixels["left"] + self.rng.normal(0.0, self.sigma, (4, 2))
        right = pixels["right"] + self.rng.normal(0.0, self.sigma, (4, 2))
        options = {} if self.method is None else {"method": self.method}   # None: the console's default
        result = estimate_selection(self.lab.rig, self.lab.effector, left, right, sigma_px=max(self.sigma, 0.1),
                                    **options)
        return (np.array([t.robot_mm for t in result.teats]),
                np.array([t.covariance_robot_mm2 for t in result.teats]))

    def microscribe(self) -> np.ndarray:
        return self.lab.world.probe_tips(self.lab.clock.now_s())

    def sweep(self, start_mm: float, moves: int, step_mm: float) -> dict[str, np.ndarray]:
        truth, vision, covs, probe, still = [], [], [], [], []
        for k in range(moves + 1):
            self.set(start_mm + k * step_mm)
            truth.append(self.truth())
            z, cov = self.vision()
            vision.append(z)
            covs.append(cov)
            probe.append(self.microscribe())
            still.append(self.lab.world.microscribe.measure_robot(truth[-1], in_hole=False))
        # "microscribe": the probe as the thesis's Table 5.8 run had it (Tables 6.2/6.3 noise, no
        # per-reading play in the hole — see the note in `run`); "microscribe_hole_play": the world's
        # probe as configured (world.toml hole_play_mm).
        return {"truth": np.array(truth), "vision": np.array(vision), "cov": np.array(covs),
                "microscribe": np.array(still), "microscribe_hole_play": np.array(probe)}

    def stationary_repeats(self, reading_mm: float, count: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """(count, 4, 3) Microscribe readings of the rig at one reading, moved away and back between:
        (as the world's probe reads, with the tip's play in the hole; the same without it)."""
        out, still = [], []
        for _ in range(count):
            self.set(reading_mm + 10.0)
            self.set(reading_mm)
            out.append(self.microscribe())
            still.append(self.lab.world.microscribe.measure_robot(self.truth(), in_hole=False))
        return np.array(out), np.array(still)


def _filter(vision: np.ndarray, covs: np.ndarray, *, step_s: float, setup: str) -> tuple[np.ndarray, TeatTracker]:
    """Run filter (i) over one sweep. setup: "thesis_lab" (§5.5.2: the simulation's matrices — P₀ = I,
    measurement σ 0.2 mm, process σ 1e-7), "thesis_offline_p0" (§6.5.3's P₀ = 0.001·I with the lab's
    other matrices: what the printed P₀ does to these short runs) or "ours" (process σ 1e-4, the
    exact two-point P₀, the triangulation's per-frame covariance)."""
    if setup == "ours":
        tracker = TeatTracker(AccelerationProcessNoise(1e-4))
        return np.array([tracker.update(z, k * step_s, measurement_cov_mm2=c).positions_mm
                         for k, (z, c) in enumerate(zip(vision, covs))]), tracker
    p0 = LAB_P0_SCALE if setup == "thesis_lab" else OFFLINE_P0_SCALE
    tracker = TeatTracker(AccelerationProcessNoise(LAB_PROCESS_SIGMA), measurement_cov_mm2=LAB_MEASUREMENT_SIGMA_MM ** 2 * np.eye(3),
                          initial_cov_scale=p0)
    return np.array([tracker.update(z, k * step_s).positions_mm for k, z in enumerate(vision)]), tracker


def _six_step_test(rig: SliderRig, report: Report, ctx: ExperimentContext, runs: int) -> None:
    names = ["measurement", *[name for name, _ in SHORT_SETUPS]]
    errors = {(name, ref): [] for name in names for ref in ("truth", "microscribe")}
    for r in range(runs):
        start = -45.0 + (r % 6) * 12.0
        data = rig.sweep(start, 5, 3.0)
        series = {"measurement": data["vision"]}
        for name, _ in SHORT_SETUPS:
            series[name], _ = _filter(data["vision"], data["cov"], step_s=1.0, setup=name)
        for (name, ref), values in errors.items():
            values.append(np.abs(series[name] - data[ref]))
        ctx.progress(0.05 + 0.25 * (r + 1) / runs, f"six-step runs: {r + 1}/{runs}")
    mean_abs = {key: np.mean(values, axis=0) for key, values in errors.items()}   # (6, 4, 3)
    labels = {"measurement": "measurement", **dict(SHORT_SETUPS)}
    for ref in ("truth", "microscribe"):
        rows = [[k + 1, *[float(mean_abs[(name, ref)][k].mean()) for name in names]] for k in range(6)]
        report.table(f"Six steps × {runs} runs: mean |error| against the {'true tips' if ref == 'truth' else 'Microscribe (the thesis)'}"
                     ", over teats and axes, per step, mm", ["step", *[labels[n] for n in names]], rows, source="Fig. 5.10")
    report.values["six_step_mean_abs_error_mm"] = {name: mean_abs[(name, "truth")].mean(axis=(1, 2)) for name in names}
    report.values["six_step_mean_abs_error_vs_microscribe_mm"] = {
        name: mean_abs[(name, "microscribe")].mean(axis=(1, 2)) for name in names}
    # §6.5.1: "does not consistently reduce the errors on all teats": on how many of the 12 teat
    # axes the lab's filter's last-step mean |error| is below the measurement's.
    for ref in ("truth", "microscribe"):
        better = mean_abs[("thesis_lab", ref)][-1] < mean_abs[("measurement", ref)][-1]
        report.values[f"six_step_thesis_lab_axes_improved_at_step_6_vs_{ref}"] = int(better.sum())
    report.csv("six_step.csv", ["step", "teat", "axis", *[f"{n}_vs_{ref}" for n, ref in errors]],
               [[k + 1, n + 1, "xyz"[a], *[mean_abs[key][k, n, a] for key in errors]]
                for k in range(6) for n in range(4) for a in range(3)])
    fig, axes = new_figure(1, 3, figsize=(12, 3.5))
    for a, ax in enumerate(axes):
        for name in names:
            ax.plot(range(1, 7), mean_abs[(name, "truth")][:, :, a].mean(axis=1), "o-", label=labels[name])
        ax.set_title(f"{'xyz'[a]} axis (robot), against the true tips")
        ax.set_xlabel("step")
        ax.set_ylabel("mean |error| (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    report.figure("fig_5_10_six_steps.png", fig)


def _steady_pass(vision: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """The second pass of §5.5.2: the same data, one gain held fixed from the two-point start."""
    A, C = transition_matrix(1.0), measurement_matrix()
    z0, z1 = vision[0].reshape(-1), vision[1].reshape(-1)
    fixed = SteadyStateFilter(A, C, gain, state_from(z1, z1 - z0))
    return np.array([vision[0], vision[1]] + [fixed.step(z.reshape(-1))[:12].reshape(4, 3) for z in vision[2:]])


def _twenty_one_step_test(rig: SliderRig, report: Report) -> None:
    data = rig.sweep(-30.0, 20, 3.0)
    truth = data["truth"]
    series = {"measurement": data["vision"]}
    gains = {}
    for setup, label in (("thesis_lab", "thesis lab"), ("ours", "ours"), ("thesis_offline_p0", "P0 0.001·I")):
        variant, tracker = _filter(data["vision"], data["cov"], step_s=1.0, setup=setup)
        series[f"time-variant (i), {label}"] = variant
        series[f"steady-state gains, {label}"] = _steady_pass(data["vision"], tracker.last_gain)
        gains[setup] = tracker.last_gain
    # What-if (not the thesis's): the same fixed gain started with the slider's true velocity instead of
    # the two-point difference — isolates what the fixed gain does with a poor start.
    A, C = transition_matrix(1.0), measurement_matrix()
    fixed = SteadyStateFilter(A, C, gains["thesis_lab"], state_from(data["vision"][1], truth[1] - truth[0]))
    series["steady-state gains, thesis lab, true-velocity start (what-if)"] = np.array(
        [data["vision"][0], data["vision"][1]] + [fixed.step(z.reshape(-1))[:12].reshape(4, 3) for z in data["vision"][2:]])
    rows = []
    for name, values in series.items():
        err = values - truth
        rows.append([name, *np.sqrt(np.mean(err[-10:] ** 2, axis=(0, 1))), *np.sqrt(np.mean(err ** 2, axis=(0, 1)))])
    report.table("21 steps: RMS error against the true tips over the four teats, mm (last 10 steps; all 21)",
                 ["series", "x last10", "y last10", "z last10", "x all", "y all", "z all"], rows, source="Fig. 5.11")
    report.values["twenty_one_step_rms_last10_mm"] = {r[0]: r[1:4] for r in rows}
    # Fig. 5.11 / §6.5.2 is per teat axis ("teat 2 x improved significantly, teat 1 x inconsistent,
    # teat 2 y hardly changes"): per axis, RMS over all 21 steps against the truth and the Microscribe.
    per_axis = {}
    for ref in ("truth", "microscribe"):
        rms = {name: np.sqrt(np.mean((values - data[ref]) ** 2, axis=0)) for name, values in series.items()}
        for setup, steady in (("thesis lab", "steady-state gains, thesis lab"), ("ours", "steady-state gains, ours"),
                              ("what-if", "steady-state gains, thesis lab, true-velocity start (what-if)")):
            tv = rms[f"time-variant (i), {'ours' if setup == 'ours' else 'thesis lab'}"]
            ss = rms[steady]
            per_axis[f"{setup}_vs_{ref}"] = {
                "time_variant_better_than_measurement": int(np.sum(tv < rms["measurement"])),
                "steady_better_than_measurement": int(np.sum(ss < rms["measurement"])),
                "steady_better_than_time_variant": int(np.sum(ss < tv)),
                "rms_mm": {"measurement": rms["measurement"], "time_variant": tv, "steady": ss}}
    report.values["twenty_one_step_per_axis"] = per_axis
    A, C = transition_matrix(1.0, coordinates=1), measurement_matrix(coordinates=1)
    K = gains["thesis_lab"]
    k1 = np.array([[K[0, 0]], [K[12, 0]]])
    poles = closed_loop_poles(A, C, k1)
    report.values["twenty_one_step_thesis_lab_final_gain"] = k1.ravel()
    report.values["twenty_one_step_thesis_lab_fixed_gain_pole_radius"] = float(np.abs(poles).max())
    velocity_error = (data["vision"][1] - data["vision"][0]) - (truth[1] - truth[0])
    report.values["twenty_one_step_two_point_velocity_error_rms_mm_per_step"] = np.sqrt(np.mean(velocity_error ** 2, axis=0))
    names = list(series)
    report.csv("twenty_one_step.csv", ["step", "teat", "axis", "truth_mm", "microscribe_mm", *names],
               [[k + 1, n + 1, "xyz"[a], truth[k, n, a], data["microscribe"][k, n, a], *[series[m][k, n, a] for m in names]]
                for k in range(len(truth)) for n in range(4) for a in range(3)])
    fig, axes = new_figure(2, 2, figsize=(10, 6), sharex=True)
    steps = np.arange(1, len(truth) + 1)
    for row, teat in enumerate((0, 1)):
        for col, a in enumerate((0, 1)):
            ax = axes[row][col]
            ax.plot(steps, data["vision"][:, teat, a] - truth[:, teat, a], "k.", label="measurement")
            for name in names[1:3]:
                ax.plot(steps, series[name][:, teat, a] - truth[:, teat, a], "-" if "time" in name else "--",
                        label=name)
            ax.set_title(f"teat {teat + 1}, {'xy'[a]} axis")
            ax.set_ylabel("error (mm)")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    report.figure("fig_5_11_twenty_one_steps.png", fig)


def thesis_std(values: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(4, 3) Table 5.8's statistic: σ of (values − reference) over the last 40 steps, as Matlab's
    std() computes it (normalised by N − 1)."""
    return np.std(values[-LAST:] - reference[-LAST:], axis=0, ddof=1)


def thesis_filters(vision: np.ndarray, probe: np.ndarray, repeats: np.ndarray) -> dict[str, np.ndarray]:
    """Table 5.7's filters (i), (ii), (iii) as §6.5.3 ran them offline: one measurement covariance
    Q = cov(vision − Microscribe) (Matlab's cov(), 12×12) for all three, P₀ = 0.001·I and the two-point
    start for all three (only R changes between them), and R:
      (i)   (Bσ)(Bσ)ᵀ with σ = 1e-4;
      (ii)  cov of the repeated Microscribe readings of the stationary rig, positions and their
            successive differences;
      (iii) cov(x_M − x_sim), x_sim the noise-free model from the first vision measurement with the
            velocity that best fits the Microscribe's readings (§4.2.2, "0.99mm per iteration").
    Returns {"measurement", "kalman_i", "kalman_ii", "kalman_iii"} → (steps, 4, 3)."""
    Q = measurement_cov_from_errors(vision, probe)
    steps = np.arange(len(vision), dtype=float)
    velocity = np.polyfit(steps, probe.mean(axis=1), 1)[0]          # (3,): the teats move together
    model = constant_velocity_prediction(vision[0], velocity, len(vision))
    noises = {"kalman_i": AccelerationProcessNoise(1e-4), "kalman_ii": process_cov_from_stationary_repeats(repeats),
              "kalman_iii": process_cov_from_model_error(probe, model)}
    out = {"measurement": vision}
    for name, noise in noises.items():
        tracker = TeatTracker(noise, measurement_cov_mm2=Q, initial_cov_scale=OFFLINE_P0_SCALE)
        out[name] = np.array([tracker.update(z, float(k)).positions_mm for k, z in enumerate(vision)])
    out["_process_cov_ii"] = noises["kalman_ii"].matrix
    out["_measurement_cov"] = Q
    return out


def implied_process_sigma(ratio: float, measurement_var_mm2: float) -> float:
    """The σ (mm) of repeated stationary readings whose formulation-(ii) covariance — positions q,
    their differences 2q, cross term q — gives a steady-state filter that reduces white measurement
    noise of this variance by `ratio` on the slider's noise-free path (fixed_gain_error_cov)."""
    A, C = transition_matrix(1.0, coordinates=1), measurement_matrix(coordinates=1)
    R = np.array([[measurement_var_mm2]])

    def achieved(log_sigma: float) -> float:
        q = np.exp(2 * log_sigma)
        K = dare_gains(A, C, q * np.array([[1.0, 1.0], [1.0, 2.0]]), R).K
        return float(np.sqrt(measurement_var_mm2 / fixed_gain_error_cov(A, C, K, R)[0, 0]))

    low, high = np.log(1e-6), np.log(10.0)          # achieved() falls as σ grows
    if not achieved(high) <= ratio <= achieved(low):
        return float("nan")
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if achieved(mid) > ratio else (low, mid)
    return float(np.exp(0.5 * (low + high)))


def _compare_table_5_8(report: Report, prefix: str, std: dict[str, np.ndarray], what: str) -> None:
    for key in ("measurement", *FILTERS):
        for n in range(4):
            for a, axis in enumerate("xyz"):
                report.compare(f"{prefix}{key}.teat_{n + 1}.{axis}.sigma_mm", float(std[key][n, a]), f"table_5_8.{key}",
                               index=(n, a), better=None if key == "measurement" else "lower", what=what)


def _twenty_one_step_runs(rig: SliderRig, report: Report, ctx: ExperimentContext, runs: int) -> None:
    """Fig. 5.11's comparison over several 21-step runs (one run's per-axis counts hang on its twelve
    random two-point velocity errors): on how many of the 12 teat axes, and of the four the thesis
    plotted (teats 1 and 2, x and y), the steady-state pass's RMS error beats the time-variant pass's
    and the measurements' — against the Microscribe (the thesis's view) and the true tips."""
    plotted = [(0, 0), (0, 1), (1, 0), (1, 1)]
    counts: dict[str, list] = {}
    for r in range(runs):
        data = rig.sweep(-30.0 + 3.0 * (r % 4), 20, 3.0)
        variant, tracker = _filter(data["vision"], data["cov"], step_s=1.0, setup="thesis_lab")
        steady = _steady_pass(data["vision"], tracker.last_gain)
        start_error = np.abs((data["vision"][1] - data["vision"][0]) - (data["truth"][1] - data["truth"][0]))
        for ref in ("microscribe", "truth"):
            rms = {name: np.sqrt(np.mean((values - data[ref]) ** 2, axis=0))
                   for name, values in (("measurement", data["vision"]), ("tv", variant), ("ss", steady))}
            wins = rms["ss"] < rms["tv"]
            for key, value in ((f"steady_beats_time_variant_vs_{ref}", int(wins.sum())),
                               (f"steady_beats_measurement_vs_{ref}", int(np.sum(rms["ss"] < rms["measurement"]))),
                               (f"steady_beats_time_variant_on_plotted_axes_vs_{ref}",
                                int(sum(wins[n, a] for n, a in plotted)))):
                counts.setdefault(key, []).append(value)
            if ref == "truth":   # the axes it wins on are the ones with a good start
                counts.setdefault("start_velocity_error_mm_per_step_where_steady_wins", []).extend(start_error[wins].tolist())
                counts.setdefault("start_velocity_error_mm_per_step_where_it_loses", []).extend(start_error[~wins].tolist())
        ctx.progress(0.35 + 0.15 * (r + 1) / runs, f"21-step runs: {r + 1}/{runs}")
    summary = {key: {"per_run": values, "mean": float(np.mean(values))} if "velocity" not in key else
               {"median": float(np.median(values)) if values else float("nan"), "count": len(values)}
               for key, values in counts.items()}
    summary["runs"] = runs
    report.values["twenty_one_step_runs"] = summary
    report.table(f"21 steps over {runs} runs, the lab's filter: axes on which the steady-state pass's RMS error beats ...",
                 ["against", "the time-variant pass (of 12)", "the measurements (of 12)", "time-variant, of the 4 plotted in Fig. 5.11"],
                 [[ref, summary[f"steady_beats_time_variant_vs_{ref}"]["mean"], summary[f"steady_beats_measurement_vs_{ref}"]["mean"],
                   summary[f"steady_beats_time_variant_on_plotted_axes_vs_{ref}"]["mean"]] for ref in ("microscribe", "truth")],
                 source="Fig. 5.11")


def _hundred_one_step_test(rig: SliderRig, report: Report, seed: int) -> dict:
    data = rig.sweep(-50.0, STEPS - 1, 1.0)
    repeats_play, repeats = rig.stationary_repeats(-50.0)
    truth, vision, probe = data["truth"], data["vision"], data["microscribe"]
    est = thesis_filters(vision, probe, repeats)
    header = ["series"] + [f"T{n + 1} {a}" for n in range(4) for a in "xyz"]
    labels = {"measurement": "measurement", "kalman_i": "(i) (Bσ)(Bσ)ᵀ, σ 1e-4", "kalman_ii": "(ii) cov(x_M(0))",
              "kalman_iii": "(iii) cov(x_M − x_sim)"}
    keys = ("measurement", *FILTERS)
    # 1. Table 5.8 as the thesis computed it: σ of (estimate − Microscribe reading), last 40 steps.
    std = {k: thesis_std(est[k], probe) for k in keys}
    _compare_table_5_8(report, "", std, "σ of (estimate − Microscribe reading), last 40 steps (Table 5.8's statistic; "
                                        "§6.5.3's filters: Q = cov(vision − Microscribe), P₀ = 0.001·I, two-point start)")
    report.table("101 steps: σ of (estimate − Microscribe reading), last 40 steps, mm — Table 5.8's statistic",
                 header, [[labels[k], *std[k].reshape(-1)] for k in keys], source="Table 5.8")
    # 2. The same filters against the true tips: what they really achieve (no probe noise under it).
    std_truth = {k: thesis_std(est[k], truth) for k in keys}
    _compare_table_5_8(report, "vs_truth.", std_truth, "σ of (estimate − true tip), last 40 steps, the same filters")
    # Ours (two-point P₀, RTS, fixed DARE gain, particle filter) from the tracking benchmark's run_filters.
    ours = run_filters({"truth": truth, "vision": vision, "microscribe": probe, "repeats": repeats}, seed)
    our_labels = {"kalman_i": "ours: (i) with the exact two-point P0", "kalman_i_rts": "ours: (i) RTS-smoothed",
                  "steady_state_dare": "ours: fixed DARE gain from step 2", "particle": "ours: particle filter"}
    for name, key in (("kalman_i", "ours_kalman_i_two_point"), ("kalman_i_rts", "ours_kalman_i_rts")):
        s = thesis_std(ours[name], truth)
        for n in range(4):
            for a, axis in enumerate("xyz"):
                report.compare(f"vs_truth.{key}.teat_{n + 1}.{axis}.sigma_mm", float(s[n, a]), "table_5_8.kalman_i",
                               index=(n, a), better="lower", what="σ of (estimate − true tip), last 40 steps")
    report.table("101 steps: σ of the error against the TRUE tips, last 40 steps, mm", header,
                 [[labels[k], *std_truth[k].reshape(-1)] for k in keys]
                 + [[label, *thesis_std(ours[name], truth).reshape(-1)] for name, label in our_labels.items()],
                 source="Table 5.8")
    # 3. The world's probe as configured (the tip's play in the 2 mm hole on every reading): every
    # filter rebuilt from those readings and scored against them.
    probe_play = data["microscribe_hole_play"]
    est_play = thesis_filters(vision, probe_play, repeats_play)
    std_play = {k: thesis_std(est_play[k], probe_play) for k in keys}
    _compare_table_5_8(report, "with_hole_play.", std_play,
                       "Table 5.8's statistic with the world's probe as configured (hole_play_mm on every reading)")
    report.table("101 steps: Table 5.8's statistic with the world's probe as configured (tip play on every reading), mm",
                 header, [[labels[k], *std_play[k].reshape(-1)] for k in keys], source="Table 5.8")
    # How much better: the reduction (measurement σ / estimate σ), ours beside the thesis's.
    thesis = {k: np.array(report.numbers.raw(f"table_5_8.{k}")) for k in keys}
    reduction_rows = []
    for name in FILTERS:
        r_ours, r_thesis = std["measurement"] / std[name], thesis["measurement"] / thesis[name]
        reduction_rows.append([labels[name], float(r_ours.mean()), float(r_ours.min()), float(r_thesis.mean()),
                               float(r_thesis.min())])
        report.values[f"{name}_reduction_mean"] = float(r_ours.mean())
        report.values[f"{name}_sigma_mean_mm"] = {"ours": float(std[name].mean()), "thesis": float(thesis[name].mean()),
                                                  "ours_with_hole_play": float(std_play[name].mean()),
                                                  "ours_vs_truth": float(std_truth[name].mean())}
    report.table("101 steps: σ reduction (measurement σ / estimate σ) over the 12 teat axes, Table 5.8's statistic",
                 ["filter", "ours mean", "ours min", "thesis mean", "thesis min"], reduction_rows, source="Table 5.8")
    report.values["mean_nis_kalman_i"] = float(ours["_nis"][0])
    # Filter (ii): the σ of stationary readings that would give the thesis's reduction at steady state.
    Q = est["_measurement_cov"]
    q_ii = np.diag(est["_process_cov_ii"])[:12].reshape(4, 3)
    implied = np.array([[implied_process_sigma(thesis["measurement"][n, a] / thesis["kalman_ii"][n, a],
                                               float(Q[3 * n + a, 3 * n + a])) for a in range(3)] for n in range(4)])
    report.values["kalman_ii_repeat_sigma_mm"] = {"ours": np.sqrt(q_ii), "implied_by_thesis_reduction": implied}
    # §6.5.3 prints σ = 0.0001 and, later, 0.001 for filter (i): both, against the Microscribe.
    for sigma in (1e-4, 1e-3):
        e = _thesis_offline_i(vision, probe, sigma)
        report.values[f"kalman_i_sigma_{sigma:g}_vs_microscribe_sigma_mm"] = thesis_std(e, probe)
    report.csv("hundred_one_step.csv", ["step", "teat", "axis", "truth_mm", "microscribe_mm", *keys[1:],
                                        *[f"ours_{n}" for n in our_labels]],
               [[k + 1, n + 1, "xyz"[a], truth[k, n, a], probe[k, n, a], *[est[name][k, n, a] for name in keys[1:]],
                 *[ours[name][k, n, a] for name in our_labels]]
                for k in range(len(truth)) for n in range(4) for a in range(3)])
    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    steps = np.arange(1, len(truth) + 1)
    for ax, name, label in zip(axes, FILTERS, ("(a) (Bσ)(Bσ)ᵀ", "(b) cov(x_M(0))", "(c) cov(x_M − x_sim)")):
        ax.plot(steps, vision[:, 0, 1] - probe[:, 0, 1], "k.", ms=3, label="measurement")
        ax.plot(steps, est[name][:, 0, 1] - probe[:, 0, 1], "-", label=labels[name])
        ax.set_ylabel("error vs Microscribe (mm)")
        ax.set_title(f"teat 1, y axis: {label}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1].set_xlabel("step")
    report.figure("fig_5_12_hundred_steps.png", fig)
    return data


HOLE_PLAY_SCAN_MM = (0.0, 0.1, 0.2, 0.3, 0.5)


def _hole_play_scan(rig: SliderRig, report: Report, data: dict, seed: int) -> None:
    """Table 5.8's y rows against the probe tip's per-reading play in the 2 mm hole (§6.3.2): the same
    vision data, the Microscribe's readings (and the 20 stationary repeats) re-drawn by a probe like
    the world's with each play radius, every filter rebuilt from them. On y the vision error is
    smallest, so these rows show the probe's own noise. (An explanation, not a fit: the experiment's
    probe stays at Tables 6.2/6.3.)"""
    world_probe = rig.lab.world.microscribe
    truth, vision = data["truth"], data["vision"]
    rows, values = [], {"configured_mm": world_probe.hole_play_mm}
    thesis = {k: np.array(report.numbers.raw(f"table_5_8.{k}"))[:, 1].mean() for k in ("measurement", *FILTERS)}
    for play in sorted({*HOLE_PLAY_SCAN_MM, world_probe.hole_play_mm}):
        probe = Microscribe(world_probe.base_robot_mm, seed=seed + int(1000 * play) + 7,
                            near_distance_mm=world_probe.near_distance_mm, hole_play_mm=play)
        readings = np.array([probe.measure_robot(t, in_hole=True) for t in truth])
        repeats = np.array([probe.measure_robot(truth[0], in_hole=True) for _ in range(20)])
        est = thesis_filters(vision, readings, repeats)
        y = {k: float(thesis_std(est[k], readings)[:, 1].mean()) for k in ("measurement", *FILTERS)}
        values[f"{play:g}"] = y
        rows.append([f"{play:g}", *[y[k] for k in ("measurement", *FILTERS)]])
    rows.append(["thesis (Table 5.8)", *[float(thesis[k]) for k in ("measurement", *FILTERS)]])
    report.values["hole_play_scan_y_sigma_mean_mm"] = {**values, "thesis": thesis}
    report.table("101 steps: Table 5.8's y σ (mean of the four teats, mm) against the probe tip's play radius "
                 "in the hole (mm); world.toml has hole_play_mm = "
                 f"{world_probe.hole_play_mm:g}", ["play radius mm", "measurement", "(i)", "(ii)", "(iii)"], rows,
                 source="Table 5.8")


def _thesis_offline_i(vision: np.ndarray, probe: np.ndarray, sigma: float = 1e-4, *, diagonal: bool = False) -> np.ndarray:
    """Filter (i) as §6.5.3 ran it offline: Q = cov(vision − Microscribe) (12×12, Matlab's cov()),
    (Bσ)(Bσ)ᵀ, P₀ = 0.001·I, two-point start. diagonal: keep only cov()'s variances."""
    Q = measurement_cov_from_errors(vision, probe)
    if diagonal:
        Q = np.diag(np.diag(Q))
    tracker = TeatTracker(AccelerationProcessNoise(sigma), measurement_cov_mm2=Q, initial_cov_scale=OFFLINE_P0_SCALE)
    return np.array([tracker.update(z, float(k)).positions_mm for k, z in enumerate(vision)])


OVERSHOOT_CASES = (("probe", "Q = cov() of vision − Microscribe (Table 6.2/6.3 probe: the thesis's)", "microscribe", False),
                   ("probe_hole_play", "the same with the world's probe as configured (tip play on every reading)",
                    "microscribe_hole_play", False),
                   ("diagonal", "Q = cov()'s variances only (no cross terms)", "microscribe", True))


def _overshoot_runs(rig: SliderRig, report: Report, ctx: ExperimentContext, runs: int, first: dict) -> None:
    """Fig. 5.12a's "overshoot in error magnitude seen in the first 10-15 iterations" (§6.5.3) over
    several 101-step runs. The thesis read it off one run's plot (teat 1, y), so the compared figure
    is that one-run figure's median over the runs (with its quartiles): the last step at which
    |error| is off its final level by more than half its largest excursion. The error is taken
    against the true tip, a noiseless stand-in for the eye reading the plot: against the probe's
    readings the half-excursion rule also fires on the probe's own jitter once the overshoot is
    small. The same rule on the runs' mean |error| curve (its tail set by the slowest runs) is
    compared too."""
    errors = {key: [] for key, *_ in OVERSHOOT_CASES}
    for r in range(runs):
        data = first if r == 0 else rig.sweep(-50.0 + 2.0 * (r % 5), STEPS - 1, 1.0)
        for key, _, probe, diagonal in OVERSHOOT_CASES:
            est = _thesis_offline_i(data["vision"], data[probe], diagonal=diagonal)
            errors[key].append(np.abs(est[:, 0, 1] - data["truth"][:, 0, 1]))
        ctx.progress(0.6 + 0.35 * (r + 1) / runs, f"Fig. 5.12a overshoot: run {r + 1}/{runs}")
    summary = {}
    for key, values in errors.items():
        values = np.array(values)
        ends = [overshoot_end_step(v, LAST) for v in values]
        peaks = [int(np.argmax(np.abs(v - v[-LAST:].mean())) + 1) for v in values]
        mean = values.mean(axis=0)
        summary[key] = {"per_run_end_step_median": float(np.median(ends)),
                        "per_run_end_step_quartiles": [float(np.percentile(ends, 25)), float(np.percentile(ends, 75))],
                        "per_run_peak_step_median": float(np.median(peaks)), "per_run_end_steps": ends,
                        "mean_curve_end_step": overshoot_end_step(mean, LAST), "mean_curve_peak_step": int(np.argmax(mean) + 1),
                        "mean_curve_peak_mm": float(mean.max()), "runs": len(values), "mean_abs_error_mm": mean}
    report.values["fig_5_12a_overshoot"] = summary
    what = (f"teat 1 y, filter (i) (§6.5.3), |error|, median over {runs} 101-step runs of one run's last "
            "step off its final level by more than half its largest excursion")
    for suffix, key, extra in (("", "probe", ""), ("_hole_play", "probe_hole_play", "; the world's probe as configured"),
                               ("_diagonal_q", "diagonal", "; Q = cov()'s variances only")):
        report.compare(f"kalman_i.teat_1.y.overshoot_end_step{suffix}", summary[key]["per_run_end_step_median"],
                       "fig_5_12.settling_steps", what=what + extra, better="lower")
    report.compare("kalman_i.teat_1.y.overshoot_end_step_of_mean_curve", summary["probe"]["mean_curve_end_step"],
                   "fig_5_12.settling_steps", what=f"the same rule on the mean |error| over {runs} runs", better="lower")
    # "in the first 10-15 iterations" is where the overshoot lies, not where it peaks: the peak step
    # (per_run_peak_step_median) is a value only; the end step is also set beside the range's low end.
    report.compare("kalman_i.teat_1.y.overshoot_end_step_vs_low_end", summary["probe"]["per_run_end_step_median"],
                   "fig_5_12.settling_steps_low", what=what)
    report.table(f"Fig. 5.12a: filter (i)'s overshoot (teat 1, y, |error|) over {runs} runs; thesis: "
                 "'the first 10-15 iterations'",
                 ["Q (measurement covariance)", "end step, per-run median", "quartiles", "peak step, per-run median",
                  "end step of the mean |error| curve", "its peak mm"],
                 [[label, summary[key]["per_run_end_step_median"], "–".join(f"{q:g}" for q in summary[key]["per_run_end_step_quartiles"]),
                   summary[key]["per_run_peak_step_median"], summary[key]["mean_curve_end_step"], summary[key]["mean_curve_peak_mm"]]
                  for key, label, *_ in OVERSHOOT_CASES], source="Fig. 5.12")


def _thesis_gain_check(report: Report) -> None:
    """§4.4.2's simulation matrices reproduce the thesis's printed gains: eq. 4.19 and Table 4.1."""
    A, C = transition_matrix(1.0, coordinates=1), measurement_matrix(coordinates=1)
    B = noise_input_matrix(1.0, coordinates=1) * LAB_PROCESS_SIGMA
    for steps, ref in ((100, "eq_4_19"), (1000, "tzafestas")):
        K = run_in_gains(A, C, B @ B.T, [[LAB_MEASUREMENT_SIGMA_MM ** 2]], LAB_P0_SCALE * np.eye(2), steps).K.ravel()
        for i, state in enumerate(("position", "velocity")):
            report.compare(f"run_in_gain_{steps}_steps.{state}", float(K[i]), f"table_4_1.{ref}" if ref == "tzafestas" else "eq_4_19.gain", index=i,
                           what=f"K after {steps} time-variant steps with P₀ = I, σ_meas 0.2 mm, σ_proc 1e-7 (§4.4.2)")


def overshoot_end_step(error: np.ndarray, last: int) -> int:
    """1-based last step at which the error is off its final level (mean of the last `last` steps)
    by more than half its largest excursion: where the initial overshoot ends."""
    excursion = np.abs(error - error[-last:].mean())
    return int(np.flatnonzero(excursion > 0.5 * excursion.max())[-1] + 1)


def run(ctx: ExperimentContext) -> Report:
    report = Report(NAME, DESCRIPTION, ctx.seed)
    sigma = float(ctx.param("click_sigma_px", 0.6))
    runs = int(ctx.param("runs", 5 if ctx.quick else int(report.numbers.raw("fig_5_10.runs"))))
    overshoot_runs = int(ctx.param("overshoot_runs", 2 if ctx.quick else 12))
    twenty_one_runs = int(ctx.param("twenty_one_runs", 2 if ctx.quick else 10))
    lab = open_lab(seed=ctx.seed, config_path=ctx.config_path)
    try:
        lab.world.use_rig()
        rig = SliderRig(lab, np.random.default_rng([ctx.seed, 55]), sigma, ctx.param("method", None))
        _six_step_test(rig, report, ctx, runs)
        ctx.progress(0.35, "21-step run")
        _twenty_one_step_test(rig, report)
        _twenty_one_step_runs(rig, report, ctx, twenty_one_runs)
        ctx.progress(0.5, "101-step run and the filters")
        first = _hundred_one_step_test(rig, report, ctx.seed)
        _hole_play_scan(rig, report, first, ctx.seed)
        _overshoot_runs(rig, report, ctx, overshoot_runs, first)
        _thesis_gain_check(report)
    finally:
        lab.close()
    report.values.update({"click_sigma_px": sigma, "runs": runs})
    _explain(report)
    return report


def _explain(report: Report) -> None:
    """The notes: how each figure was computed, and why what still differs from the thesis differs."""
    v = report.values
    report.note("Table 5.8 (keys <filter>.teat_n.<axis>.sigma_mm) is the thesis's statistic: σ (Matlab's std(), N − 1) of "
                "estimate − Microscribe reading over the last 40 of 101 steps, filters as §6.5.3 ran them — one Q = cov(vision "
                "− Microscribe) for all three, P₀ = 0.001·I and the two-point start for all three (Table 5.7 changes only R), "
                "(i) σ = 1e-4 (§6.5.3 prints both 0.0001 and 0.001: kalman_i_sigma_* below), (iii)'s x_sim from the first "
                "vision measurement with the velocity fitted to the Microscribe (§4.2.2). vs_truth.* are the same filters "
                "against the true tips; with_hole_play.* rebuild and score them on the world's probe as configured. "
                "Six and 21 steps use the triangulation's own per-frame covariance for 'ours'.")
    scan = dict(v["hole_play_scan_y_sigma_mean_mm"])
    play = scan.pop("configured_mm")
    fit = min((k for k in scan if k != "thesis"),
              key=lambda k: sum((scan[k][n] - scan["thesis"][n]) ** 2 for n in ("measurement", *FILTERS)))
    report.note("The probe here has Tables 6.2/6.3's noise and no per-reading play of the tip in the 2 mm hole: §6.3.2 "
                "raises that play (\"up to 1mm\") as a cause of the errors' non-zero means, i.e. an offset. Per reading, "
                f"world.toml's hole_play_mm puts Table 5.8's y rows (mean of the teats) at {scan[f'{play:g}']['measurement']:.2f} "
                f"/ {scan[f'{play:g}']['kalman_i']:.2f} mm for measurement / (i) against the thesis's "
                f"{scan['thesis']['measurement']:.2f} / {scan['thesis']['kalman_i']:.2f} (play {play:g} mm, table 'y σ against "
                f"the probe tip's play'); of the radii tried, {fit} mm comes closest on all four y rows.")
    implied = np.array(v["kalman_ii_repeat_sigma_mm"]["implied_by_thesis_reduction"])
    ours_q = np.array(v["kalman_ii_repeat_sigma_mm"]["ours"])
    ii = v["kalman_ii_sigma_mean_mm"]
    thesis_ratio = (np.array(report.numbers.raw("table_5_8.measurement")) / np.array(report.numbers.raw("table_5_8.kalman_ii")))
    xz_implied, xz_ours = float(np.nanmedian(implied[:, [0, 2]])), float(np.median(ours_q[:, [0, 2]]))
    report.note(f"Filter (ii) (mean σ {ii['ours']:.3f} mm, thesis {ii['thesis']:.3f}): its R is the scatter of the repeated "
                f"stationary readings, and at steady state the thesis's x/z reductions ({thesis_ratio[:, [0, 2]].min():.1f}–"
                f"{thesis_ratio[:, [0, 2]].max():.1f}×) need that scatter to be ≈{xz_implied:.3f} mm (median over teats, "
                f"kalman_ii_repeat_sigma_mm) — {xz_ours / xz_implied:.0f}× below its own probe's Table 6.2/6.3 repeatability, "
                f"which ours has ({xz_ours:.2f} mm) — while its small "
                f"y reductions need ≈{np.nanmedian(implied[:, 1]):.2f} mm on y (the slider's re-setting; ours is exact, "
                f"{np.median(ours_q[:, 1]):.2f} mm). So our (ii) follows the x/z measurements more and smooths y more than the "
                "thesis's, and no documented setting reconciles both.")
    over = v["fig_5_12a_overshoot"]
    report.note("Fig. 5.12a: teat 1's y overshoot comes from the two-point velocity error (0.2–0.3 mm/step on y, more on "
                "x/z) held by P₀ = 0.001·I; Matlab's full cov() Q has x–y and y–z cross terms of sampling noise (~1e-2 mm², "
                "the 'very small values' of §6.5.3) that carry the larger x/z start-up errors into y. One run's overshoot "
                f"ends at step {over['probe']['per_run_end_step_median']:g} (median; quartiles "
                f"{over['probe']['per_run_end_step_quartiles'][0]:g}–{over['probe']['per_run_end_step_quartiles'][1]:g}) "
                f"with the full Q and {over['diagonal']['per_run_end_step_median']:g} with its variances only: the thesis's "
                "one run at 10–15 lies within our run-to-run spread, so a single run cannot settle the difference.")
    runs21 = v["twenty_one_step_runs"]
    report.note("21 steps (Fig. 5.11): the second pass as §5.5.2 describes it — the same two-point start, the time-variant "
                "pass's final gain K ≈ [0.19, 0.016] held fixed — has closed-loop poles at |z| ≈ 0.90, a ≈10-step memory, "
                f"so it beats the time-variant pass only where the two-point velocity error happens to be small (median "
                f"{runs21['start_velocity_error_mm_per_step_where_steady_wins']['median']:.2f} mm/step there vs "
                f"{runs21['start_velocity_error_mm_per_step_where_it_loses']['median']:.2f} elsewhere): on "
                f"{runs21['steady_beats_time_variant_on_plotted_axes_vs_microscribe']['mean']:.1f} of the 4 axes Fig. 5.11 "
                f"plots per run on average over {runs21['runs']} runs (against the Microscribe), where the thesis saw "
                "improvements on two. Started with the slider's true velocity (a what-if, not the thesis's), the same gain "
                f"beats the time-variant pass on {v['twenty_one_step_per_axis']['what-if_vs_truth']['steady_better_than_time_variant']} "
                "of 12 axes: the thesis's benefit needs a better start than the two-point difference it describes.")
    report.note("Six and 21 steps run the lab's filter with §4.4.2's matrices (P₀ = I, σ_meas 0.2 mm, σ_proc 1e-7; "
                "the run-in of exactly these reproduces eq. 4.19 and Table 4.1's gains, run_in_gain_*). The printed "
                "P₀ = 0.001·I is §6.5.3's offline 101-step choice; applied to the short runs (column 'thesis_offline_p0') it "
                "trusts a two-point velocity that is off by ≈1 mm/step and drifts.")
    report.note("Our slider sets exact whole millimetres and our calibration equals the true cameras, so the true y path is "
                "exactly linear and our vision errors have near-zero means; the thesis's had biases (Table 5.6), which a "
                "Kalman filter cannot remove.")


DESCRIPTION = ("§5.5: the slider rig — six steps × twenty runs, the 21-step run with time-variant and steady-state "
               "gains (Fig. 5.11), the 101-step run with filters (i), (ii), (iii) (Table 5.8, Fig. 5.12).")

EXPERIMENTS = [Experiment(NAME, DESCRIPTION, run, needs_truth=True,
                          hardware_note="it needs the Microscribe's readings and the slider's true positions; "
                                        "Mothership has no Microscribe driver",
                          params=("click_sigma_px", "runs", "method", "overshoot_runs", "twenty_one_runs"))]
