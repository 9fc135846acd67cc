"""Running an application on a rotary platform with the robot controller tracking it (TRACK ON).

The plan (core/planning/conveyor.py) is the static rig's plan in the tracking frame C, which is the
robot frame at the TRACK ON instant turning with the platform; so the executor runs it as it runs a
static plan — the arms following the tracked teats included — once the controller tracks. What
differs, and lives here:
- which jobs run this way: a platform prediction (core.tracking.platform.StallPrediction, it knows
  the platform's centre and ω) with `rotary.follow_stall` and `rotary.conveyor_tracking` on (the
  only way the executor runs a rotary job: planning.py refuses one without);
- `ConveyorTracking`: TRACK ON once the stall is in reach, the plan made again for the instant the
  controller reports, TRACK OFF behind the cow (after an E-stop the reset ends it, executor.py);
- the teats' tracked motion relative to the platform (TeatTrack: the watch minus the carried
  clicks) is a robot-frame displacement; the arms aim in C, so `TrackInFrame` turns it into C with
  the platform's turn at the instant it is predicted for (≈ 0.1 rad over a routine at 0.1 m/s on
  an 8 m platform: 0.3 mm on a 3 mm sway — small, but free to get right).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from core.planning.conveyor import ConveyorFrame, plan_conveyor_application
from core.planning.plan import Plan
from drivers.errors import DeviceError
from server.executor.errors import NoValidPlanError
from server.executor.run_state import Aborted, Failed, JobRun

if TYPE_CHECKING:
    from server.executor.context import ExecutorContext

__all__ = ["TrackInFrame", "conveyor_platform", "ConveyorTracking"]


def conveyor_platform(predict: Any, limits: Any) -> Any | None:
    """The RotaryPlatform to track, if this job's application runs with the controller tracking it."""
    if predict is None or not (limits.rotary_follow_stall and limits.rotary_conveyor_tracking):
        return None
    platform = getattr(predict, "platform", None)
    if platform is None or not hasattr(platform, "omega_rad_s") or not hasattr(platform, "centre_mm"):
        return None
    return platform


class TrackInFrame:
    """A TeatTrack's robot-frame displacements seen in the tracking frame C (vectors turned by −Δθ(t))."""

    def __init__(self, track: Any, frame: ConveyorFrame) -> None:
        self._track = track
        self._frame = frame

    def _turn(self, vectors: NDArray[np.float64] | None, t_s: float) -> NDArray[np.float64] | None:
        if vectors is None:
            return None
        a = -float(self._frame.angle_rad(t_s))
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.asarray(vectors, float) @ R.T

    @property
    def ready(self) -> bool:
        return bool(self._track.ready)

    def predict_mm(self, t_s: float) -> NDArray[np.float64] | None:
        return self._turn(self._track.predict_mm(t_s), t_s)

    def aim_offsets_mm(self) -> NDArray[np.float64] | None:
        return self._turn(self._track.aim_offsets_mm(), self._track.clock.now_s())

    def movement_mm(self) -> NDArray[np.float64] | None:
        # a norm is what the abort reads; turned anyway so that every vector from here is in C
        return self._turn(self._track.movement_mm(), self._track.clock.now_s())

    def __getattr__(self, name: str) -> Any:  # everything else (failed, stop, bias_mm, ...) as the track has it
        return getattr(self._track, name)


class ConveyorTracking:
    """TRACK ON / OFF for a job's application. checked(plan, what) -> plan raises NoValidPlanError
    (planning.py: the planner's validate and the executor's guard)."""

    def __init__(self, ctx: ExecutorContext, checked: Callable[[Plan, str], Plan]) -> None:
        self.ctx = ctx
        self.checked = checked

    def start(self, run: JobRun, plan: Plan, check_safety: Callable[[JobRun], None]) -> Plan:
        """TRACK ON when the plan says the stall is in reach, then the plan for the actual instant.

        Frame C is the robot frame at the TRACK ON instant, which the PC knows only to the link's
        latency (1 ms at 0.1 m/s is 0.1 mm), so the plan is made again for the instant the
        controller reports (a static plan: tens of ms; the arm meanwhile stands still in C)."""
        ctx, waits = self.ctx, self.ctx.waits
        frame: ConveyorFrame = plan.info["conveyor"]
        # the stall is not in reach before (wait_for_reach)
        waits.sleep_until(frame.t_on_s, lambda: check_safety(run))
        check_safety(run)
        robot = ctx.lab.robot
        platform = conveyor_platform(run.predict, ctx.limits)
        try:
            robot.start_tracking(frame.centre_xy_mm)
            run.tracking = True
            # The instant C was fixed, in clock time, from the controller's own angle since then
            # (θ − θ0 over ω): exact to the status round trip, whatever the TRACK ON's latency was.
            before = waits.now_s()
            state, angle_rad = robot.tracking_state()
            after = waits.now_s()
        except DeviceError as error:
            raise Failed(f"the robot controller did not start tracking the platform: {error}", error) from error
        if state != "ON":
            raise Failed(f"the robot controller reports tracking {state} right after synchronising")
        omega = float(platform.omega_rad_s)  # type: ignore[union-attr]
        t_on = 0.5 * (before + after) - (float(angle_rad) / omega if omega != 0.0 else 0.0)
        run.job.planned["conveyor_t_on_s"] = round(t_on, 4)
        run.job.planned["conveyor_t_on_late_s"] = round(t_on - frame.t_on_s, 4)
        cost = ctx.limits.planning_latency_s  # modelled (config [latency]): the host's speed never moves t0
        started = waits.perf_s()
        try:
            fresh = plan_conveyor_application(run.predict, platform.centre_mm[:2], platform.omega_rad_s,  # type: ignore[arg-type, union-attr]
                                              ctx.lab.effector, ctx.limits, t_on_s=t_on,
                                              t0_s=max(t_on, waits.now_s() + 1.5 * cost + 0.02),
                                              schedule=run.schedule,  # type: ignore[arg-type]
                                              start=run.retrieval.final_state(),  # type: ignore[union-attr]
                                              workspace=robot.workspace, allow_wait=False)
            fresh = self.checked(fresh, "application plan")
        except (NoValidPlanError, ValueError) as error:
            reasons = list(getattr(error, "reasons", [str(error)]))
            run.job.planned["replan_refused"] = reasons
            raise Aborted("tracking the platform, the plan for the actual start found no valid plan: "
                          + "; ".join(reasons)) from error
        run.job.planned["conveyor_replan_wall_s"] = round(waits.perf_s() - started, 4)
        run.application, run.conveyor = fresh, fresh.info["conveyor"]
        return fresh

    def end(self, run: JobRun) -> None:
        """TRACK OFF after the routine (the arm back behind the cow): it coasts to rest in the robot frame."""
        if not run.tracking:
            return
        try:
            self.ctx.lab.robot.stop_tracking()
        except DeviceError as error:
            raise Failed(f"the robot controller did not stop tracking the platform: {error}", error) from error
        run.tracking = False
