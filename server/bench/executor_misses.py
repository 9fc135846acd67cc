"""The executor bench's account of every cup not attached: its cause, most specific first, one line
each on stderr, and the `cups_not_attached_*` figures (server/bench/bench_executor.py)."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from server.bench.registry import Figure

BENCH = "executor"


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _in_view(record: dict[str, Any]) -> bool:
    """The operator could click this cow: her four tips were in both floor cameras' images."""
    return not record.get("out_of_view")


CAPTURE_RADIUS_MM = 5.0      # drivers/sim/cup_physics.py: the opening within 5 mm of the tip is pulled on
SLOW_LINK_MS = 100.0         # a drive's command took longer than this (clock ms; typical 30-70 at 4×): load
FAST_SWAY_MM_S = 4.0         # the udder's horizontal speed during the rise (the herd's reaches ~8 mm/s)


def _miss_causes(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per cup not attached, with its cause, most specific first:

    - the job did not run to 'done': "out of the floor cameras' view" (refused, a tip outside an
      image), "refused: …", "aborted: …", "fault", "error";
    - in a job that ran, where the cup was lost ("at the crossing": the opening rose through the tip
      height more than 5 mm off; "in the insertion": within 5 mm there, dragged off in the next
      20 mm) and why. The miss at the crossing is split into the click's own error (clicked − true
      tip at the click instant, horizontal) and the rest (tracked motion, arm following, robot and
      drive errors): "click error" when the click's part is the larger; otherwise "sudden cow
      movement", "late commands under load" (this cup's servo or the linear axes took >
      SLOW_LINK_MS per command, or the rise overran its plan by > 0.2 s), "fast sway" (> FAST_SWAY_MM_S
      during the rise), else "following / device residual".
    """
    out = []
    for r in rows:
        for cup in r.get("cups") or []:
            if cup["state"] == "attached":
                continue
            n = cup["cup"] - 1
            row: dict[str, Any] = {"cow": r.get("cow"), "schedule": r.get("schedule"), "teat": n + 1,
                                   "cup_state": cup["state"], "job_state": r.get("state")}
            if r.get("state") != "done":
                reason = str(r.get("reason") or "; ".join(r.get("reasons") or []) or "")
                if r.get("state") == "refused":
                    row["cause"] = ("out of the floor cameras' view" if not _in_view(r)
                                    else "refused: " + reason[:60])
                elif r.get("state") == "aborted":
                    row["cause"] = "aborted: " + reason[:60]
                else:
                    row["cause"] = str(r.get("state"))
                row["detail"] = reason[:160]
                out.append(row)
                continue
            e = (r.get("errors") or [None] * 4)[n] or {}
            miss, after = e.get("capture_miss_mm"), e.get("capture_max_after_mm")
            row.update(capture_miss_mm=miss, capture_max_after_mm=after, top_mm=e.get("horizontal_mm"))
            if miss is None or e.get("capture_miss_xy_mm") is None:
                row["where"], row["cause"] = "no crossing", "never rose through the tip height"
                out.append(row)
                continue
            row["where"] = ("at the crossing" if miss > CAPTURE_RADIUS_MM else
                            "in the insertion" if (after or 0.0) > CAPTURE_RADIUS_MM else "not engaged")
            miss_xy = np.asarray(e["capture_miss_xy_mm"], float)
            click_xy = np.asarray((r.get("click_error_mm") or [[np.nan] * 3] * 4)[n][:2], float)
            rest_xy = miss_xy - click_xy
            row.update(click_error_mm=round(float(np.hypot(*click_xy)), 3),
                       click_error_xy_mm=np.round(click_xy, 3).tolist(),
                       rest_mm=round(float(np.hypot(*rest_xy)), 3), rest_xy_mm=np.round(rest_xy, 3).tolist(),
                       sway_speed_rise_mm_s=r.get("sway_speed_rise_mm_s"), rise_overrun_s=r.get("rise_overrun_s"))
            link = (r.get("arm_follow") or {}).get("link_ms") or {}
            row["link_ms"] = {k: link.get(k) for k in (f"servo{n + 1}", "linear")}
            slow = any(v is not None and v > SLOW_LINK_MS for v in row["link_ms"].values())
            if row["click_error_mm"] >= row["rest_mm"]:
                row["cause"] = "click error"
            elif r.get("sudden_movement"):
                row["cause"] = "sudden cow movement"
            elif slow or (r.get("rise_overrun_s") or 0.0) > 0.2:
                row["cause"] = "late commands under load"
            elif (r.get("sway_speed_rise_mm_s") or 0.0) > FAST_SWAY_MM_S:
                row["cause"] = "fast sway"
            else:
                row["cause"] = "following / device residual"
            out.append(row)
    return out


def _miss_figures(records: dict[str, list[dict[str, Any]]]) -> list[Figure]:
    """The cups not attached, by cause (`_miss_causes`), as figures and as lines on stderr."""
    rows = records["overlapped"] + records["sequential"]
    misses = _miss_causes(rows)
    ran_cups = 4 * sum(r.get("state") == "done" for r in rows)
    _log(f"cups not attached: {len(misses)} of {4 * len(rows)} "
         f"({sum(m['job_state'] == 'done' for m in misses)} of the {ran_cups} in jobs that ran)")
    for m in misses:
        if m["job_state"] != "done":
            _log(f"  cow {m['cow']} {m['schedule']} teat {m['teat']}: {m['cause']}")
            continue
        _log(f"  cow {m['cow']} {m['schedule']} teat {m['teat']}: {m['cause']} ({m['where']}; crossing "
             f"{m['capture_miss_mm']} mm, worst after {m['capture_max_after_mm']} mm; click {m.get('click_error_mm')} "
             f"mm, rest {m.get('rest_mm')} mm; sway {m.get('sway_speed_rise_mm_s')} mm/s; links {m.get('link_ms')} ms; "
             f"rise overrun {m.get('rise_overrun_s')} s)")
    causes: dict[str, list[dict[str, Any]]] = {}
    for m in misses:
        causes.setdefault(m["cause"].split(":")[0], []).append(m)
    ran_misses = [m for m in misses if m["job_state"] == "done"]
    by_teat = {f"teat{n}": sum(m["teat"] == n for m in ran_misses) for n in range(1, 5)}
    by_where = {w: sum(m.get("where") == w for m in ran_misses) for w in ("at the crossing", "in the insertion",
                                                                            "not engaged", "no crossing")}
    _log("  by cause: " + ", ".join(f"{k} {len(v)}" for k, v in sorted(causes.items(), key=lambda kv: -len(kv[1])))
         + f"; in jobs that ran, by teat {by_teat}, by where {by_where}")
    out = [Figure(BENCH, "cups_not_attached_in_jobs_run", float(len(ran_misses)), "cups", ran_cups,
                  "cups not attached in the jobs that ran ('done'), both schedules; extra: per cause, teat and "
                  "where the cup was lost (server/bench/bench_executor.py `_miss_causes`)",
                  extra={"by_cause": {k: sum(m["job_state"] == "done" for m in v) for k, v in causes.items()},
                         "by_teat": by_teat, "by_where": by_where, "cups": ran_misses})]
    for cause, rows_ in sorted(causes.items()):
        slug = "".join(ch if ch.isalnum() else "_" for ch in cause.lower()).strip("_")
        while "__" in slug:
            slug = slug.replace("__", "_")
        out.append(Figure(BENCH, f"cups_not_attached_{slug}", float(len(rows_)), "cups", 4 * len(rows),
                          f"cups not attached, cause '{cause}' (both schedules, all cows)",
                          extra={"cups": [{k: m.get(k) for k in ("cow", "schedule", "teat", "where", "detail",
                                                                  "capture_miss_mm", "click_error_mm", "rest_mm")}
                                          for m in rows_]}))
    return out
