"""A teat watch for simulation: the world's true tips plus measurement noise.

On the real system the watch is the tracker (core/tracking): each new camera estimate of the four
tips. In simulation this stands in for it — `world.true_tips_robot(now)` plus Gaussian noise of
`sigma_mm` per axis (default 0.5 mm, the order of a single stereo estimate at the §5.4 working
distance) — so a teat that really moves (world.set_teats, a cow's step or kick) trips the
executor's threshold, and sway of a few mm does not. It stands in for camera tracking: world truth
seen `latency_s` late, with the noise of one estimate (snap-to-tip on rendered frames would cost
more CPU per read than the 2 shared cores allow at 20 reads/s during a 200-cow benchmark).

Because it is world truth, the executor uses it only RELATIVELY (server/executor/following.py
`TeatTrack`): the motion of the tips since the click instant, added to the clicked tips. A real
tracker's estimates go through the same camera-to-robot calibration as the clicks, so it could not
correct the click's absolute error either; this watch must not do it in simulation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray


def sim_teat_watch(world: Any, clock: Any, *, sigma_mm: float = 0.5, latency_s: float = 0.08,
                   seed: int = 0) -> Callable[[], NDArray[np.float64]]:
    """`latency_s` (default 80 ms: exposure + transfer + snap-to-tip + triangulation of a 2-camera
    rig, the middle of 60–100 ms): each read shows the tips as they were that long ago. The watch
    carries it as `watch.latency_s` so the executor's arm following can predict past it."""
    rng = np.random.default_rng(seed)

    def watch() -> NDArray[np.float64]:
        return world.true_tips_robot(clock.now_s() - latency_s) + rng.normal(0.0, sigma_mm, size=(4, 3))

    watch.latency_s = float(latency_s)  # type: ignore[attr-defined]
    watch.relative_only = True  # type: ignore[attr-defined]  # its absolute value is the truth: motion only
    return watch


__all__ = ["sim_teat_watch"]
