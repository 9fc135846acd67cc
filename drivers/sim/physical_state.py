"""The simulated lab's physical state kept across a console restart: the sim's stand-in for physics.

Real hardware does not forget where it is when the console process dies: the robot, the linear
axes and the servos stay where they are (their controllers keep power and their counts), the
cups stay on the pads, on the teats or on the floor, the vacuum stays on. In simulation the twins
live inside the console's process, so a `kill -9` would otherwise start a fresh world: every
device at its power-up place, every cup back on the stand. This module writes what physics would
keep — the robot's flange pose (and its Table 5.4 error), its digital outputs (the vacuum pads),
the linear axes' true and step-counted positions with grbl's homed state, each servo's drive
counter, output angle, gear flank, error and homed state with the drive's power state, every
cup's state (on the stand, held, attached to which teat, dropped; its opening), and the teats
(the rig's tips or the cow in the stall) — to `sim-state.json` in the data dir, and a restarted
simulation starts from it. A fresh data dir (no file) starts as before.

When: `SimStateKeeper.start()` samples the devices every `period_s` (0.1 s) of wall time and
writes when something changed — so at most 10 times a second while anything moves, and the
settled state of every move within one period of it coming to rest. The write is atomic (a
temporary file in the same directory, then `os.replace`): a kill between the two leaves the
previous complete file. No fsync: a killed process's writes are already in the kernel's page
cache; only a power cut could lose the last one, and this file models physics, not a record.

What it does not model: a real controller finishes the move in progress when its master dies
(or stops it on a heartbeat timeout); the sim stops every device where the last write saw it, at
most one period of motion back, at rest. Either way the console reads where the devices are
after its restart (the crash recovery never trusts the journal for positions). Tracking of a
rotary platform is not kept: the arm is at rest in the robot frame after a restart. A cup's
partial insertion (entered but not yet engaged) is not kept, nor a cow's sudden movements.

The state lives in the twins' and physics' private fields; this module is the one place that
reads and sets them for persistence (it is part of the simulation, as the twins are).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from drivers.servo import ServoState

__all__ = ["SimStateKeeper", "STATE_FILE_NAME", "snapshot", "restore"]

log = logging.getLogger(__name__)

STATE_FILE_NAME = "sim-state.json"
FORMAT_VERSION = 1
SERVO_KEYS = ("servo_1", "servo_2", "servo_3", "servo_4")


def _list(values: Any, digits: int = 6) -> list:
    return np.round(np.asarray(values, dtype=float), digits).tolist()


# -- reading ------------------------------------------------------------------------------------

def snapshot(lab: Any) -> dict[str, Any]:
    """Everything physics keeps, now (plain JSON types); `moving` says whether any device moved."""
    now = lab.clock.now_s()
    robot_twin, linear_twin = lab.twins["robot"], lab.twins["linear"]
    robot = robot_twin.physics
    with robot_twin._lock, robot._lock:  # noqa: SLF001 - the sim's own state (module docstring)
        T = np.asarray(robot.robot_frame_pose(now), float)
        flange = np.asarray(robot.flange_pose(now), float)
        robot_state = {"T_robot_flange": _list(T), "error_mm": _list(flange[:3, 3] - T[:3, 3]),
                       "outputs": {k: bool(v) for k, v in robot.outputs.items()}}
        moving = bool(robot.is_moving(now))
    linear = linear_twin.physics
    with linear_twin._lock:  # noqa: SLF001
        axes = linear._axes  # noqa: SLF001
        linear_state = {"true_mm": _list(linear.positions_mm(now)),
                        "machine_mm": _list(linear.machine_positions_mm(now)),
                        "zero_offset_mm": [float(a.zero_offset_mm) for a in axes],
                        "move_error_mm": [float(a.move_error_mm) for a in axes],
                        # homed and not homing: grbl keeps its home while it has power (a cycle in progress does not)
                        "homed": (bool(linear_twin._homed)  # noqa: SLF001
                                  and linear_twin._state in ("Idle", "Run", "Hold")),  # noqa: SLF001
                        "state": linear_twin._state}  # noqa: SLF001
        moving = moving or bool(linear.is_moving(now))
    servos = []
    for key in SERVO_KEYS:
        twin = lab.twins[key]
        with twin._lock:  # noqa: SLF001
            p = twin.physics
            drive = float(p.drive_angle_rad(now))  # (finishes a homing cycle that is over)
            servos.append({"drive_rad": drive, "output_rad": float(p._backlash_output(now)),  # noqa: SLF001
                           "error_rad": float(p._move_error(now)),  # noqa: SLF001
                           "offset_positive_rad": float(p._offset_positive),  # noqa: SLF001
                           "homed": bool(p.homed) and p._homing is None,  # noqa: SLF001
                           "power": twin._state.name})  # noqa: SLF001
            moving = moving or bool(p.is_moving(now))
    world = lab.world
    with world._lock:  # noqa: SLF001
        cups = world.cups
        cup_state = None if cups is None else {
            "states": [s.value for s in cups.states], "teat": list(cups.teat),
            "engaged": [bool(e) for e in cups.engaged], "openings_mm": _list(cups.openings)}
        cow = world.cow
        if cow is not None and getattr(cow, "seed", None) is not None:
            teats = {"cow": {"seed": int(cow.seed), "scene": world.scene_kind}}
        else:
            geometry = world.rig.geometry()
            teats = {"rig": {"tips_mm": _list(geometry.tips_mm), "axes": _list(geometry.axes)}}
    return {"version": FORMAT_VERSION, "t_s": round(float(now), 4), "moving": moving, "robot": robot_state,
            "linear": linear_state, "servos": servos, "cups": cup_state, "teats": teats}


# -- setting ------------------------------------------------------------------------------------

def restore(lab: Any, state: dict[str, Any]) -> None:
    """Put the fresh twins where `state` says, at rest, before any driver has talked to them."""
    if int(state.get("version", -1)) != FORMAT_VERSION:
        raise ValueError(f"version: expected {FORMAT_VERSION}, got {state.get('version')!r}")
    now = lab.clock.now_s()
    world = lab.world
    teats = state["teats"]
    if "cow" in teats:  # the same cow back in the stall (the same seed draws the same cow)
        world.new_cow(int(teats["cow"]["seed"]), scene=teats["cow"]["scene"])
    else:
        world.set_teats(np.asarray(teats["rig"]["tips_mm"], float), np.asarray(teats["rig"]["axes"], float))
    _restore_robot(lab.twins["robot"], state["robot"])
    _restore_linear(lab.twins["linear"], state["linear"], now)
    for key, saved in zip(SERVO_KEYS, state["servos"]):
        _restore_servo(lab.twins[key], saved, now)
    if state.get("cups") is not None and world.cups is not None:
        _restore_cups(world, state["cups"])


def _restore_robot(twin: Any, saved: dict[str, Any]) -> None:
    robot = twin.physics
    with twin._lock, robot._lock:  # noqa: SLF001
        robot._motion, robot._track = None, None  # noqa: SLF001 - at rest, not tracking
        robot._T_rest = np.asarray(saved["T_robot_flange"], float)  # noqa: SLF001
        robot._error_rest = np.asarray(saved["error_mm"], float)  # noqa: SLF001
        for name, value in saved["outputs"].items():
            if name in robot.outputs:
                robot.outputs[name] = bool(value)  # the vacuum pads keep holding their cups


def _restore_linear(twin: Any, saved: dict[str, Any], now: float) -> None:
    from drivers.sim.linear_physics import _Segment  # noqa: PLC0415 - the physics' own at-rest segment

    physics = twin.physics
    with twin._lock, physics._lock:  # noqa: SLF001
        for i, axis in enumerate(physics._axes):  # noqa: SLF001
            axis.zero_offset_mm = float(saved["zero_offset_mm"][i])
            axis.move_error_mm = float(saved["move_error_mm"][i])
            m, x = float(saved["machine_mm"][i]), float(saved["true_mm"][i])
            axis.timeline = [_Segment(-math.inf, m, m, x, x)]
        physics._timeline_version += 1  # noqa: SLF001
        twin._last_t = now  # noqa: SLF001
        if saved["homed"]:  # the controller kept its power and its home: Idle, not the power-up alarm
            twin._state, twin._alarm, twin._critical, twin._homed = "Idle", None, False, True  # noqa: SLF001
            twin._outbox.clear()  # noqa: SLF001
        twin._reset_parser()  # noqa: SLF001 - planned position = the restored machine position


def _restore_servo(twin: Any, saved: dict[str, Any], now: float) -> None:
    from drivers.sim.servo_physics import MotionProfile  # noqa: PLC0415

    with twin._lock:  # noqa: SLF001
        p = twin.physics
        p._homing = None  # noqa: SLF001
        p._offset_positive = float(saved["offset_positive_rad"])  # noqa: SLF001
        p._profile = MotionProfile.at_rest(now, float(saved["drive_rad"]))  # noqa: SLF001
        p._pieces = []  # noqa: SLF001
        p._output_before = p._output_at_rest = float(saved["output_rad"])  # noqa: SLF001
        p._error_from = p._error_to = float(saved["error_rad"])  # noqa: SLF001
        p.homed = bool(saved["homed"])
        if saved.get("power") == ServoState.OPERATION_ENABLED.name:
            # an enabled drive keeps holding the arm while its master is gone
            from drivers.epos import objects as od  # noqa: PLC0415

            twin._state = ServoState.OPERATION_ENABLED  # noqa: SLF001
            twin._controlword = od.CMD_ENABLE_OPERATION  # noqa: SLF001


def _restore_cups(world: Any, saved: dict[str, Any]) -> None:
    from drivers.sim.cup_physics import CupState  # noqa: PLC0415

    with world._lock:  # noqa: SLF001
        cups = world.cups
        cups.reset()
        cups.states = [CupState(s) for s in saved["states"]]
        cups.teat = [None if t is None else int(t) for t in saved["teat"]]
        cups.engaged = [bool(e) for e in saved["engaged"]]
        cups.openings = np.asarray(saved["openings_mm"], float)
        for c in range(4):
            if cups.engaged[c] and cups.teat[c] is not None:
                cups._entered[c, cups.teat[c]] = True  # noqa: SLF001 - an engaged cup is inside its teat
        world._t_last = None  # noqa: SLF001 - the next update starts sampling from the restored devices
        world._pads_last = None  # noqa: SLF001


# -- the file -----------------------------------------------------------------------------------

class SimStateKeeper:
    """Keeps `data_dir/sim-state.json` up to date with the simulated lab's physical state."""

    def __init__(self, lab: Any, data_dir: str | os.PathLike[str], *, period_s: float = 0.1) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: must be a finite number > 0, got {period_s!r}")
        self.lab = lab
        self.path = Path(data_dir) / STATE_FILE_NAME
        self.period_s = float(period_s)
        self.writes = 0
        self._last: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def restore(self) -> dict[str, Any] | None:
        """Start the simulation from the file if there is one; returns what was restored (None: no
        file, a fresh world). An unreadable file is reported and left for a person to look at."""
        if not self.path.exists():
            return None
        try:
            state = json.loads(self.path.read_text())
            restore(self.lab, state)
        except (OSError, ValueError, KeyError, TypeError, IndexError) as error:
            log.error("%s: cannot restore the simulated lab from it (%s: %s); starting a fresh world",
                      self.path, type(error).__name__, error)
            return None
        return state

    def write_now(self) -> bool:
        """Write the state if it changed since the last write; True if written."""
        with self._lock:
            state = snapshot(self.lab)
            text = json.dumps({k: v for k, v in state.items() if k != "t_s"}, sort_keys=True)
            if text == self._last:
                return False
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(json.dumps(state, sort_keys=True))
            os.replace(tmp, self.path)
            self._last = text
            self.writes += 1
            return True

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._loop, name="sim-state", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop sampling and write the final state (a clean shutdown keeps it too)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        try:
            self.write_now()
        except Exception:  # noqa: BLE001 - shutting down must finish
            log.exception("could not write %s at shutdown", self.path)

    def _loop(self) -> None:
        # Paced by a wall-time wait: it samples devices for a file, it decides nothing.
        while not self._stop.wait(self.period_s):
            try:
                self.write_now()
            except Exception:  # noqa: BLE001 - a failed sample must not end the keeper
                log.exception("could not write %s", self.path)
