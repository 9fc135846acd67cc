"""`mothership bench --only crash`: `kill -9` of a real `mothership serve` at random moments of jobs, and what
each restart found (issue 18, "Crashes"; server/bench/crash_cycle.py does one kill and its checks).

One console on one data dir: a job is started through the API (cups on the stand, a selection of
the teats' true pixels, Apply), the console is killed at a seeded random moment of it (uniform over
the job's planned duration, from Apply), the database is checked (`PRAGMA integrity_check`), the
console is started again on the same data dir and the recovery confirmed; the next job starts from
there. A kill that lands after the job ended is a kill of an idle console (no recovery is needed).

Figures (all held to 0 but `kills`):
- kills: how many;
- integrity_failures: kills after which `PRAGMA integrity_check` was not "ok";
- moved_before_recovery: restarts after which a device moved (GET /state over 2 s of the console's
  clock) before the recovery was confirmed;
- cups_unaccounted: cups the restarted world does not have where they were at the kill (the world's
  state read just before it, or the journal's last record of them: a cup released in the few ms
  between is either), cups the recovery changed, and cups the recovery could not account for;
- recoveries_failed: kills of a running job not found interrupted (with its steps), or whose
  recovery did not retract (outside the legs band) and end the need for one.
The table (kill moment, job state after restart, integrity, moved before recovery, recovery outcome,
cups accounted for) is printed and kept in each figure's `extra`.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.crash_cycle import CrashLab
from server.bench.registry import Benchmark, BenchContext, Figure

BENCH = "crash"


def _planned_s(lab: CrashLab, job_id: str, timeout_s: float = 30.0) -> float:
    """The job's planned duration (retrieval + application, clock s = wall s at the default clock speed)."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = lab.get(f"/jobs/{job_id}")
        planned = job.get("planned") or {}
        if planned.get("retrieval_s") is not None and planned.get("application_s") is not None:
            return float(planned["retrieval_s"]) + float(planned["application_s"])
        if time.monotonic() > deadline:
            return 30.0
        time.sleep(0.05)


def _failed(found: dict[str, Any]) -> bool:
    running = not found.get("ended_before_kill")  # the journal (read after the kill) has no end for it
    if running and (found.get("job_state") != "interrupted" or found.get("steps", 0) < 1
                    or not found.get("recovery_needed")):
        return True
    if not running and found.get("recovery_needed"):
        return True  # an ended job must not ask for a recovery
    if found.get("recovery_needed"):
        return not (found.get("recovery_ok") and not found.get("entered_legs_band")
                    and not found.get("still_needed_after"))
    return False


def _row(index: int, found: dict[str, Any]) -> str:
    recovery = ("not needed" if not found.get("recovery_needed") else
                ("ok" if found.get("recovery_ok") else f"FAILED ({found.get('recovery_reason')})")
                + (", under the cow" if found.get("under_cow") else "")
                + (", ENTERED THE LEGS BAND" if found.get("entered_legs_band") else ""))
    return (f"{index:>3}  {found.get('kill_at_s', 0):6.2f} s {found.get('kill_state') or '?':<18} "
            f"{found.get('job_state') or '?':<12} {found.get('steps', 0):>3} steps  {found.get('integrity'):<4} "
            f"{'MOVED' if found.get('moved_before_recovery') else 'still':<6} {recovery:<40} "
            f"cups {'ok' if not found.get('cups_unaccounted') else str(found.get('cups_unaccounted')) + ' OFF'}")


def run(ctx: BenchContext) -> list[Figure]:
    kills = 3 if ctx.quick else 20
    rng = np.random.default_rng(ctx.seed)
    rows: list[dict[str, Any]] = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mothership-bench-crash-") as tmp, CrashLab(Path(tmp)) as lab:
        lab.start()
        for index in range(1, kills + 1):
            job_id = lab.start_job()
            applied = time.monotonic()
            delay_s = float(rng.uniform(0.3, _planned_s(lab, job_id)))
            at = lab.wait_for(max(0.0, delay_s - (time.monotonic() - applied)), job_id)
            kill_at_s = time.monotonic() - applied  # wall s from Apply (= clock s at the default clock speed)
            found = lab.kill_and_restart(job_id, at)
            found["kill_at_s"] = round(kill_at_s, 2)
            found["failed"] = _failed(found)
            rows.append(found)
            print(_row(index, found), file=sys.stderr, flush=True)
            if found.get("still_needed_after") or (found.get("recovery_needed") and not found.get("recovery_ok")):
                print("    the recovery did not end the need for one: no further job can start; stopping here",
                      file=sys.stderr, flush=True)
                break
    header = "  #  kill at   job state at kill   after restart  steps  integ. moved  recovery / cups"
    table = [header] + [_row(i, f) for i, f in enumerate(rows, start=1)]
    print("\n".join(table), file=sys.stderr, flush=True)
    extra = {"table": table, "kills": [{k: v for k, v in f.items() if k != "recovery_cups"} for f in rows],
             "wall_s": round(time.monotonic() - started, 1), "seed": ctx.seed}
    n = len(rows)

    def figure(name: str, value: float, what: str, target: str | None = "0") -> Figure:
        passed = None if target is None else value == 0
        return Figure(BENCH, name, float(value), "count", n, what, target, passed, extra)

    return [
        figure("kills", n, "kill -9 of mothership serve at seeded random moments of jobs", None),
        figure("integrity_failures", sum(f.get("integrity") != "ok" for f in rows),
               "kills after which PRAGMA integrity_check was not ok"),
        figure("moved_before_recovery", sum(bool(f.get("moved_before_recovery")) for f in rows),
               "restarts after which a device moved before the operator confirmed the recovery"),
        figure("cups_unaccounted", sum(int(f.get("cups_unaccounted") or 0) for f in rows),
               "cups not where they were at the kill after the recovery, or not accounted for by it"),
        figure("recoveries_failed", sum(bool(f["failed"]) for f in rows),
               "kills of a running job not found interrupted, or whose recovery did not retract clear of "
               "the legs band and end the need for one"),
    ]


BENCHMARKS = [Benchmark(BENCH, "kill -9 of mothership serve at random moments of jobs: the journal, the database, "
                        "nothing moving until the recovery, the retract, every cup", run)]
