"""The simulation's clocks are the project's one clock (drivers/clock.py); this module keeps the old import path.

Twins compute motion as a function of clock time (a move started at t0 with a velocity profile is
at p(t)), so the world never needs a physics thread: it asks the clock and evaluates.
"""

from drivers.clock import Clock, ManualClock, RealTimeClock, SimClock

__all__ = ["Clock", "ManualClock", "RealTimeClock", "SimClock"]
