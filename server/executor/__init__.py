"""The job executor: runs the mothership routine's plans on the lab's drivers, safely (issue 5).

    from server.executor import JobExecutor, prepare_lab
    executor = JobExecutor(lab, limits, on_event=callback)
    job_id = executor.start_job(schedule="overlapped")        # retrieval starts
    executor.provide_teats(job_id, tips_robot_mm)              # (4, 3) mm, robot frame
    executor.wait(job_id)                                      # or poll executor.job(job_id)
    executor.estop("api"); executor.reset()

The package's modules and who does what: server/executor/context.py.
"""

from server.executor.errors import (
    EstopLatchedError,
    ExecutorError,
    JobBusyError,
    JobNotFoundError,
    JobStateError,
    NoValidPlanError,
    ResetRefusedError,
    TargetRefusedError,
)
from server.executor.executor import SCHEDULES, JobExecutor
from server.executor.guard import TargetGuard
from server.executor.job import FINAL_STATES, STATES
from server.executor.latch import EstopLatch
from server.executor.prepare import prepare_lab, return_cups_to_stand
from server.executor.teat_watch import sim_teat_watch

__all__ = [
    "JobExecutor", "SCHEDULES", "EstopLatch", "STATES", "FINAL_STATES", "TargetGuard", "prepare_lab", "return_cups_to_stand",
    "sim_teat_watch", "ExecutorError", "JobBusyError", "NoValidPlanError", "EstopLatchedError", "ResetRefusedError",
    "JobNotFoundError", "JobStateError", "TargetRefusedError",
]
