"""What the console does when a device changes state (server/devices.py): it tells the operator, and
it keeps the bring-up (homing, server.app._bring_up → server.executor.prepare_lab) honest.

- Every change is a "device" event on the WebSocket; a device lost (connected → faulted or
  disconnected) is also a fault, recorded with the session.
- At start, bring-up runs at once when every motion device is connected, as before; otherwise it
  waits ("waiting") and starts by itself when the last of them connects — what the start would
  have done had they been there.
- A motion device lost after the axes were homed makes homing "needed": it may have lost power
  and its home with it (an EPOS counts from its home sensor; grbl starts in ALARM:11 after power-up).
  Homing moves the arms, so a cable going back in does not start it: the operator does
  (POST /api/v1/bringup, the dashboard's Home axes), and Apply says so until then.
"""

from __future__ import annotations

from typing import Any

from server.devices import CONNECTED, DISCONNECTED, MOTION_DEVICES, DeviceStatus

__all__ = ["on_device_change", "bring_up_when_connected", "home_again", "BringUpRefused"]


class BringUpRefused(RuntimeError):
    """Homing cannot start now (409): the message says why."""


def _missing_motion(services: Any) -> list[str]:
    return [status.name for status in services.devices.not_connected(MOTION_DEVICES)]


def bring_up_when_connected(services: Any) -> None:
    """Bring up now if every motion device is connected, else wait for them ("waiting")."""
    from server.app import _bring_up  # noqa: PLC0415 - the one bring-up routine lives with the app

    missing = _missing_motion(services)
    if missing:
        services.bringup = {"state": "waiting",
                            "error": f"bring-up waits for {', '.join(missing)} to connect; it starts by itself then"}
        return
    _bring_up(services)


def home_again(services: Any) -> dict[str, Any]:
    """The operator's Home axes: run the bring-up again (BringUpRefused if it cannot start now)."""
    if services.executor is None:
        raise BringUpRefused("the job executor is not available in this build: nothing to home with")
    if services.bringup.get("state") == "running":
        raise BringUpRefused("the bring-up is already running")
    try:
        busy = bool(services.executor.state().get("busy"))
    except Exception:  # noqa: BLE001
        busy = False
    if busy:
        raise BringUpRefused("a job is running: home the axes after it has ended")
    if services.estop_state().get("latched"):
        raise BringUpRefused("E-stop is latched: POST /api/v1/reset first")
    missing = _missing_motion(services)
    if missing:
        raise BringUpRefused(f"{', '.join(missing)} not connected: reconnect first (homing needs every motion device)")
    from server.app import _bring_up  # noqa: PLC0415

    _bring_up(services)
    return dict(services.bringup)


def on_device_change(services: Any, name: str, old: str, status: DeviceStatus) -> None:
    """The supervisor's listener (any thread)."""
    entry = status.as_json(services.lab.clock.now_s())
    services.bus.publish("device", {"name": name, "was": old, **entry})
    if old == CONNECTED and status.state != CONNECTED:
        services.fault(f"device {name}", f"{name} is {status.state} ({status.port}): {status.error}")
    bringup = services.bringup.get("state")
    if name not in MOTION_DEVICES:
        return
    if status.state == DISCONNECTED and old != DISCONNECTED and bringup in ("done", "running") and status.ever_connected:
        services.bringup = {"state": "needed",
                            "error": f"{name} was lost ({status.error}); it may have lost its home"}
    elif status.state == CONNECTED and bringup == "waiting":
        bring_up_when_connected(services)
