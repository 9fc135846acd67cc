"""What the executor's modules share: one typed object, built once by the facade (executor.py).

Each module gets this and the few callbacks it needs (see executor.py for who calls whom); none
reaches into another's privates. The modules:

    executor.py      JobExecutor: the public API, the job registry, E-stop and reset
    lifecycle.py     the job worker: retrieval → teats → application → park, and how a job ends
    planning.py      the plans for a job: checked, guarded, the application planned when the teats come
    plan_runner.py   one plan on the devices: when each step starts, the job's phase
    step_actions.py  what each step does on the devices (the rise: arms following, re-attach)
    safety.py        the checks of every tick: latch, abort, inputs, the tracked teats
    recovery.py      after an abort or fault: stop, recover the devices, retract (one fold-home)
    conveyor.py      a rotary application with the controller tracking the platform (TRACK ON/OFF)
    following.py     the arms following the tracked teats; teat_track.py the tracked motion
    reattach.py      a missed cup tried again at the top of the rise
    actions.py       each action on the drivers, blocking, guarded, through the send gate
    cup_observer.py  the cups observed, their changes as events; cups.py their source
    events.py        events, state changes, plans to the outside; job.py the job's record
    run_state.py     the running job's typed state, and how a run ends early
    latch.py         the one E-stop latch; estop.py StopAll; guard.py the last check before a send
    waits.py         every wait, deadline and time reading
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from core.effector import joints_from_actuators
from core.planning.limits import MotionLimits
from core.planning.plan import DeviceState
from server.executor.actions import DeviceActions, SendGate
from server.executor.cup_observer import CupObserver
from server.executor.estop import StopAll
from server.executor.events import EventEmitter
from server.executor.latch import EstopLatch
from server.executor.run_state import Estopped
from server.executor.waits import Waits

__all__ = ["ExecutorContext"]


@dataclass(frozen=True)
class ExecutorContext:
    lab: Any                  # drivers.lab.Lab: robot, linear, servos, io, effector, clock (world in simulation)
    limits: MotionLimits
    waits: Waits
    latch: EstopLatch
    gate: SendGate
    actions: DeviceActions
    cups: Any                 # the cup source (cups.py)
    observer: CupObserver
    events: EventEmitter
    stop_all: StopAll

    @property
    def clock(self) -> Any:
        return self.lab.clock

    def device_state(self) -> DeviceState:
        """Where the devices are now, in plan terms (flange pose, joint values of eq. 2.1)."""
        lab = self.lab
        T = np.asarray(lab.robot.pose(), float)
        linear = np.asarray(lab.linear.positions_mm(), float)
        servo = np.array([s.angle_rad() for s in lab.servos], float)
        x_L, theta = joints_from_actuators(lab.effector, linear, servo)
        return DeviceState(T, x_L, theta)

    def raise_if_latched(self) -> None:
        """Estopped if the E-stop latch is latched (a retract checks it between moves)."""
        if self.latch.is_latched:
            raise Estopped()
