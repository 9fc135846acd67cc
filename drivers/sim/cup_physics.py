"""What happens to each milking cup: on the stand, held by its vacuum pad, on a teat, or dropped.

Thesis §1.5.5 / ARCHITECTURE.md: a cup whose opening comes within 5 mm (horizontally) of the teat
tip is pulled on by the milking vacuum. The rule here, applied at every sample of the effector's
path (the world samples the path finely, see drivers/sim/world.py):

- a cup enters a teat when its opening rises through the tip's height with the opening's centre
  within `capture_radius_mm` (horizontal) of the tip — the crossing point is interpolated between
  samples, so the result does not depend on the sample spacing; crossing further out means the
  rim meets the side of the teat and the cup is not pulled on;
- an entered cup that reaches `insertion_depth_mm` above the tip, still within the capture radius,
  is engaged: pulled on, still on its pad;
- when the pad releases it (vacuum_pad_n off): engaged → ATTACHED (it now follows the teat, the
  tip `insertion_depth_mm` inside the opening); not engaged → DROPPED (it falls to the floor);
- a pad switched on within `pick_tolerance_mm` of a cup standing on the stand picks it up (HELD).
  Cups are matched to pads by index (pad n holds cup n).

Instrumentation (read-only, changes no rule): for each held cup c and its own teat c, `capture[c]`
records the last rise through the tip height — the horizontal miss vector at the crossing
(`miss_mm`, opening minus tip) and the largest horizontal distance to the tip seen from that
crossing until the cup engaged or left the teat (`max_after_mm`) — so a benchmark can tell a cup
aimed wrong at the crossing from one dragged off during the insertion.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.validation import as_points
from drivers.sim.teat_rig import TeatGeometry


class CupState(str, enum.Enum):
    ON_STAND = "on_stand"
    HELD = "held"
    ATTACHED = "attached"
    DROPPED = "dropped"


@dataclass(frozen=True)
class CupReport:
    """One cup at an instant: state, opening centre (robot frame, mm), the teat it is on (0..3) or None,
    and whether it is pulled on while still held (engaged)."""

    index: int
    state: CupState
    opening_mm: tuple[float, float, float]
    teat: int | None
    engaged: bool


class CupPhysics:
    """The four cups. Call `step(openings_mm, pads_on, teats)` at each sample of the path, in order."""

    def __init__(self, stand_openings_mm: ArrayLike, *, capture_radius_mm: float = 5.0,
                 insertion_depth_mm: float = 20.0, pick_tolerance_mm: float = 5.0,
                 floor_z_mm: float = 0.0, cup_length_mm: float = 150.0) -> None:
        self.stand_openings_mm = as_points("stand_openings_mm", stand_openings_mm, count=4)
        if not capture_radius_mm > 0 or not insertion_depth_mm > 0 or not pick_tolerance_mm > 0:
            raise ValueError("capture_radius_mm, insertion_depth_mm and pick_tolerance_mm must be > 0")
        self.capture_radius_mm = float(capture_radius_mm)
        self.insertion_depth_mm = float(insertion_depth_mm)
        self.pick_tolerance_mm = float(pick_tolerance_mm)
        self.floor_z_mm = float(floor_z_mm)
        self.cup_length_mm = float(cup_length_mm)
        self.reset()

    def reset(self) -> None:
        """Every cup back on the stand."""
        self.states = [CupState.ON_STAND] * 4
        self.openings = self.stand_openings_mm.copy()
        self.teat: list[int | None] = [None] * 4
        self.engaged = [False] * 4
        # entered[c][j]: cup c's opening rose past teat j's tip inside the capture radius
        self._entered = np.zeros((4, 4), dtype=bool)
        self._last: NDArray[np.float64] | None = None  # last sample's pad openings (4, 3)
        self._last_tips: NDArray[np.float64] | None = None
        self._last_pads = np.zeros(4, dtype=bool)
        self.capture: list[dict[str, float] | None] = [None] * 4  # see the module docstring

    def step(self, openings_mm: ArrayLike, pads_on: ArrayLike, teats: TeatGeometry) -> None:
        """Advance to the next path sample: where each pad's cup opening would be, and the pads' vacuum."""
        pads = np.asarray(pads_on, dtype=bool).reshape(4)
        now = as_points("openings_mm", openings_mm, count=4)
        tips = teats.tips_mm
        prev = now if self._last is None else self._last
        prev_tips = tips if self._last_tips is None else self._last_tips
        for c in range(4):
            state = self.states[c]
            if state is CupState.ON_STAND:
                if pads[c] and np.linalg.norm(now[c] - self.stand_openings_mm[c]) <= self.pick_tolerance_mm:
                    self.states[c] = CupState.HELD
                    self.openings[c] = now[c]
                    self._entered[c] = False
            elif state is CupState.HELD:
                self.openings[c] = now[c]
                self._track_teats(c, prev[c], now[c], prev_tips, tips)
                if not pads[c]:
                    self._release(c, teats)
            elif state is CupState.ATTACHED:
                j = self.teat[c]
                assert j is not None
                self.openings[c] = tips[j] + teats.axes[j] * self.insertion_depth_mm
        self._last, self._last_tips, self._last_pads = now.copy(), tips.copy(), pads.copy()

    def _track_teats(self, c: int, before: NDArray, after: NDArray, tips_before: NDArray, tips_after: NDArray) -> None:
        r = self.capture_radius_mm
        for j in range(4):
            h0 = before[2] - tips_before[j, 2]  # opening height above the tip
            h1 = after[2] - tips_after[j, 2]
            d1 = float(np.linalg.norm(after[:2] - tips_after[j, :2]))
            if h1 < 0.0:
                self._entered[c, j] = False  # below the tip: nothing inside the cup
                if self.engaged[c] and self.teat[c] == j:
                    self.engaged[c], self.teat[c] = False, None  # pulled back off
                continue
            if h0 < 0.0 <= h1:  # rose through the tip's height during this sample
                u = -h0 / (h1 - h0) if h1 != h0 else 1.0
                crossing = (before[:2] + u * (after[:2] - before[:2])) - (tips_before[j, :2]
                                                                          + u * (tips_after[j, :2] - tips_before[j, :2]))
                self._entered[c, j] = float(np.linalg.norm(crossing)) <= r
                if j == c:
                    self.capture[c] = {"miss_x_mm": float(crossing[0]), "miss_y_mm": float(crossing[1]),
                                       "miss_mm": float(np.linalg.norm(crossing)),
                                       "max_after_mm": float(np.linalg.norm(crossing)), "open": True}
            if j == c and h1 >= 0.0 and self.capture[c] is not None and self.capture[c]["open"]:
                record = self.capture[c]
                record["max_after_mm"] = max(record["max_after_mm"], d1)
                if h1 >= self.insertion_depth_mm or self.engaged[c]:
                    record["open"] = False
            if self._entered[c, j] and d1 > r:
                self._entered[c, j] = False  # dragged sideways off the teat
            if self._entered[c, j] and h1 >= self.insertion_depth_mm and not self.engaged[c]:
                self.engaged[c], self.teat[c] = True, j

    def _release(self, c: int, teats: TeatGeometry) -> None:
        if self.engaged[c] and self.teat[c] is not None:
            j = self.teat[c]
            self.states[c] = CupState.ATTACHED
            self.openings[c] = teats.tips_mm[j] + teats.axes[j] * self.insertion_depth_mm
        else:
            self.states[c] = CupState.DROPPED
            self.teat[c] = None
            self.openings[c] = np.array([self.openings[c][0], self.openings[c][1],
                                         self.floor_z_mm + self.cup_length_mm])
        self.engaged[c] = False
        self._entered[c] = False

    def reports(self) -> list[CupReport]:
        return [CupReport(c, self.states[c], tuple(float(v) for v in self.openings[c]), self.teat[c], self.engaged[c])
                for c in range(4)]
