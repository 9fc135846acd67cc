"""`inproc://NAME`: pyserial's name for drivers/sim/inproc.py's in-process twin link."""

from drivers.sim.inproc import InProcessSerial as Serial

__all__ = ["Serial"]
