"""The job journal read back after a crash: which jobs never ended, and what each had done (issue 18, "Crashes").

The journal is the session record (server/recording.py): every executor event — job_started, each
state change, each step's start and end, every change of any cup, the teats, faults, job_finished —
is one row of `session_records`, committed by its own statement before the executor goes on (WAL
mode, synchronous=NORMAL: a committed row survives the process being killed; only a power cut
could lose the last ones). Nothing is batched, so a `kill -9` loses nothing already done.

On start-up (server/crash_recovery.py):
- `unfinished_jobs(db)`: jobs with a job_started row and neither a job_finished ("outcome") nor an
  "interrupted" row — the console stopped while they ran;
- `reconstruct(db, job_id)`: such a job as the executor would show it, from its rows: its states,
  every step started (and ended, if it did), each cup's last known state, the teats; state
  "interrupted";
- `mark_interrupted(recorder, job)`: the "interrupted" row that ends it in the record;
- `needing_recovery(db)`: interrupted jobs no completed recovery has covered yet (a console killed
  again before the operator confirmed the recovery still needs one).
"""

from __future__ import annotations

import json
from typing import Any

from server.storage.database import Database

__all__ = ["INTERRUPTED", "unfinished_jobs", "reconstruct", "mark_interrupted", "mark_recovered",
           "needing_recovery", "interrupted_job"]

INTERRUPTED = "interrupted"     # the record kind (and the job state) of a job the console did not see end
RECOVERY = "recovery"           # the record kind of a recovery's outcome (server/crash_recovery.py)


def _job_ids(db: Database, sql: str, *args: Any) -> list[str]:
    with db.reading() as conn:
        rows = conn.execute(sql, args).fetchall()
    return [str(row[0]) for row in rows if row[0] is not None]


def unfinished_jobs(db: Database) -> list[str]:
    """Job ids (oldest first) that started and have no end row (no job_finished, not yet marked interrupted)."""
    started = _job_ids(db, "SELECT job_id FROM session_records WHERE kind = 'job' AND job_id IS NOT NULL"
                           " AND json_extract(data_json, '$.type') = 'job_started' ORDER BY id")
    ended = set(_job_ids(db, "SELECT DISTINCT job_id FROM session_records WHERE kind IN ('outcome', ?)"
                             " AND job_id IS NOT NULL", INTERRUPTED))
    return [job_id for job_id in dict.fromkeys(started) if job_id not in ended]


def needing_recovery(db: Database) -> list[str]:
    """Interrupted job ids (oldest first) that no completed recovery row names."""
    interrupted = _job_ids(db, "SELECT job_id FROM session_records WHERE kind = ? ORDER BY id", INTERRUPTED)
    recovered: set[str] = set()
    with db.reading() as conn:
        rows = conn.execute("SELECT data_json FROM session_records WHERE kind = ?", (RECOVERY,)).fetchall()
    for row in rows:
        data = json.loads(row[0])
        if data.get("event") == "done" and data.get("ok"):
            recovered.update(str(j) for j in data.get("job_ids") or [])
    return [job_id for job_id in dict.fromkeys(interrupted) if job_id not in recovered]


def interrupted_job(db: Database, job_id: str) -> dict[str, Any] | None:
    """The job as its "interrupted" row recorded it (None if it has none)."""
    with db.reading() as conn:
        row = conn.execute("SELECT data_json FROM session_records WHERE kind = ? AND job_id = ?"
                           " ORDER BY id DESC LIMIT 1", (INTERRUPTED, str(job_id))).fetchone()
    return None if row is None else json.loads(row[0])


def reconstruct(db: Database, job_id: str) -> dict[str, Any]:
    """The job from its journal rows, in the executor's shape (server/executor/job.py `as_dict`), state
    "interrupted". Times are the clock seconds of the session that ran it."""
    with db.reading() as conn:
        rows = conn.execute(
            "SELECT id, session_id, at, kind, actor, data_json FROM session_records WHERE job_id = ? ORDER BY id",
            (str(job_id),)).fetchall()
    job: dict[str, Any] = {"job_id": str(job_id), "schedule": "overlapped", "cow_tag": None, "state": INTERRUPTED,
                           "created_s": None, "ended_s": None, "teats_known_s": None, "cups_released_s": None,
                           "cups_on_time_s": None, "teats_robot_mm": None, "reason": None, "reasons": [],
                           "states": [], "steps": [], "cups": [], "placement_error_mm": None, "retracted": False,
                           "stop": None, "planned": {}, "outcome": None}
    open_steps: dict[str, dict[str, Any]] = {}
    last_state, session_id, last_at, requested = None, None, None, None
    for row in rows:
        data = json.loads(row["data_json"])
        session_id, last_at = row["session_id"], row["at"]
        kind = data.get("type") if isinstance(data, dict) else None
        if kind == "job_started":
            job["schedule"] = data.get("schedule", job["schedule"])
            job["created_s"] = data.get("t_s")
        elif kind == "state":
            last_state = data.get("state")
            job["states"].append({"state": last_state, "t_s": data.get("t_s")})
        elif kind == "step_started":
            step = {"name": data.get("step"), "phase": data.get("phase"), "status": "started",
                    "started_s": data.get("t_s"), "ended_s": None}
            open_steps[str(data.get("step"))] = step
            job["steps"].append(step)
        elif kind == "step_done":
            step = open_steps.pop(str(data.get("step")), None)
            if step is not None:
                step.update(status="done", started_s=data.get("started_s", step["started_s"]),
                            ended_s=data.get("ended_s"))
            if data.get("step") == "release":
                job["cups_released_s"] = data.get("ended_s")
        elif kind == "cups":
            job["cups"] = list(data.get("cups") or [])
        elif kind == "teats":
            job["teats_robot_mm"] = data.get("tips_robot_mm")
            job["teats_known_s"] = data.get("t_s")
            job["planned"]["application_s"] = data.get("application_s")
        elif kind in ("abort", "fault"):
            job["reasons"].append(str(data.get("reason")))
        elif kind == "estop":
            job["stop"] = {k: data.get(k) for k in ("source", "stopped", "errors") if k in data}
        elif row["kind"] == "job" and isinstance(data, dict) and data.get("event") == "requested":
            requested = {"by": row["actor"], "selection_id": data.get("selection_id"), "at": row["at"]}
    where = last_state or "idle"
    job["interrupted"] = {"in_state": where, "session_id": session_id, "last_record_at": last_at,
                          "steps_running": [s["name"] for s in open_steps.values()], "requested": requested}
    job["reason"] = (f"interrupted: the console stopped while the job was {where} (no end was recorded; "
                     "killed or crashed); its steps and cups are as last recorded")
    job["states"].append({"state": INTERRUPTED, "t_s": None})
    return job


def mark_interrupted(recorder: Any, job: dict[str, Any]) -> int:
    """End the job in the record: one "interrupted" row carrying the reconstructed job."""
    return recorder.record(INTERRUPTED, job, job_id=job["job_id"], plain=True)


def mark_recovered(recorder: Any, job_ids: list[str], result: dict[str, Any], *, actor: str | None) -> int:
    """The recovery's outcome row; `result["ok"]` True covers `job_ids` (no recovery needed for them again)."""
    return recorder.record(RECOVERY, {"event": "done", "job_ids": list(job_ids), **result}, actor=actor)
