"""The checks of every tick while a job runs (thesis §2.2.1, §2.2.3): raise to end the job.

- E-stop — the latch is latched (the API, the `estop` input, a fault that could not be
  recovered): `Estopped`, the job ends where it stands. The `estop` input itself trips the
  executor's E-stop (`estop("estop input")`: every device stopped at once, latched).
- Abort — `abort(job_id)` (its reason); the cow-movement input while the effector is at or under
  the cow (approaching to releasing); the tracked udder — its four teats' mean shift — more than
  `limits.teat_movement_abort_mm` from where the plan put the cups (approaching to applying): the
  displacement since the click instant, averaged over three reads (teat_track.py), so neither the
  click's own error nor one frame's noise nor one teat's estimate counts as movement — before the track has fitted the click's offset, the raw
  watch against the plan's tips; a watch that fails aborts too (a blind tracker must not hide a
  moving cow). `Aborted` with the reason.
- Stale teats — while the cups are retrieved, the watch's newest measurement older than
  `limits.teat_watch_max_age_s` (or none that long since the teats were known, or the job began if
  later; nothing is checked before the teats are known): `Aborted` before the
  effector goes under the cow, where the floor cameras lose the tips (a tracker that stalled or
  lost the teats must not send the cups to where they were).
- The inputs are read at most every INPUT_POLL_S clock seconds (each read is a serial exchange).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.errors import DeviceError
from server.executor.context import ExecutorContext
from server.executor.run_state import Aborted, Estopped, Failed, JobRun

__all__ = ["SafetyMonitor", "COW_PHASES", "WATCH_PHASES", "FRESH_WATCH_PHASES", "INPUT_POLL_S"]

COW_PHASES = ("approaching", "positioning", "applying", "releasing")  # cow-movement input aborts here
WATCH_PHASES = ("approaching", "positioning", "applying")             # tracked teats abort here (§2.2.1)
FRESH_WATCH_PHASES = ("retrieving",)   # the watch must be fresh here: next the effector goes under the cow
INPUT_POLL_S = 0.02       # clock seconds between reads of the estop / cow_movement inputs (50 Hz: each read is
                          # a GETIO round trip; the controller itself stops the arm on its E-stop input)


class SafetyMonitor:
    """estop(source): the executor's E-stop, for the `estop` input."""

    def __init__(self, ctx: ExecutorContext, estop: Callable[[str], Any]) -> None:
        self.ctx = ctx
        self.estop = estop

    def check(self, run: JobRun) -> None:
        ctx = self.ctx
        if ctx.latch.is_latched:
            raise Estopped()
        if run.abort_reason is not None:
            raise Aborted(run.abort_reason)
        now = ctx.waits.now_s()
        if now - run.last_input_poll_s >= INPUT_POLL_S:
            run.last_input_poll_s = now
            try:
                inputs = ctx.lab.io.inputs()
            except DeviceError as error:
                raise Failed(f"cannot read the inputs: {error}", error) from error
            if inputs.get("estop"):
                self.estop("estop input")
                raise Estopped()
            if inputs.get("cow_movement") and run.phase in COW_PHASES:
                raise Aborted(f"the cow moved (cow_movement input) while {run.phase}")
            if run.teat_watch is not None and run.phase in WATCH_PHASES:
                self.check_teats(run)
            if run.teat_watch is not None and run.phase in FRESH_WATCH_PHASES:
                self.check_fresh(run, now)

    def check_fresh(self, run: JobRun, now_s: float) -> None:
        track = run.track
        if track is None:
            return
        if track.failed is not None:  # e.g. the cameras lost (server/live_tracking.py): say so now, not when stale
            error = track.failed
            raise Aborted(f"the teat watch failed ({type(error).__name__}: {error}) while {run.phase}: not going "
                          "under the cow without seeing the teats")
        limit = self.ctx.limits.teat_watch_max_age_s
        newest = track.newest_sample_s()
        # a tracker starts from the selection: before the teats are known there is nothing to be stale
        # (a job may begin its retrieval before the clicks, the overlapped schedule and a rotary's);
        # with none yet, its age counts from when they became known or the job began, the later
        known = getattr(track, "known_s", None)
        if known is None:
            return
        began = known if run.job.created_s is None else max(run.job.created_s, known)
        since = newest if newest is not None else began
        if since is not None and now_s - since > limit:
            what = (f"the cameras' newest measurement of the teats is {now_s - since:.1f} s old" if newest is not None
                    else f"the cameras have not measured the teats in the {now_s - since:.1f} s since they were "
                         "selected or the job began")
            raise Aborted(f"{what} (> {limit:g} s) while {run.phase}: not going under the cow on old teat positions")

    def check_teats(self, run: JobRun) -> None:
        limit = self.ctx.limits.teat_movement_abort_mm
        track = run.track
        if track is not None and track.failed is not None:
            error = track.failed
            raise Aborted(f"the teat watch failed ({type(error).__name__}: {error}); cannot see the teats")
        if track is not None and track.ready:
            # the tracked displacement since the click (the click's own error is not a movement)
            moved_mm = track.movement_mm()
            if moved_mm is None:
                return
            # The udder moves as one body (a step, a kick): its shift is the four teats' mean one. One
            # teat's own estimate off by a few mm (seen in one image while the effector blocks the
            # other, issue 15) is not the cow moving; averaged, it weighs a quarter.
            shift = moved_mm.mean(axis=0)
            moved = float(np.linalg.norm(shift))
            if moved > limit:
                per_teat = ", ".join(f"{v:.1f}" for v in np.linalg.norm(moved_mm, axis=1))
                raise Aborted(f"the udder moved {moved:.1f} mm (its four teats' mean shift; per teat {per_teat} mm) "
                              f"from where the plan put the cups (> {limit:g} mm) while {run.phase}")
            return
        try:
            seen = run.teat_watch()  # type: ignore[misc]
        except Exception as error:  # noqa: BLE001 - a broken tracker must not hide a moving cow
            raise Aborted(f"the teat watch failed ({type(error).__name__}: {error}); cannot see the teats") from error
        if seen is None:
            return
        at_s = self.ctx.waits.now_s()
        if isinstance(seen, tuple):  # (tips, the clock time of their frame): compared where the plan had
            seen, at_s = seen[0], float(seen[1])  # them then (on a platform moving 0.1 m/s, 80 ms is 8 mm)
        tips = np.asarray(seen, float).reshape(4, 3)
        expected = run.expected_tips(at_s)
        if expected is None:
            return
        moved_mm = tips - expected
        moved = float(np.linalg.norm(moved_mm.mean(axis=0)))  # the udder's shift, as above
        if moved > limit:
            per_teat = ", ".join(f"{v:.1f}" for v in np.linalg.norm(moved_mm, axis=1))
            raise Aborted(f"the udder moved {moved:.1f} mm (its four teats' mean shift; per teat {per_teat} mm) "
                          f"from where the plan put the cups (> {limit:g} mm) while {run.phase}")
