"""Where each of the four cups is, at every moment: on the stand, held by its pad, attached, dropped.

Two sources, one interface (`observe() -> list[dict]`, one entry per cup 1..4):

- `WorldCups` (simulation): the ground truth of drivers/sim/world.py. `observe()` also brings the
  world's cup history up to now — the world samples the effector's path between updates, so the
  executor calls it before every command it sends and at every tick (a robot move replacing the
  last one, or a pad switching, must not fall between two updates). It knows the true teats, so
  it can give each cup's placement error (`placement_errors`).
- `PadCupModel` (hardware, no cup sensors in the thesis's rig): a model from what the executor
  did with the pads. A cup is `on_stand` until its pad switched on at the stand contact, `held`
  while its pad is on, and on release `attached` if the optional `cup_sensor(index) -> bool`
  says so (e.g. a milking-vacuum flow sensor) — without a sensor, released at the top of a
  full application stroke counts as `attached` with `verified: False`, anywhere else `dropped`.

Simulation cost: the world samples the effector's path every `max_step_mm` of cup motion (2 mm,
about 1 ms of CPU per sample), which at an accelerated clock is more CPU than two cores have
while the robot crosses the lab. Fine steps matter only while a cup can enter a teat — from the
start of the application rise to the end of the release (drivers/sim/cup_physics.py: entry is a
rise through the tip height inside the capture radius, interpolated within a sample; picking a
cup off the stand is decided at the pad-switching instant). `WorldCups.set_fine(False)` lets the
world sample every `coarse_step_mm` (default 25 mm) elsewhere; the executor switches to fine
steps (the world's configured value) before the rise and back after the attachment check.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from core.effector import EffectorConstants, cup_positions_robot

CUP_STATES = ("on_stand", "held", "attached", "dropped")


class WorldCups:
    """Cup states from the simulated world (ground truth)."""

    ground_truth = True

    def __init__(self, world: Any, clock: Any, constants: EffectorConstants, *, coarse_step_mm: float = 25.0) -> None:
        self.world, self.clock, self.constants = world, clock, constants
        self.fine_step_mm = float(world.max_step_mm)
        self.coarse_step_mm = max(float(coarse_step_mm), self.fine_step_mm)

    def set_fine(self, fine: bool) -> None:
        """Fine path sampling (the world's own step) while cups can enter teats, coarse elsewhere."""
        self.world.update(self.clock.now_s())  # the path so far at the old step
        self.world.max_step_mm = self.fine_step_mm if fine else self.coarse_step_mm

    def observe(self) -> list[dict[str, Any]]:
        state = self.world.update(self.clock.now_s())
        return [{"cup": c.index + 1, "state": c.state.value, "teat": None if c.teat is None else c.teat + 1,
                 "engaged": bool(c.engaged), "opening_mm": [round(v, 3) for v in c.opening_mm], "verified": True}
                for c in state.cups]

    def engaged(self) -> list[bool] | None:
        """Per cup 1..4: a teat is inside it while its pad still holds it (the milk-line vacuum's
        reading on hardware; here the world's), now. The executor's re-attach check."""
        state = self.world.update(self.clock.now_s())
        return [bool(c.engaged) for c in state.cups][:4]

    def note_pads(self, on: bool, *, at_stand: bool = False, at_top: bool = False) -> None:
        """The world sees the pads itself; bring it up to the switching instant."""
        self.world.update(self.clock.now_s())

    def placement_errors(self) -> list[dict[str, Any]]:
        """Per cup: its opening (from the TRUE joint state) minus teat n's true tip, now (mm).

        Called at the top of the application stroke, before the pads release.
        """
        t = self.clock.now_s()
        joints = self.world.effector.joint_state(t)
        openings = cup_positions_robot(self.constants, joints.T_robot_flange, joints.x_L_mm, joints.theta_rad)
        tips = self.world.true_tips_robot(t)
        captures = list(getattr(self.world.cups, "capture", None) or [None] * 4)
        out = []
        for n in range(4):
            d = openings[n] - tips[n]
            row = {"cup": n + 1, "dx_mm": round(float(d[0]), 3), "dy_mm": round(float(d[1]), 3),
                   "horizontal_mm": round(float(np.hypot(d[0], d[1])), 3),
                   "height_above_tip_mm": round(float(d[2]), 3)}
            capture = captures[n] if n < len(captures) else None
            # where the opening crossed the tip's height (what decides the capture) and the worst
            # distance during the insertion after it (drivers/sim/cup_physics.py `capture`)
            row["capture_miss_mm"] = None if capture is None else round(capture["miss_mm"], 3)
            row["capture_miss_xy_mm"] = None if capture is None else [round(capture["miss_x_mm"], 3),
                                                                      round(capture["miss_y_mm"], 3)]
            row["capture_max_after_mm"] = None if capture is None else round(capture["max_after_mm"], 3)
            out.append(row)
        return out


class PadCupModel:
    """Cup states modelled from the pads (hardware without ground truth)."""

    ground_truth = False

    def __init__(self, cup_sensor: Callable[[int], bool] | None = None) -> None:
        self.cup_sensor = cup_sensor
        self.states = ["on_stand"] * 4
        self.verified = [True] * 4

    def observe(self) -> list[dict[str, Any]]:
        return [{"cup": n + 1, "state": self.states[n], "teat": n + 1 if self.states[n] == "attached" else None,
                 "engaged": False, "opening_mm": None, "verified": self.verified[n]} for n in range(4)]

    def engaged(self) -> list[bool] | None:
        """Per cup: the cup sensor's reading for the held cups (False for the others); None without
        a sensor (nothing to re-attach by: the executor then releases as planned)."""
        if self.cup_sensor is None:
            return None
        return [self.states[n] == "held" and bool(self.cup_sensor(n)) for n in range(4)]

    def note_pads(self, on: bool, *, at_stand: bool = False, at_top: bool = False) -> None:
        for n in range(4):
            if on and self.states[n] == "on_stand" and at_stand:
                self.states[n] = "held"
            elif not on and self.states[n] == "held":
                if self.cup_sensor is not None:
                    self.states[n] = "attached" if self.cup_sensor(n) else "dropped"
                    self.verified[n] = True
                else:
                    self.states[n] = "attached" if at_top else "dropped"
                    self.verified[n] = False

    def placement_errors(self) -> None:
        return None

    def set_fine(self, fine: bool) -> None:
        pass


def cup_source_for(lab: Any, *, cup_sensor: Callable[[int], bool] | None = None) -> WorldCups | PadCupModel:
    if getattr(lab, "world", None) is not None and getattr(lab.world, "cups", None) is not None:
        return WorldCups(lab.world, lab.clock, lab.effector)
    return PadCupModel(cup_sensor)


def count_states(cups: list[dict[str, Any]]) -> dict[str, int]:
    counts = {state: 0 for state in CUP_STATES}
    for cup in cups:
        counts[cup["state"]] = counts.get(cup["state"], 0) + 1
    return counts


# Why a cup that is not on its teat at the end is where it is, in the operator's words.
MISSED_CUP_REASONS = {
    "dropped": "released but not on its teat (it fell)",
    "held": "still on its vacuum pad (never released)",
    "on_stand": "never taken from the stand",
}


def cups_outcome(cups: list[dict[str, Any]], reattach: dict[str, Any] | None = None) -> dict[str, Any]:
    """How many cups ended on their teats, and for each that did not, its state and why (with the
    re-attach attempts made for it, if any): the job's `outcome`, never hidden behind a `done`."""
    tried: dict[int, int] = {}
    for attempt in (reattach or {}).get("attempts") or []:
        for cup in attempt.get("missed_cups") or []:
            tried[int(cup)] = tried.get(int(cup), 0) + 1
    missed = []
    for cup in cups:
        if cup["state"] == "attached":
            continue
        reason = MISSED_CUP_REASONS.get(cup["state"], cup["state"])
        if cup.get("verified") is False:
            reason += " (no cup sensor: inferred from where its pad let go)"
        if tried.get(int(cup["cup"])):
            reason += f" after {tried[int(cup['cup'])]} re-attach attempt(s)"
        missed.append({"cup": int(cup["cup"]), "state": cup["state"], "reason": reason})
    on = sum(1 for cup in cups if cup["state"] == "attached")
    summary = f"{on} of {len(cups)} cups on" + ("" if not missed else ": " + "; ".join(
        f"cup {m['cup']} {m['reason']}" for m in missed))
    return {"cups_on": on, "cups": len(cups), "complete": on == len(cups) and len(cups) > 0, "missed": missed,
            "summary": summary}


__all__ = ["WorldCups", "PadCupModel", "cup_source_for", "count_states", "cups_outcome", "CUP_STATES",
           "MISSED_CUP_REASONS"]
