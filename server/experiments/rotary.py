"""Rotary platform (new; the thesis's setting, §1.1, §1.3): one robot at a carousel of N stalls.

The platform turns continuously at ω (drivers.sim.herd.Carousel: each stall comes in from upstream,
passes its origin and goes on downstream); its stalls (one cow each, a new cow of the herd per
stall) pass the robot every Δ = 2π / (N ω) seconds. The robot takes the next stall that arrives
when it is free. Per stall (`server.bench.bench_rotary.run_rotary_cow`, the rotary bench's runner):
the job starts (cups fetched) `lead_s` before the stall enters the floor cameras' view; the operator
clicks the teats on the images of the moment the stall is first in view — upstream of its origin,
where it then is (true pixels + N(0, 1 px) → `server.estimation.estimate_selection`); the executor
gets the platform's prediction from those clicks (core.tracking.platform.StallPrediction, carrying
the cow's record: her hock width, Table 2.1 — `own_hock`), plans the static routine in the
platform's frame (core/planning/conveyor.py: the robot controller tracks the platform from its
encoder, TRACK ON; the carried path inside the workspace) and runs it on the twins. Stalls that pass while the robot is busy are missed (another robot,
or a human, would take them); cows whose teats the floor cameras never see are counted as not
seen.

Figures: cows per hour (cows with all four cups on ÷ the time the platform turned), attach
success (cups on ÷ cups tried), the stalls the robot took, and the cycle-time distribution (job
start → job end: the robot's time per cow) and the cups-on time (teats clicked → cups released).
Beside them, the thesis's §1.1/§1.3 context numbers: a human applies the cups in ~10 s, a rotary
parlour handles up to 300 cows/h (120 typically), the DeLaval AMR 90 cows/h with up to five
robots. Radius: N stalls of `stall_pitch_mm` at the udder (2π R = N · pitch).

If no cow attaches at the asked stall speed, the experiment says so and also runs the first cows
at the highest of `FALLBACK_SPEEDS_MM_S` at which one does.

The accelerated clock adds the drivers' and executor's wall-clock overheads × speed to the
simulated times, and on a moving platform the stall moves on meanwhile (planning ~0.2–0.5 s of
wall time is 20–50 mm of stall travel at 1×): the default clock is 1×.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from core.planning.limits import MotionLimits
from server.bench.bench_rotary import attached_count, safe_run_rotary_cow
from server.executor import JobExecutor, prepare_lab
from server.experiments.framework import Experiment, ExperimentContext, Report, new_figure
from server.experiments.lab_session import open_lab

NAME = "rotary"
FALLBACK_SPEEDS_MM_S = (75.0, 50.0, 25.0)


def schedule_stalls(cycle_s: list[float], interval_s: float) -> tuple[list[int], float]:
    """(stall index each cow was taken at, platform time until the robot was free after the last)."""
    taken, t_free = [], 0.0
    for cycle in cycle_s:
        k = int(math.ceil(t_free / interval_s - 1e-9))
        taken.append(k)
        t_free = k * interval_s + cycle
    return taken, t_free


def run(ctx: ExperimentContext) -> Report:
    report = Report(NAME, DESCRIPTION, ctx.seed)
    stalls = int(ctx.param("stalls", 40))
    pitch = float(ctx.param("stall_pitch_mm", 900.0))
    speed = float(ctx.param("speed_mm_s", 100.0))
    cows = int(ctx.param("cows", 2 if ctx.quick else 6))
    teats_known_s = float(ctx.param("teats_known_s", 5.0))
    sigma_px = float(ctx.param("click_sigma_px", 1.0))
    lead_param = ctx.param("lead_s", None)   # default: the retrieval's planned time + a margin, per cow
    lead = None if lead_param is None else float(lead_param)
    clock_speed = float(ctx.param("clock_speed", 1.0))
    own_hock = bool(int(ctx.param("own_hock", 1)))
    radius = stalls * pitch / (2.0 * math.pi)
    rng = np.random.default_rng([ctx.seed, 77])

    lab = open_lab(seed=ctx.seed, config_path=ctx.config_path, clock_speed=clock_speed)
    records: list[dict[str, Any]] = []
    tried: list[dict[str, Any]] = []
    try:
        limits = replace(MotionLimits.from_mapping(lab.motion_table), rotary_follow_stall=True)
        prepare_lab(lab, limits)
        executor = JobExecutor(lab, limits)
        try:
            kw = dict(radius_mm=radius, own_hock=own_hock, lead_s=lead, teats_known_s=teats_known_s, sigma_px=sigma_px)
            for i in range(cows):
                records.append(safe_run_rotary_cow(lab, executor, limits, ctx.seed * 100000 + i, rng,
                                                   speed_mm_s=speed, **kw))
                ctx.progress(0.05 + 0.75 * (i + 1) / cows, f"cow {i + 1}/{cows} at {speed:g} mm/s")
            used = speed
            if not any(attached_count(r) for r in records):
                for s in FALLBACK_SPEEDS_MM_S:
                    if s >= speed:
                        continue
                    trial = [safe_run_rotary_cow(lab, executor, limits, ctx.seed * 100000 + i, rng, speed_mm_s=s, **kw)
                             for i in range(min(2, cows))]
                    tried.append({"speed_mm_s": s, "states": [r["state"] for r in trial],
                                  "cups_attached": [attached_count(r) for r in trial]})
                    ctx.progress(0.85, f"fallback {s:g} mm/s")
                    if any(attached_count(r) for r in trial):
                        break
        finally:
            executor.close()
    finally:
        lab.close()

    omega = used / radius
    interval = 2.0 * math.pi / (stalls * omega)
    cycles = [float(r["cycle_s"]) for r in records if r.get("cycle_s") is not None] or [float("nan")]
    taken, platform_s = schedule_stalls(cycles, interval)
    # the stall each record's cow was taken at (None: never in the cameras' view, the robot did not wait)
    stall_of = iter(taken)
    taken_per_record = [next(stall_of, None) if r.get("cycle_s") is not None else None for r in records]
    attached = [attached_count(r) for r in records]
    complete = sum(a == 4 for a in attached)
    tried_cows = [r for r in records if r["state"] != "not_seen"]   # the cameras never saw the others' teats
    cows_per_hour = 3600.0 * complete / platform_s if platform_s > 0 else float("nan")
    stalls_per_hour = 3600.0 / interval
    success = sum(attached) / (4.0 * len(tried_cows)) if tried_cows else float("nan")
    cups_on = [float(r["cups_on_s"]) for r in records if r.get("cups_on_s") is not None]
    states = [r["state"] for r in records]
    numbers = report.numbers
    planned_cycles = [float(r["planned_cycle_s"]) for r in records if r.get("planned_cycle_s") is not None]
    planned_taken, planned_platform_s = schedule_stalls(planned_cycles, interval)
    planned_cows_per_hour = (3600.0 * len(planned_cycles) / planned_platform_s if planned_platform_s > 0
                             else float("nan"))

    report.compare("cows_per_hour", cows_per_hour, "section_1_1.rotary_max_cows_per_hour", better="higher",
                   what="cows with four cups on per hour, one robot (thesis: a manual rotary, up to 300 cows/h)")
    report.compare("cows_per_hour_vs_typical_rotary", cows_per_hour, "section_1_1.rotary_typical_cows_per_hour",
                   better="higher", what="the same beside a typical manual rotary (120 cows/h)")
    report.compare("cows_per_hour_vs_amr", cows_per_hour, "section_1_3.amr_cows_per_hour", better="higher",
                   what="the same beside the DeLaval AMR (90 cows/h, up to five robots)")
    if cups_on:
        report.compare("cups_on_median_s", float(np.median(cups_on)), "section_1_1.human_application_s",
                       better="lower", what="median teats known → cups released, beside a human's ~10 s")
    report.compare("cycle_median_s", float(np.median(cycles)), "section_1_3.amr_application_s", better="lower",
                   what="median robot time per cow (job start → end), beside the AMR robot's 'up to a minute'")
    if planned_cycles:
        report.compare("planned_cows_per_hour", planned_cows_per_hour, "section_1_1.rotary_typical_cows_per_hour",
                       better="higher", what="cows per hour if every accepted plan ran as planned (all cups on), "
                                             "beside a typical manual rotary")
    report.values.update({
        "planned_cycle_s": planned_cycles, "planned_cows_per_hour": planned_cows_per_hour,
        "stalls": stalls, "stall_pitch_mm": pitch, "radius_mm": radius, "speed_asked_mm_s": speed,
        "speed_used_mm_s": used, "omega_rad_s": omega, "revolution_s": 2.0 * math.pi / omega,
        "stall_interval_s": interval, "stalls_per_hour": stalls_per_hour, "cows": len(records),
        "cows_complete": complete, "attach_success": success,
        "cows_not_seen": len(records) - len(tried_cows), "cows_per_hour": cows_per_hour,
        "stalls_taken": taken, "fraction_of_stalls_served": len(cycles) / (taken[-1] + 1) if taken else float("nan"),
        "cycle_s": cycles, "cycle_median_s": float(np.median(cycles)), "cycle_p95_s": float(np.percentile(cycles, 95)),
        "cups_on_s": cups_on, "states": states, "teats_known_s": teats_known_s, "lead_s": lead, "speed_trials": tried,
        "own_hock": own_hock, "clock_speed": clock_speed, "bands": sorted({str(r.get("band")) for r in records}),
        "clicked_upstream_mm": [r.get("clicked_upstream_mm") for r in records],
        "hock_widths_mm": [r.get("hock_width_mm") for r in records],
        "reasons_not_done": [(r.get("reasons") or [r.get("reason")])[:1] for r in records if r["state"] != "done"],
        "refusals": [r.get("reasons", [])[:2] for r in records if r["state"] == "refused"],
    })
    report.table("Rotary platform, one robot", ["figure", "ours", "context (thesis)"], [
        ["stall speed (mm/s)", used, f"asked {speed:g}"],
        ["stalls / radius (mm)", f"{stalls} / {radius:.0f}", ""],
        ["stall interval (s)", interval, ""],
        ["cows per hour (4 cups on)", cows_per_hour,
         f"manual rotary ≤ {numbers.raw('section_1_1.rotary_max_cows_per_hour'):g} "
         f"(typ. {numbers.raw('section_1_1.rotary_typical_cows_per_hour'):g}); AMR "
         f"{numbers.raw('section_1_3.amr_cows_per_hour'):g}"],
        ["attach success (cups, of the cows the cameras saw)", success,
         f"{len(records) - len(tried_cows)} of {len(records)} cows never all in view"],
        ["cows per hour if the accepted plans ran as planned", planned_cows_per_hour,
         f"{len(planned_cycles)} of {len(records)} cows accepted"],
        ["cycle time median / p95 (s)", f"{np.median(cycles):.1f} / {np.percentile(cycles, 95):.1f}",
         f"AMR robot ≤ {numbers.raw('section_1_3.amr_application_s'):g} s"],
        ["cups-on median (s)", float(np.median(cups_on)) if cups_on else float("nan"),
         f"human ~{numbers.raw('section_1_1.human_application_s'):g} s"],
        ["jobs by state", ", ".join(f"{s}: {states.count(s)}" for s in sorted(set(states))), ""],
    ], source="§1.1, §1.3")
    report.csv("rotary_cows.csv", ["cow", "stall_taken", "state", "cups_attached", "cycle_s", "cups_on_s", "reason"],
               [[r["cow"], k, r["state"], a, r.get("cycle_s"), r.get("cups_on_s"), r.get("reason") or
                 "; ".join(r.get("reasons", [])[:1])] for r, k, a in zip(records, taken_per_record, attached)])
    fig, axes = new_figure(1, 2, figsize=(10, 3.6))
    axes[0].hist(cycles, bins=max(5, min(20, len(cycles))), color="tab:blue", alpha=0.8)
    axes[0].axvline(interval, color="k", ls="--", label=f"stall interval {interval:.1f} s")
    axes[0].set_xlabel("robot time per cow (s)")
    axes[0].set_ylabel("cows")
    axes[0].legend()
    if cups_on:
        axes[1].hist(cups_on, bins=max(5, min(20, len(cups_on))), color="tab:green", alpha=0.8)
    axes[1].axvline(numbers.raw("section_1_1.human_application_s"), color="k", ls="--", label="human ~10 s")
    axes[1].set_xlabel("teats known → cups released (s)")
    axes[1].legend()
    report.figure("rotary_cycle_times.png", fig)
    if tried:
        report.note(f"No cup attached at {speed:g} mm/s; fallback trials on the first cows: {tried}.")
    report.note("Each cow's teats are clicked on the images of the instant her stall first enters the floor cameras' "
                "view (upstream of its origin); the band between her legs is "
                + ("her own hock width (her record, Table 2.1)" if own_hock else "the worst case ±57.5 mm")
                + f"; bands used: {report.values['bands']}.")
    report.note("One robot takes the next stall arriving when it is free; stalls passing while it is busy are missed "
                "(cows per hour counts only cows with all four cups on, over the platform time used).")
    report.note("The robot controller tracks the platform (TRACK ON, docs/protocols/robot.md): the routine is the "
                "static rig's plan in the platform's frame, so it does not stray from the cow; each job starts the "
                "retrieval's planned time + 1 s before her stall enters the floor cameras' view.")
    if clock_speed > 1.0:
        report.note(f"Executed on the twins with a {clock_speed:g}× clock: the drivers' and executor's wall-clock "
                    "overheads count × speed in simulated time, so the times are upper bounds.")
    else:
        report.note("Executed on the twins in real time (1× clock): the drivers' and executor's own overheads are "
                    "in the times as they would be on hardware with these links.")
    return report


DESCRIPTION = ("Rotary (new): a carousel of N stalls turning at ω with one robot; cows per hour, attach success, "
               "cycle-time distribution, beside the thesis's §1.1/§1.3 context figures.")

EXPERIMENTS = [Experiment(NAME, DESCRIPTION, run, needs_truth=True,
                          hardware_note="needs the simulated carousel and herd (no platform encoder driver)",
                          params=("stalls", "stall_pitch_mm", "speed_mm_s", "cows", "teats_known_s", "click_sigma_px",
                                  "lead_s", "clock_speed", "own_hock"))]
