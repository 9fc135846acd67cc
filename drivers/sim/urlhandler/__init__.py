"""pyserial URL handlers for the simulation (pyserial imports `protocol_<scheme>` from here)."""
