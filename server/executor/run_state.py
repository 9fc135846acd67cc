"""A job's run state: everything the executor's modules know about the job running now.

`JobRun` declares every field (nothing is bolted on later); `Job` (job.py) is the record the API
shows, `JobRun` the working state around it. The three ways a running job ends early are the
exceptions below, raised inside the worker's threads and handled by the lifecycle (lifecycle.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any
from dataclasses import dataclass, field
from typing import TYPE_CHECKING  # noqa: F401

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.planning.conveyor import ConveyorFrame
from core.planning.plan import Plan
from server.executor.job import Job

if TYPE_CHECKING:
    from server.executor.following import ArmFollower
    from server.executor.teat_track import TeatTrack

__all__ = ["JobRun", "Estopped", "Aborted", "Failed", "TeatWatch", "TipsPredictor"]

TeatWatch = Callable[[], "ArrayLike | None"]
TipsPredictor = Callable[[float], ArrayLike]


class Estopped(Exception):
    """The E-stop latch is latched: end the job where it stands (nothing moves again)."""


class Aborted(Exception):
    """Abort the job (the message says why): stop, retract, end `aborted`."""


class Failed(Exception):
    """A device fault or timeout (the message says which): stop, recover, retract, end `fault`, latch."""

    def __init__(self, message: str, error: BaseException | None = None) -> None:
        super().__init__(message)
        self.error = error


@dataclass
class JobRun:
    """The job running now. `cancel` ends every wait of its steps (abort, E-stop); `teats_event` wakes
    the worker waiting for the teats (or an abort/E-stop meanwhile)."""

    job: Job
    schedule: str
    teat_watch: TeatWatch | None
    predict: TipsPredictor | None
    cancel: Any        # the clock's events (waits.event())
    teats_event: Any
    retrieval: Plan | None = None
    application: Plan | None = None
    teats: NDArray[np.float64] | None = None     # (4, 3) the clicked tips, robot frame
    abort_reason: str | None = None             # set by abort(); the plan loop raises Aborted with it
    plan_wake: Any = None                       # the plan loop's event: a step ending, abort(), an E-stop
    phase: str = "idle"                         # the job's state as the plan loop last set it
    under_cow: bool = False                     # the application plan is running (the retract goes out by the entry)
    threads: list[Any] = field(default_factory=list)  # step and follower threads, joined at the end
    thread: Any = None      # the worker
    track: TeatTrack | None = None              # the watch relative to the clicks (teat_track.py)
    follower: ArmFollower | None = None         # the arms following the tracked teats (following.py)
    conveyor: ConveyorFrame | None = None       # the controller tracks the platform: the plan's poses are in C
    tracking: bool = False                      # TRACK ON was accepted and not yet ended
    last_input_poll_s: float = -math.inf       # when the safety monitor last read the inputs (clock)

    def expected_tips(self, t_s: float) -> NDArray[np.float64] | None:
        """Where the plan puts the tips at clock time t_s: the prediction on a platform, else the clicks."""
        if self.predict is not None:
            return np.asarray(self.predict(t_s), float)
        return self.teats
