"""An abort while the robot is beside the cow at the cup stand (the retrieval): the retract backs out
along the aisle to neutral's distance, then goes sideways to neutral — the retrieval's own route
reversed (core/planning/retrieval.py) — never straight across, which would sweep the effector
through her hind leg (found by the crash bench for the restart recovery, issue 18)."""

from __future__ import annotations

from core.planning.mothership import neutral_pose
from tests.server.executor.fault_matrix import (
    assert_cups_accounted,
    assert_retracted_clear,
    inject_and_finish,
    restored,  # noqa: F401 - with rig: the module's lab, restored after every cell
    rig,  # noqa: F401
    start,
    wait_in_use,
)


def test_an_abort_at_the_cup_stand_backs_out_along_the_aisle_never_through_the_legs_band(rig):
    neutral_x_mm = float(neutral_pose(rig.limits)[0, 3])
    job_id = start(rig)
    wait_in_use(rig, job_id, lambda: float(rig.lab.robot.pose()[0, 3]) > neutral_x_mm + 250.0,
                "the robot beside the cow at the cup stand", phases=("retrieving",))
    job = inject_and_finish(rig, job_id, lambda: rig.executor.abort(job_id, "operator abort at the stand"))
    assert job["state"] == "aborted", (job["state"], job["reason"])
    assert_retracted_clear(rig, job)
    assert_cups_accounted(rig, job)
