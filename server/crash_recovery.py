"""The console after a crash: interrupted jobs found, nothing moving until an operator confirms the
recovery, then the retract and every cup accounted for (issue 18, "Crashes").

At start-up (`CrashRecovery.check_at_start`, from the app's lifespan, before any bring-up):
- every job the journal shows started and never ended (server/job_journal.py) is ended in the
  record as "interrupted", with every step up to the kill and each cup's last known state, and
  shown by GET /api/v1/jobs and /jobs/{id};
- if any interrupted job has not been recovered yet (this start's, or an earlier one's when the
  console was killed again before the operator confirmed), the executor comes up latched with the
  "recovery needed" latch naming it (server/executor/restart_recovery.py): no homing, no bring-up
  motion, no job (Apply: 409 saying to confirm the recovery), no reset.

`confirm(principal)` (POST /api/v1/recovery {"confirm": true}, operator, audited) runs in the
background: the executor's retract from where the devices are — down by the stroke, the arms
folded, out through the cow's entry point when under the cow — then every cup read from the
devices (the cup sensors; in simulation the world's truth, which is what the sim's sensors are) and
compared with its last journaled state; one "recovery" record says how it went. Only a recovery
that retracted and accounted for every cup ends the need for one; a failed one (an E-stop, a device
fault) leaves it needed, to be confirmed again once the cause is fixed.

After a successful recovery the axes are homed if the drives kept their home (they report it); if
not, bring-up says "needed" and the operator homes them (POST /api/v1/bringup), as after a device
that lost power.
"""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime
from typing import Any

import numpy as np

from server.executor.cups import CUP_STATES
from server.executor.restart_recovery import recovery_source
from server.job_journal import interrupted_job, mark_interrupted, mark_recovered, needing_recovery, reconstruct, \
    unfinished_jobs

__all__ = ["CrashRecovery", "RecoveryRefused", "entry_and_band", "entry_pose_for"]

log = logging.getLogger(__name__)


class RecoveryRefused(RuntimeError):
    """The recovery cannot start now (409): the message says why and what to do."""


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def entry_and_band(lab: Any, teats_robot_mm: Any) -> tuple[np.ndarray | None, Any]:
    """(the cow's entry point, her legs band) for these teats, as the application plan has them
    (core/planning/application_targets.py) with the band of Table 2.1's worst case; (None, None)
    without teats (the job never had them: it never went under her)."""
    if teats_robot_mm is None:
        return None, None
    from core.planning.application_targets import ApplicationTargets  # noqa: PLC0415
    from core.planning.limits import MotionLimits  # noqa: PLC0415

    limits = MotionLimits.from_mapping(lab.motion_table)
    tips = np.asarray(teats_robot_mm, float).reshape(4, 3)
    times = dict.fromkeys(("entry", "arrive", "rise", "top", "released", "check", "down", "folded", "exit"), 0.0)
    targets = ApplicationTargets(lambda _t: tips, times, lab.effector, limits, False, limits.envelope_half_width_mm)
    return np.asarray(targets.entry, float), targets.envelope


def entry_pose_for(lab: Any, teats_robot_mm: Any) -> np.ndarray | None:
    """The cow's entry point for these teats (see `entry_and_band`)."""
    return entry_and_band(lab, teats_robot_mm)[0]


class CrashRecovery:
    """What the console knows about interrupted jobs and their recovery; `as_json()` is /state's `recovery`."""

    def __init__(self, services: Any) -> None:
        self.services = services
        self.job_ids: list[str] = []           # interrupted jobs needing a recovery, oldest first
        self.interrupted_now: list[str] = []   # marked interrupted at this start
        self.state = "not needed"              # not needed | needed | running | done | failed
        self.result: dict[str, Any] | None = None
        self.last_known_cups: list[dict[str, Any]] = []
        self.teats_robot_mm: Any = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def needed(self) -> bool:
        return self.state in ("needed", "running", "failed")

    # -- start-up -----------------------------------------------------------------------------

    def check_at_start(self) -> None:
        s = self.services
        for job_id in unfinished_jobs(s.db):
            job = reconstruct(s.db, job_id)
            mark_interrupted(s.recorder, job)
            self.interrupted_now.append(job_id)
            log.warning("job %s was interrupted (%s)", job_id, job["reason"])
        self.job_ids = needing_recovery(s.db)
        jobs = [job for job in (interrupted_job(s.db, j) for j in self.job_ids) if job is not None]
        adopt = getattr(s.executor, "adopt_interrupted", None)  # (a test's stand-in executor may not show them)
        if adopt is not None:
            for job in jobs:
                adopt(job)
        if not self.job_ids:
            return
        last = jobs[-1] if jobs else {}
        self.last_known_cups = list(last.get("cups") or [])
        self.teats_robot_mm = next((job.get("teats_robot_mm") for job in reversed(jobs) if job.get("teats_robot_mm")),
                                   None)
        self.state = "needed"
        s.estop_latch.latch(recovery_source(self.job_ids))
        s.bringup = {"state": "recovery needed",
                     "error": "no bring-up motion before the recovery of the interrupted job is confirmed"}
        print(f"mothership: job {', '.join(self.job_ids)} was interrupted; nothing moves until an operator "
              "confirms the recovery (POST /api/v1/recovery {\"confirm\": true})", flush=True)

    # -- shutdown -----------------------------------------------------------------------------

    def record_at_shutdown(self, last_job: dict[str, Any] | None) -> bool:
        """The console is shutting down (SIGTERM, Ctrl-C: server/app.py), after the executor's close aborted and
        retracted any running job. A last job that ended neither done nor retracted (E-stopped, now or before,
        perhaps under the cow; a retract that failed) left the devices where they stopped: it is recorded
        "interrupted" (server/job_journal.py), so the next start comes up latched "recovery needed" and nothing
        moves — no homing, no bring-up — until an operator confirms the retract, as after a kill -9. Returns
        whether it recorded one."""
        if not last_job or last_job.get("schedule") == "recovery" or last_job.get("state") == "done":
            return False
        if last_job.get("retracted") is True or self.needed:  # retracted; or a recovery is still to be confirmed
            return False
        ended = str(last_job.get("state"))
        states = [st.get("state") for st in last_job.get("states") or [] if st.get("state") not in (ended, None)]
        where = states[-1] if states else "idle"
        job = {**last_job, "state": "interrupted",
               "states": [*(last_job.get("states") or []), {"state": "interrupted", "t_s": None}],
               "reason": (f"interrupted: the console shut down after the job ended {ended} in {where} without "
                          f"retracting ({last_job.get('reason')}); the devices are where they stopped"),
               "interrupted": {"in_state": where, "ended": ended, "at_shutdown": True,
                               "steps_running": [], "session_id": getattr(self.services.recorder, "session_id", None)}}
        mark_interrupted(self.services.recorder, job)
        log.warning("job %s ended %s without retracting: the next start needs a confirmed recovery",
                    job["job_id"], ended)
        return True

    # -- the operator's confirmation ----------------------------------------------------------

    def confirm(self, principal: Any) -> dict[str, Any]:
        s = self.services
        with self._lock:
            if self.state == "running":
                raise RecoveryRefused("the recovery is already running")
            if not self.needed:
                raise RecoveryRefused("no recovery is needed: no interrupted job waits for one")
            if s.executor is None:
                raise RecoveryRefused("the job executor is not available in this build: nothing to retract with")
            try:
                pressed = bool(s.lab.io.inputs().get("estop"))
            except Exception as error:  # noqa: BLE001 - a device error, said as such
                raise RecoveryRefused(f"cannot read the inputs ({error}); check the robot controller link") from None
            if pressed:
                raise RecoveryRefused("the E-stop input is active: release the E-stop button, then confirm again")
            self.state = "running"
            self.result = {"by": getattr(principal, "name", None), "started_at": _now_iso()}
            self._thread = threading.Thread(target=self._run, args=(principal,), name="crash-recovery", daemon=True)
            self._thread.start()
            return self.as_json()

    def _run(self, principal: Any) -> None:
        s = self.services
        job_id = self.job_ids[-1]
        result: dict[str, Any] = dict(self.result or {})
        try:
            entry, band = entry_and_band(s.lab, self.teats_robot_mm)
            result.update(s.executor.recover_after_restart(job_id, entry_pose=entry, band=band))
            result["entry_mm"] = None if entry is None else np.round(entry[:3, 3], 3).tolist()
            result["cups"] = self.account_cups(result.pop("cups", None))
        except Exception as error:  # noqa: BLE001 - the outcome is reported, the console keeps running
            log.exception("the recovery failed")
            result.update(ok=False, reason=f"{type(error).__name__}: {error}")
        accounted = bool(result.get("cups")) and all(c["accounted"] for c in result["cups"])
        result["cups_accounted"] = accounted
        ok = bool(result.get("ok")) and accounted
        result["ok"] = ok
        if result.get("ok") is False and result.get("reason") is None and not accounted:
            result["reason"] = "a cup could not be accounted for: look at the cups before the next job"
        result["ended_at"] = _now_iso()
        try:
            mark_recovered(s.recorder, self.job_ids, result, actor=getattr(principal, "name", None))
        except Exception:  # noqa: BLE001
            log.exception("could not record the recovery")
        with self._lock:
            self.result = result
            self.state = "done" if ok else "failed"
        if ok:
            s.bringup = self._homed_state()
        s.monitor_nudge()  # the next state message carries `recovery`

    def account_cups(self, observed: list[dict[str, Any]] | None) -> list[dict[str, Any]]:
        """Each cup as the devices see it now, with its last journaled state: `accounted` when its state is
        known (on the stand, held by its pad, attached to a teat, dropped)."""
        s = self.services
        source = s.executor.cups
        if getattr(source, "ground_truth", False) and observed:
            now = observed
        else:  # hardware: the pads say which cups are held, the cup sensors which are on a teat
            outputs = s.lab.io.outputs()
            sensor = getattr(source, "cup_sensor", None)
            now = []
            for n in range(4):
                if outputs.get(f"vacuum_pad_{n + 1}"):
                    state = "held"
                elif sensor is not None:
                    state = "attached" if sensor(n) else "unknown"
                else:
                    state = "unknown"
                now.append({"cup": n + 1, "state": state, "teat": n + 1 if state == "attached" else None})
        before = {int(c["cup"]): c for c in self.last_known_cups if "cup" in c}
        out = []
        for cup in now:
            last = before.get(int(cup["cup"]))
            out.append({"cup": int(cup["cup"]), "state": cup["state"], "teat": cup.get("teat"),
                        "last_known_state": None if last is None else last.get("state"),
                        "accounted": cup["state"] in CUP_STATES})
        return out

    def _homed_state(self) -> dict[str, Any]:
        """Bring-up after the recovery: done if every drive kept its home (they say so), else needed."""
        lab = self.services.lab
        try:
            servos_homed = all(servo.is_homed() for servo in lab.servos)
            linear = lab.linear.status()
            linear_ok = linear.state == "Idle" and not linear.needs_reset
        except Exception as error:  # noqa: BLE001
            return {"state": "needed", "error": f"after the recovery the drives could not be read ({error})"}
        if servos_homed and linear_ok:
            return {"state": "done", "result": {"kept_home_after_restart": True}}
        return {"state": "needed", "error": "after the recovery: the axes did not keep their home; home them "
                                             "(POST /api/v1/bringup) before the next job"}

    # -- what the state page shows ------------------------------------------------------------

    def as_json(self) -> dict[str, Any]:
        return {"needed": self.needed, "state": self.state, "job_ids": list(self.job_ids),
                "interrupted_at_start": list(self.interrupted_now), "result": self.result,
                "how": None if not self.needed else 'POST /api/v1/recovery {"confirm": true} (operator)'}
