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
3. 101 steps (Table 5.8, Fig. 5.12): 100 moves of 1 mm; filters (i), (ii), (iii) of Table 5.7 and
   our others, computed by the tracking benchmark's `run_filters` (one computation for both),
   σ of the error over the last 40 steps.

`method` (param): the triangulation, "midpoint" or "optimal"; by default the console's own default.
σ_click defaults to 0.6 px: with it the measurement σ lands on Table 5.8's first row (§6.3.2 says
"about one pixel", which on this rig gives ≈1.6× the thesis's measurement σ; `click_sigma_px=1`).
"""

from __future__ import annotations

import numpy as np

from core.tracking import (AccelerationProcessNoise, SteadyStateFilter, TeatTracker, closed_loop_poles,
                           measurement_cov_from_errors, run_in_gains)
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
        return {"truth": np.array(truth), "vision": np.array(vision), "cov": np.array(covs),
                "microscribe": np.array(probe), "microscribe_no_play": np.array(still)}

    def stationary_repeats(self, reading_mm: float, count: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """(count, 4, 3) Microscribe readings of the rig at one reading, moved away and back between:
        (as the world's probe reads, the same without the tip's play in the hole)."""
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


def _hundred_one_step_test(rig: SliderRig, report: Report, seed: int) -> dict:
    data = rig.sweep(-50.0, STEPS - 1, 1.0)
    repeats, repeats_still = rig.stationary_repeats(-50.0)
    run = {"truth": data["truth"], "vision": data["vision"], "microscribe": data["microscribe"], "repeats": repeats}
    estimates = run_filters(run, seed)
    truth = data["truth"]
    std = {name: np.std(values[-LAST:] - truth[-LAST:], axis=0) for name, values in estimates.items()
           if not name.startswith("_")}
    rows = []
    # (i) as the thesis ran it had P0 = 0.001·I; ours starts from the exact two-point covariance.
    compared = (("measurement", "measurement", "measurement"), ("kalman_i", "kalman_i_thesis_p0", "kalman_i"),
                ("kalman_ii", "kalman_ii", "kalman_ii"), ("kalman_iii", "kalman_iii", "kalman_iii"),
                ("ours_kalman_i_two_point", "kalman_i", "kalman_i"), ("ours_kalman_i_rts", "kalman_i_rts", "kalman_i"))
    for key, name, ref in compared:
        for n in range(4):
            for a, axis in enumerate("xyz"):
                report.compare(f"{key}.teat_{n + 1}.{axis}.sigma_mm", float(std[name][n, a]), f"table_5_8.{ref}",
                               index=(n, a), better=None if name == "measurement" else "lower")
    labels = {"measurement": "measurement", "kalman_i_thesis_p0": "(i) (Bσ)(Bσ)ᵀ, P0 = 0.001·I as the thesis",
              "kalman_ii": "(ii) cov(x_M(0))", "kalman_iii": "(iii) cov(x_M − x_sim)",
              "kalman_i": "ours: (i) with the exact two-point P0", "kalman_i_rts": "ours: (i) RTS-smoothed",
              "steady_state_dare": "ours: fixed DARE gain from step 2", "particle": "ours: particle filter"}
    for name, label in labels.items():
        rows.append([label, *std[name].reshape(-1)])
    header = ["series"] + [f"T{n + 1} {a}" for n in range(4) for a in "xyz"]
    report.table("101 steps: σ of the error (against the TRUE tips) over the last 40 steps, mm", header, rows,
                 source="Table 5.8")
    # The thesis's errors were against the Microscribe's readings, whose own noise (Tables 6.2/6.3 and
    # the tip's play in the hole) puts a floor under them; the same statistic computed that way:
    probe = data["microscribe"]
    std_probe = {name: np.std(estimates[name][-LAST:] - probe[-LAST:], axis=0)
                 for name in ("measurement", "kalman_i_thesis_p0", "kalman_ii", "kalman_iii")}
    probe_rows = []
    for key, name in (("measurement", "measurement"), ("kalman_i", "kalman_i_thesis_p0"), ("kalman_ii", "kalman_ii"),
                      ("kalman_iii", "kalman_iii")):
        for n in range(4):
            for a, axis in enumerate("xyz"):
                report.compare(f"vs_microscribe.{key}.teat_{n + 1}.{axis}.sigma_mm", float(std_probe[name][n, a]),
                               f"table_5_8.{key}", index=(n, a), better=None if key == "measurement" else "lower",
                               what="σ of (estimate − Microscribe reading), last 40 steps, as the thesis computed it")
        probe_rows.append([labels[name], *std_probe[name].reshape(-1)])
    report.table("101 steps: σ of (estimate − Microscribe reading), last 40 steps, mm — the thesis's statistic",
                 header, probe_rows, source="Table 5.8")
    # How much better: the reduction (measurement σ / estimate σ), ours beside the thesis's.
    thesis = {name: np.array(report.numbers.raw(f"table_5_8.{name}")) for name in ("measurement", *FILTERS)}
    reduction_rows = []
    for name, ref in (("kalman_i_thesis_p0", "kalman_i"), ("kalman_ii", "kalman_ii"), ("kalman_iii", "kalman_iii"),
                      ("kalman_i", "kalman_i"), ("kalman_i_rts", "kalman_i"), ("particle", None)):
        ours = std["measurement"] / std[name]
        theirs = thesis["measurement"] / thesis[ref] if ref else np.full((4, 3), np.nan)
        reduction_rows.append([labels[name], float(ours.mean()), float(ours.min()),
                               float(np.mean(theirs)) if ref else float("nan"),
                               float(np.min(theirs)) if ref else float("nan")])
        report.values[f"{name}_reduction_mean"] = float(ours.mean())
    report.table("101 steps: σ reduction (measurement σ / estimate σ) over the 12 teat axes",
                 ["filter", "ours mean", "ours min", "thesis mean", "thesis min"], reduction_rows, source="Table 5.8")
    report.values["mean_nis_kalman_i"] = float(estimates["_nis"][0])
    # Fig. 5.12a: the thesis-P0 filter (i) overshoots over its first 10-15 iterations, then settles.
    error = estimates["kalman_i_thesis_p0"][:, 0, 1] - truth[:, 0, 1]
    report.values["kalman_i_teat_1_y_overshoot_end_step_this_run"] = overshoot_end_step(error, LAST)
    report.csv("hundred_one_step.csv", ["step", "teat", "axis", "truth_mm", *[n for n in std]],
               [[k + 1, n + 1, "xyz"[a], truth[k, n, a], *[estimates[name][k, n, a] for name in std]]
                for k in range(len(truth)) for n in range(4) for a in range(3)])
    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    steps = np.arange(1, len(truth) + 1)
    for ax, name, label in zip(axes, ("kalman_i_thesis_p0", "kalman_ii", "kalman_iii"), ("(a) (Bσ)(Bσ)ᵀ", "(b) cov(x_M(0))", "(c) cov(x_M − x_sim)")):
        ax.plot(steps, estimates["measurement"][:, 0, 1] - truth[:, 0, 1], "k.", ms=3, label="measurement")
        ax.plot(steps, estimates[name][:, 0, 1] - truth[:, 0, 1], "-", label=labels[name])
        ax.set_ylabel("error (mm)")
        ax.set_title(f"teat 1, y axis: {label}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1].set_xlabel("step")
    report.figure("fig_5_12_hundred_steps.png", fig)
    # §6.5.3 prints σ = 0.0001 and, later, 0.001 for filter (i): both, against the Microscribe.
    for sigma in (1e-4, 1e-3):
        est = _thesis_offline_i(data["vision"], probe, sigma)
        report.values[f"kalman_i_sigma_{sigma:g}_vs_microscribe_sigma_mm"] = np.std(est[-LAST:] - probe[-LAST:], axis=0)
    # Table 5.8's y row bounds the probe's own noise: filter (i)'s y σ against the Microscribe is 0.10
    # mm (teats 1, 2) though the filter follows a straight slider path — so the probe read y to ≲ 0.1 mm.
    # Our probe adds the tip's play in the 2 mm hole (σ ≈ play/2 per horizontal axis); without it:
    still = data["microscribe_no_play"]
    no_play = run_filters({"truth": truth, "vision": data["vision"], "microscribe": still, "repeats": repeats_still}, seed)
    no_play_rows = []
    for key, name in (("measurement", "measurement"), ("kalman_i", "kalman_i_thesis_p0"), ("kalman_ii", "kalman_ii"),
                      ("kalman_iii", "kalman_iii")):
        std_still = np.std(no_play[name][-LAST:] - still[-LAST:], axis=0)
        for n in range(4):
            for a, axis in enumerate("xyz"):
                report.compare(f"vs_microscribe_no_hole_play.{key}.teat_{n + 1}.{axis}.sigma_mm", float(std_still[n, a]),
                               f"table_5_8.{key}", index=(n, a), better=None if key == "measurement" else "lower",
                               what="σ of (estimate − Microscribe reading), the probe with Table 6.2/6.3 noise only "
                                    "(its readings also give Q and (ii)/(iii)'s process covariances)")
        no_play_rows.append([labels[name], *std_still.reshape(-1)])
    report.table("101 steps: σ of (estimate − Microscribe reading), last 40 steps, mm — the probe without the tip's play",
                 header, no_play_rows, source="Table 5.8")
    return data


def _thesis_offline_i(vision: np.ndarray, probe: np.ndarray, sigma: float = 1e-4, *, diagonal: bool = False) -> np.ndarray:
    """Filter (i) as §6.5.3 ran it offline: Q = cov(vision − Microscribe) (12×12, Matlab's cov()),
    (Bσ)(Bσ)ᵀ, P₀ = 0.001·I, two-point start. diagonal: keep only cov()'s variances."""
    Q = measurement_cov_from_errors(vision, probe)
    if diagonal:
        Q = np.diag(np.diag(Q))
    tracker = TeatTracker(AccelerationProcessNoise(sigma), measurement_cov_mm2=Q, initial_cov_scale=OFFLINE_P0_SCALE)
    return np.array([tracker.update(z, float(k)).positions_mm for k, z in enumerate(vision)])


OVERSHOOT_CASES = (("probe", "cov() of vision − Microscribe as configured (hole play)", "microscribe", False),
                   ("probe_no_play", "cov() of vision − Microscribe without hole play", "microscribe_no_play", False),
                   ("diagonal_no_play", "its variances only (no cross terms)", "microscribe_no_play", True))


def _overshoot_runs(rig: SliderRig, report: Report, ctx: ExperimentContext, runs: int, first: dict) -> None:
    """Fig. 5.12a's overshoot ('the first 10-15 iterations') over several 101-step runs. One run's
    figure depends on its one random two-point velocity error, so the compared figure is taken on
    the mean |error| over the runs (teat 1, y): its peak step and the last step at which it is off
    its final level by more than half its largest excursion."""
    errors = {key: [] for key, *_ in OVERSHOOT_CASES}
    for r in range(runs):
        data = first if r == 0 else rig.sweep(-50.0 + 2.0 * (r % 5), STEPS - 1, 1.0)
        truth = data["truth"]
        for key, _, probe, diagonal in OVERSHOOT_CASES:
            est = _thesis_offline_i(data["vision"], data[probe], diagonal=diagonal)
            errors[key].append(np.abs(est[:, 0, 1] - truth[:, 0, 1]))
        ctx.progress(0.6 + 0.35 * (r + 1) / runs, f"Fig. 5.12a overshoot: run {r + 1}/{runs}")
    summary = {}
    for key, values in errors.items():
        values = np.array(values)
        mean = values.mean(axis=0)
        summary[key] = {"ensemble_end_step": overshoot_end_step(mean, LAST), "ensemble_peak_step": int(np.argmax(mean) + 1),
                        "ensemble_peak_mm": float(mean.max()),
                        "per_run_end_step_median": float(np.median([overshoot_end_step(v, LAST) for v in values])),
                        "runs": len(values), "mean_abs_error_mm": mean}
    report.values["fig_5_12a_overshoot"] = summary
    what = (f"teat 1 y, filter (i) in §6.5.3's setup, mean |error| over {runs} 101-step runs: last step off its final level "
            "by more than half its largest excursion")
    report.compare("kalman_i.teat_1.y.overshoot_end_step", summary["probe"]["ensemble_end_step"], "fig_5_12.settling_steps",
                   what=what, better="lower")
    report.compare("kalman_i.teat_1.y.overshoot_end_step_no_hole_play", summary["probe_no_play"]["ensemble_end_step"],
                   "fig_5_12.settling_steps", what=what + "; Microscribe without the tip's play in the hole", better="lower")
    report.compare("kalman_i.teat_1.y.overshoot_end_step_diagonal_q", summary["diagonal_no_play"]["ensemble_end_step"],
                   "fig_5_12.settling_steps", what=what + "; Q = cov()'s variances only", better="lower")
    report.compare("kalman_i.teat_1.y.overshoot_peak_step", summary["probe"]["ensemble_peak_step"],
                   "fig_5_12.settling_steps_low", what=f"teat 1 y, filter (i) (§6.5.3), step of the largest mean |error| over {runs} runs")
    report.table(f"Fig. 5.12a: filter (i)'s overshoot (teat 1, y), mean |error| over {runs} runs; thesis: 'the first 10-15 iterations'",
                 ["Q (measurement covariance)", "peak step", "peak mm", "end step", "per-run end, median"],
                 [[label, summary[key]["ensemble_peak_step"], summary[key]["ensemble_peak_mm"], summary[key]["ensemble_end_step"],
                   summary[key]["per_run_end_step_median"]] for key, label, *_ in OVERSHOOT_CASES], source="Fig. 5.12")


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
    overshoot_runs = int(ctx.param("overshoot_runs", 2 if ctx.quick else 10))
    lab = open_lab(seed=ctx.seed, config_path=ctx.config_path)
    try:
        lab.world.use_rig()
        rig = SliderRig(lab, np.random.default_rng([ctx.seed, 55]), sigma, ctx.param("method", None))
        _six_step_test(rig, report, ctx, runs)
        ctx.progress(0.35, "21-step run")
        _twenty_one_step_test(rig, report)
        ctx.progress(0.5, "101-step run and the filters")
        first = _hundred_one_step_test(rig, report, ctx.seed)
        _overshoot_runs(rig, report, ctx, overshoot_runs, first)
        _thesis_gain_check(report)
    finally:
        lab.close()
    report.values.update({"click_sigma_px": sigma, "runs": runs})
    report.note("Filter (i)'s process σ is 1e-4 (§6.5.3 prints both 0.0001 and 0.001). Filters (i)–(iii) use the "
                "measurement covariance cov(vision − Microscribe) from the run, as the thesis did; ours (the six- and "
                "21-step tests) use the triangulation's own per-frame covariance.")
    report.note("Six and 21 steps run the lab's filter with §4.4.2's matrices (P₀ = I, σ_meas 0.2 mm, σ_proc 1e-7; "
                "the run-in of exactly these reproduces eq. 4.19 and Table 4.1's gains, run_in_gain_* below). The printed "
                "P₀ = 0.001·I is §6.5.3's offline 101-step choice; applied to the short runs (column 'thesis_offline_p0') it "
                "trusts a two-point velocity that is off by ≈1 mm/step and drifts.")
    per_axis = report.values["twenty_one_step_per_axis"]
    report.note("21 steps, steady-state pass: the fixed final gain K ≈ [0.19, 0.016] has closed-loop poles at |z| ≈ 0.90 "
                "(values twenty_one_step_thesis_lab_*), a ≈10-step memory — half the run — so the two-point start's "
                "velocity error (RMS ≈ 1.1 / 0.4 / 1.6 mm/step on x / y / z here) is integrated before it is corrected: the "
                f"pass beats the measurements on {per_axis['thesis lab_vs_truth']['steady_better_than_measurement']} of 12 "
                "teat axes. Started with the slider's true velocity instead (a what-if, not the thesis's), the same gain "
                f"beats them on {per_axis['what-if_vs_truth']['steady_better_than_measurement']} and the time-variant pass on "
                f"{per_axis['what-if_vs_truth']['steady_better_than_time_variant']}: the thesis's 'beneficial' on some axes "
                "fits a second pass with a better start than the two-point difference, which the thesis does not describe.")
    report.note("Fig. 5.12a: with Q = Matlab's full cov() of the 101-step errors, its x–y and y–z cross terms (sampling noise "
                "of ~1e-2 mm², as §6.5.3 describes) let the large x/z start-up errors leak into y, so teat 1's y overshoot "
                "peaks at step ≈13 and ends ≈22–27; with cov()'s variances only it peaks at 5 and ends at ≈8. The thesis's "
                "'first 10-15 iterations' lies between; its printed text does not settle which it had.")
    report.note("The world's Microscribe adds the tip's play in the 2 mm hole (world.toml hole_play_mm 0.5 → σ ≈ 0.25 mm on "
                "x and y). Table 5.8 rules that out for the thesis's run: filter (i)'s y σ against the Microscribe is "
                "0.10 mm on teats 1 and 2, a ceiling for the probe's own y noise. vs_microscribe_no_hole_play.* repeats "
                "the thesis's statistic with the probe's Table 6.2/6.3 noise only.")
    report.note("Table 5.8 is compared twice: against the true tips (keys without a prefix: what the filters "
                "really achieve) and against the Microscribe's readings (vs_microscribe.*: the thesis's own statistic, "
                "floored by the probe's noise — Tables 6.2/6.3 plus the tip's play in the hole, world.toml "
                "hole_play_mm). Our slider sets exact whole millimetres, so the true y path is exactly linear and "
                "filter (i)'s y error against the truth is far below the thesis's.")
    report.note("Our calibration equals the true cameras, so our vision errors have near-zero means; the thesis's "
                "had biases (Table 5.6), which a Kalman filter cannot remove.")
    return report


DESCRIPTION = ("§5.5: the slider rig — six steps × twenty runs, the 21-step run with time-variant and steady-state "
               "gains (Fig. 5.11), the 101-step run with filters (i), (ii), (iii) (Table 5.8, Fig. 5.12).")

EXPERIMENTS = [Experiment(NAME, DESCRIPTION, run, needs_truth=True,
                          hardware_note="it needs the Microscribe's readings and the slider's true positions; "
                                        "Mothership has no Microscribe driver",
                          params=("click_sigma_px", "runs", "method", "overshoot_runs"))]
