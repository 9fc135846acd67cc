"""What one plan step does on the devices, in its own thread (plan_runner.py starts it).

RobotMove: each waypoint as its own MOVEL (the plan runner is told when each segment starts, to
measure lateness). The rise: the world samples the cups finely from here, the arm follower (if
the arms follow, following.py) brings the world up to each of its sends, the tracked shift the
arms absorb is recorded, and at the top the missed cups are tried again (reattach.py); in
simulation the cups' placement errors are taken there. LinearMove / ServoMove: the drives, with
`on_commanded` once every drive has accepted its target. SetOutputs: the pads (the cup model is
told), then the step's dwell. CheckAttachment: the cups observed. Wait: a dwell.

The outcome goes into `box` for the plan loop: "end_s" always, "error" (handed to the worker,
which turns it into a fault, an abort or an E-stop) or "cancelled".
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from core.planning.plan import CheckAttachment, LinearMove, RobotMove, ServoMove, SetOutputs, Step, Wait
from server.executor.actions import Cancelled
from server.executor.context import ExecutorContext
from server.executor.guard import TargetGuard
from server.executor.reattach import abort_if_cups_missed_together, reattach_missed_cups
from server.executor.run_state import Failed, JobRun

__all__ = ["StepActions"]


class StepActions:
    def __init__(self, ctx: ExecutorContext) -> None:
        self.ctx = ctx

    def run(self, run: JobRun, step: Step, guard: TargetGuard, box: dict[str, Any],
            on_segment: Callable[[int], None], on_commanded: Callable[[], None] | None = None) -> None:
        ctx = self.ctx
        actions, cups = ctx.actions, ctx.cups
        try:
            deadline = ctx.waits.step_deadline(step.duration_s)
            a = step.action
            if isinstance(a, RobotMove):
                self._robot_move(run, step, a, guard, deadline, on_segment)
            elif isinstance(a, LinearMove):
                actions.linear_move(a.targets_mm, guard, run.cancel, deadline, duration_s=step.duration_s,
                                    on_start=on_commanded)
            elif isinstance(a, ServoMove):
                actions.servo_move(a.targets_rad, a.axes, guard, run.cancel, deadline, duration_s=step.duration_s,
                                   on_start=on_commanded)
            elif isinstance(a, SetOutputs):
                on = any(a.outputs.values())
                actions.set_outputs(a.outputs)
                cups.note_pads(on, at_stand=step.phase == "retrieving", at_top=step.phase == "releasing")
                actions.sleep(step.duration_s, run.cancel)
            elif isinstance(a, CheckAttachment):
                run.job.cups = ctx.observer.observe()
                cups.set_fine(False)
                actions.sleep(step.duration_s, run.cancel)
            elif isinstance(a, Wait):
                actions.sleep(step.duration_s, run.cancel)
            else:  # check_plan refuses these; never let one pass as "done"
                raise Failed(f"step {step.name!r}: the executor does not know the action {type(a).__name__}")
        except Cancelled:
            box["cancelled"] = True
        except BaseException as error:  # noqa: BLE001 - handed to the worker
            box["error"] = error
        finally:
            box["end_s"] = ctx.waits.now_s()

    def _robot_move(self, run: JobRun, step: Step, a: RobotMove, guard: TargetGuard, deadline: float,
                    on_segment: Callable[[int], None]) -> None:
        ctx = self.ctx
        # the arms follow the tracked teats (run.follower, from the end of the approach): the robot
        # itself never shifts
        follower = run.follower
        rise = step.name == "rise"
        if rise:
            ctx.cups.set_fine(True)
            if follower is not None:
                follower.precise.set()
                moved = run.track.movement_mm() if run.track is not None else None
                if moved is not None:  # the udder's tracked shift the arms absorb (no robot shift)
                    run.job.planned["tracked_shift_mm"] = np.round(moved.mean(axis=0), 3).tolist()
        for k, pose in enumerate(a.path):
            ctx.actions.robot_move(np.array(pose), a.speed_mm_s, guard, run.cancel, deadline,
                                   on_start=(lambda k=k: on_segment(k - 1)) if k > 0 else None)
        if not rise:
            return
        try:
            retried = None
            if follower is not None:  # cups no teat went into: try again (reattach.py)
                retried = reattach_missed_cups(ctx, run, np.array(a.path[-1]), a.speed_mm_s, guard)
            abort_if_cups_missed_together(ctx, run, retried)  # most still missed: the udder is elsewhere
        finally:
            if ctx.cups.ground_truth:  # scoring: where the cups ended, an abort's included
                errors = ctx.cups.placement_errors()
                run.job.placement_error_mm = errors
                ctx.events.emit("placement_error", run, cups=errors)
