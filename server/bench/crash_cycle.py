"""One crash of a real `mothership serve` and what it left, as the crash test and bench drive it (issue 18,
"Crashes"): start a job through the API, `kill -9` the console at a chosen moment, check the database,
start it again on the same data dir and check what it says and does — the job interrupted with its
steps, nothing moving before the recovery, the recovery's retract outside the legs band, every cup
where it was.

    with CrashLab(work) as lab:
        lab.start()                              # a serve process, brought up (homed)
        job_id = lab.start_job()                 # cups to the stand, a selection, Apply
        moment = lab.wait_for("to_cow", job_id)  # or "cups_on_pads", "tracking", a delay (s)
        found = lab.kill_and_restart(job_id, moment)   # kill -9, integrity, restart, every check

Wall time paces this driver (it polls a real process over HTTP); the console's own decisions and the
"nothing moves" window are in the console's clock (GET /state's t_s).
"""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.bench.console_probe import _stat_fields, process_tree
from server.bench.serve_process import Console, log

__all__ = ["CrashLab", "MOMENTS", "legs_band_excess_mm"]

MOMENTS = ("to_cow", "cups_on_pads", "tracking")
STILL_WINDOW_S = 2.0     # clock seconds the devices must not move after the restart, before the recovery
STILL_TOLERANCE = 1e-3   # mm (pose) / mm, rad (joints): "unchanged" in /state's rounding
POLL_S = 0.05            # wall seconds between looks at the job while waiting for the moment


def _moment_reached(moment: str, job: dict[str, Any]) -> bool:
    state, cups = job.get("state"), job.get("cups") or []
    if moment == "to_cow":  # the robot moving to the cow with the cups on its pads
        return state == "approaching"
    if moment == "cups_on_pads":
        return len(cups) == 4 and all(c.get("state") == "held" for c in cups)
    if moment == "tracking":  # the rise: the arms follow the tracked teats
        return state == "applying"
    raise ValueError(f"moment: expected one of {MOMENTS} or a delay in seconds, got {moment!r}")


def legs_band_excess_mm(teats_robot_mm: Any, samples: list[dict[str, Any]]) -> list[float]:
    """Per /state sample: how far the effector pokes out of the legs band the job's teats give (≤ 0:
    inside the allowed gap or outside the band), with the plan's own band (core/planning)."""
    from core.effector import EffectorConstants  # noqa: PLC0415
    from core.planning.application_targets import ApplicationTargets  # noqa: PLC0415
    from core.planning.envelope import envelope_violations  # noqa: PLC0415
    from core.planning.limits import MotionLimits  # noqa: PLC0415
    from drivers.config_files import load_toml  # noqa: PLC0415

    constants = EffectorConstants.from_mapping(load_toml("effector.toml"))
    limits = MotionLimits.from_mapping(load_toml("motion.toml"))
    tips = np.asarray(teats_robot_mm, float).reshape(4, 3)
    times = dict.fromkeys(("entry", "arrive", "rise", "top", "released", "check", "down", "folded", "exit"), 0.0)
    envelope = ApplicationTargets(lambda _t: tips, times, constants, limits, False,
                                  limits.envelope_half_width_mm).envelope
    usable = [s for s in samples if s.get("T") is not None and s.get("x_L") is not None and s.get("theta") is not None]
    if not usable:
        return []
    _, worst = envelope_violations(envelope, constants, np.array([s["T"] for s in usable]),
                                   np.array([s["x_L"] for s in usable]), np.array([s["theta"] for s in usable]))
    return [float(w) if math.isfinite(w) else -math.inf for w in worst]


def _device_sample(state: dict[str, Any]) -> dict[str, Any]:
    robot, effector = state.get("robot") or {}, state.get("effector") or {}
    return {"t_s": state.get("t_s"), "T": robot.get("T_robot_flange"), "x_L": effector.get("x_L_mm"),
            "theta": effector.get("theta_rad"), "linear": effector.get("linear_mm"), "servo": effector.get("servo_rad")}


def _moved(a: dict[str, Any], b: dict[str, Any]) -> float:
    """The largest change between two device samples (mm of pose, mm of linear axes, rad of servos)."""
    worst = 0.0
    for key in ("T", "linear", "servo"):
        if a.get(key) is None or b.get(key) is None:
            return math.inf  # a device did not answer: not known to be still
        worst = max(worst, float(np.max(np.abs(np.asarray(a[key], float) - np.asarray(b[key], float)))))
    return worst


class CrashLab:
    """A console on one data dir, killed and started again (`work` holds its logs and data)."""

    def __init__(self, work: Path) -> None:
        self.work = Path(work)
        self.console: Console | None = None
        self.starts = 0

    # -- the process ----------------------------------------------------------------------------

    def start(self, *, timeout_s: float = 300.0) -> Console:
        self.starts += 1
        console = Console(self.work, "crash")
        self.console = console
        console.wait_ready(timeout_s)
        console.wait_bringup(timeout_s)
        return console

    def _http(self, role: str = "operator") -> httpx.Client:
        assert self.console is not None
        token = getattr(self.console, role)
        return httpx.Client(base_url=f"{self.console.base}/api/v1", timeout=30.0,
                            headers={"Authorization": f"Bearer {token}"})

    def call(self, method: str, path: str, body: Any = None, *, role: str = "operator") -> httpx.Response:
        with self._http(role) as http:
            return http.request(method, path, json=body)

    def get(self, path: str) -> dict[str, Any]:
        response = self.call("GET", path, role="viewer")
        response.raise_for_status()
        return response.json()

    def kill(self) -> None:
        """kill -9 the serve process, then (by their ids) what it had started (the render worker)."""
        assert self.console is not None
        process = self.console.process
        tree = process_tree(process.pid)
        os.kill(process.pid, signal.SIGKILL)
        process.proc.wait(30)
        for pid in tree[1:]:
            fields = _stat_fields(pid)
            if fields is not None and int(fields[3]) == process.pid:  # still of the session we started
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        process.close()
        for suffix in ("stdout", "stderr"):  # keep each run's log
            path = self.work / f"serve-crash.{suffix}.txt"
            if path.exists():
                path.rename(self.work / f"serve-crash-{self.starts}.{suffix}.txt")

    def terminate(self, *, timeout_s: float = 120.0) -> tuple[int, float]:
        """SIGTERM, as systemd or Ctrl-C stops the console; wait for it to exit. Returns (exit code, wall s)."""
        assert self.console is not None
        process = self.console.process
        started = time.monotonic()
        os.kill(process.pid, signal.SIGTERM)
        code = process.proc.wait(timeout_s)
        took = time.monotonic() - started
        process.close()
        for suffix in ("stdout", "stderr"):  # keep each run's log
            path = self.work / f"serve-crash.{suffix}.txt"
            if path.exists():
                path.rename(self.work / f"serve-crash-{self.starts}.{suffix}.txt")
        return int(code), took

    def close(self) -> None:
        if self.console is not None:
            self.console.close()

    def __enter__(self) -> CrashLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- a job ----------------------------------------------------------------------------------

    def start_job(self, *, timeout_s: float = 60.0) -> str:
        """The operator puts the cups back on the stand, homes the axes if needed, selects the teats
        (their true pixels in a fresh pair) and applies; returns the job id."""
        assert self.call("POST", "/sim/cups/reset").status_code == 200
        state = self.get("/state")
        pads_on = any(on for name, on in (state.get("vacuum") or {}).items() if name.startswith("vacuum_pad"))
        # a recovery leaves held cups on their pads: home again, which switches the pads off at neutral
        if (state.get("bringup") or {}).get("state") != "done" or pads_on:
            started = self.call("POST", "/bringup")
            assert started.status_code == 202, started.text
            # /state is the monitor's snapshot (composed at least twice a second): one composed a second of
            # the console's clock after a snapshot read after the request is newer than the request
            asked_at_s = self.get("/state")["t_s"] + 1.0
            deadline = time.monotonic() + timeout_s
            while True:
                state = self.get("/state")
                if (state["t_s"] > asked_at_s and (state.get("bringup") or {}).get("state") == "done"
                        and not state.get("apply_blockers")):
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"bring-up not done in {timeout_s:g} s: {state.get('bringup')}")
                time.sleep(0.2)
        deadline = time.monotonic() + timeout_s
        while (frame := self.get("/cameras").get("latest_frame_id")) is None:
            if time.monotonic() > deadline:
                raise RuntimeError("no camera frame pair after the restart")
            time.sleep(0.1)
        truth = self.get(f"/sim/projections?frame_id={frame}")
        selected = self.call("POST", "/selection", {"frame_id": frame, "left": truth["left"], "right": truth["right"],
                                                    "snap": False})
        assert selected.status_code == 200, selected.text
        applied = self.call("POST", "/apply", {})
        assert applied.status_code == 202, applied.text
        return str(applied.json()["job_id"])

    def wait_for(self, moment: str | float, job_id: str, *, timeout_s: float = 120.0) -> dict[str, Any]:
        """Until the job reaches `moment` (a name of MOMENTS, or wall seconds after now); returns the job then."""
        started = time.monotonic()
        while True:
            job = self.get(f"/jobs/{job_id}")
            if isinstance(moment, (int, float)):
                if time.monotonic() - started >= float(moment) or job.get("state") in ("done", "aborted", "fault"):
                    return job
            elif _moment_reached(moment, job):
                return job
            elif job.get("state") in ("done", "aborted", "fault") or time.monotonic() - started > timeout_s:
                raise RuntimeError(f"job {job_id} never reached {moment!r}: it is {job.get('state')} "
                                   f"({job.get('reason')})")
            time.sleep(POLL_S)

    # -- the crash and what it left -------------------------------------------------------------

    def kill_and_restart(self, job_id: str, job_at_kill: dict[str, Any]) -> dict[str, Any]:
        """Kill now, check the database, restart, check everything, confirm the recovery. Returns the findings."""
        assert self.console is not None
        before_cups = [c["state"] for c in self.get("/sim/truth")["cups"]]
        before = _device_sample(self.get("/state"))
        self.kill()
        found: dict[str, Any] = {"job_id": job_id, "kill_state": job_at_kill.get("state"),
                                 "kill_cups": [c.get("state") for c in job_at_kill.get("cups") or []]}
        db = self.console.data_dir / "mothership.sqlite"
        with closing(sqlite3.connect(db)) as conn:  # the crash's file as it is (WAL replayed, as the console will)
            found["integrity"] = str(conn.execute("PRAGMA integrity_check").fetchone()[0])
            # the job had ended before the kill (its job_finished row is in): then it is not interrupted
            found["ended_before_kill"] = conn.execute(
                "SELECT 1 FROM session_records WHERE job_id = ? AND kind = 'outcome' LIMIT 1", (job_id,)).fetchone() \
                is not None
        self.start()
        found["restart_ready_s"] = round(self.console.ready_s, 2)  # wall s from the start to /health answering
        shown = self.call("GET", f"/jobs/{job_id}", role="viewer")
        job = shown.json() if shown.status_code == 200 else {}  # a finished job of the last run is not listed
        found["job_state"] = job.get("state") if shown.status_code == 200 else f"not listed ({shown.status_code})"
        found["steps"] = len(job.get("steps") or [])
        found["interrupted_in"] = (job.get("planned", {}).get("interrupted") or {}).get("in_state")
        state = self.get("/state")
        recovery = state.get("recovery") or {}
        found["recovery_needed"] = bool(recovery.get("needed"))
        found["executor_state"] = (state.get("executor") or {}).get("state")
        # nothing moves before the recovery: the devices over STILL_WINDOW_S of the console's clock
        first = _device_sample(state)
        found["pose_change_at_restart_mm"] = round(_moved(before, first), 3)
        samples = [first]
        while samples[-1]["t_s"] - first["t_s"] < STILL_WINDOW_S:
            time.sleep(0.1)
            samples.append(_device_sample(self.get("/state")))
        found["moved_before_recovery"] = max(_moved(first, s) for s in samples) > STILL_TOLERANCE
        found["still_window_s"] = round(samples[-1]["t_s"] - first["t_s"], 3)
        refused = self.call("POST", "/apply", {})
        found["apply_refused"] = refused.status_code == 409 and "recovery" in refused.text
        reset = self.call("POST", "/reset")
        found["reset_refused"] = reset.status_code == 409 and "recovery" in reset.text
        # each cup as the restarted world has it: where it was just before the kill (the truth read then, a few
        # tens of ms before) or as the journal last recorded it (the executor's last observation) — a cup
        # released in between is in either; anything else was lost or moved by the restart
        after_cups = [c["state"] for c in self.get("/sim/truth")["cups"]]
        journal_cups = [c.get("state") for c in job.get("cups") or []] or list(before_cups)
        found["cups_at_kill"], found["cups_journal"], found["cups_restarted"] = before_cups, journal_cups, after_cups
        found["cups_kept"] = all(a in (b, j) for a, b, j in zip(after_cups, before_cups, journal_cups))
        if found["recovery_needed"]:
            found.update(self.recover(job))
        # then the recovery must leave every cup as the restart found it, and account for each
        final_cups = found.get("cups_after") or after_cups
        found["cups_unaccounted"] = (
            sum(1 for a, b, j in zip(after_cups, before_cups, journal_cups) if a not in (b, j))
            + sum(1 for a, f in zip(after_cups, final_cups) if a != f)
            + sum(1 for c in found.get("recovery_cups") or [] if not c.get("accounted")))
        return found

    def recover(self, job: dict[str, Any], *, timeout_s: float = 120.0) -> dict[str, Any]:
        """Confirm the recovery, sample the devices while it retracts, and check its path and outcome."""
        confirmed = self.call("POST", "/recovery", {"confirm": True})
        found: dict[str, Any] = {"recovery_accepted": confirmed.status_code == 202}
        if not found["recovery_accepted"]:
            found["recovery_ok"], found["recovery_reason"] = False, confirmed.text
            return found
        samples = []
        started = time.monotonic()
        deadline = started + timeout_s
        while True:
            state = self.get("/state")
            samples.append(_device_sample(state))
            recovery = state.get("recovery") or {}
            if recovery.get("state") in ("done", "failed") or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        result = recovery.get("result") or {}
        found["recovery_ok"] = recovery.get("state") == "done" and bool(result.get("ok"))
        found["recovery_reason"] = result.get("reason")
        found["under_cow"], found["way_out"] = result.get("under_cow"), result.get("way_out")
        found["recovery_samples"] = len(samples)
        found["recovery_wall_s"] = round(time.monotonic() - started, 2)
        excess = legs_band_excess_mm(job.get("teats_robot_mm"), samples) if job.get("teats_robot_mm") else []
        # None: no sample inside the band's length at all (the effector never was between her legs)
        found["band_worst_excess_mm"] = round(max(excess), 3) if excess and max(excess) > -math.inf else None
        found["entered_legs_band"] = bool(excess) and max(excess) > 1e-6
        found["recovery_cups"] = result.get("cups") or []
        found["cups_after"] = [c["state"] for c in self.get("/sim/truth")["cups"]]
        found["still_needed_after"] = bool((self.get("/state").get("recovery") or {}).get("needed"))
        log(f"recovery of {job.get('job_id')}: {recovery.get('state')} ({result.get('reason') or 'ok'}), "
            f"under the cow: {result.get('under_cow')}, way out: {result.get('way_out')}, "
            + ("never between her legs" if found["band_worst_excess_mm"] is None
               else f"worst band excess {found['band_worst_excess_mm']} mm"))
        return found
