"""Constant-velocity Kalman filter of the four teat tips (thesis §4.4, eq. 4.13–4.17), on filterpy.

Why one 24-state filter rather than four 6-state ones:
- The thesis's measured process covariances (Table 5.7 (ii) and (iii), §6.5.3) are full 24×24
  matrices with cross-teat terms; only a joint filter can use them as measured. The udder is
  one body, so the teats' motion *is* correlated, and a joint process covariance lets the
  measurement of one teat correct the others.
- When every noise matrix is block-diagonal per teat (formulation (i) with per-point stereo
  covariances), the joint filter's covariance stays block-diagonal and it is *exactly* four
  independent 6-state filters (a test checks this), so nothing is lost.
- Cost is irrelevant: a 24×24 update is microseconds against a 100 ms camera frame.
- A teat unseen in a frame is handled by updating with the rows of the visible teats only.

Measurement noise comes per update from the stereo covariance of each triangulated point
(a (4, 3, 3) array; the thesis used one fixed matrix) or from data
(`noise_models.measurement_cov_from_errors`).

Initialisation (§4.4.2, §6.5.3): the first measurement is reported as is; at the second the
state is [z₂, (z₂ − z₁)/dt]. By default the initial covariance is the exact covariance of that
two-point estimate, [[R₂, R₂/dt], [R₂/dt, (R₁+R₂)/dt²]] — honest about how poor a velocity
from two noisy points 1 mm apart is. The thesis instead scaled an identity (P₀ = 0.001·I,
§6.5.3), which claims a velocity known to 0.03 mm/step when it is really known to ~1 mm/step;
that over-confidence is the long settling and early overshoot of its Fig. 5.12a.
`initial_cov_scale` reproduces the thesis's choice.

filterpy 2.0 pitfall: `KalmanFilter.update(z, H=H)` with a 1-D z broadcasts `z − H x` to
(m, m) and silently corrupts the state shape; every z here is a column (m, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

from core.tracking.consistency import NisMonitor, NisStatus, nis
from core.tracking.constant_velocity import (
    MEASUREMENT_DIM,
    STATE_DIM,
    TEAT_COUNT,
    measurement_matrix,
    positions_of,
    state_from,
    transition_matrix,
    velocities_of,
)
from core.tracking.noise_models import AccelerationProcessNoise, FixedProcessNoise, block_diagonal_measurement_cov
from core.validation import as_array, as_finite_scalar

__all__ = ["TeatEstimate", "TeatTracker", "as_measurement_cov"]

ProcessNoise = AccelerationProcessNoise | FixedProcessNoise


@dataclass(frozen=True)
class TeatEstimate:
    """One filtered (or smoothed) estimate of the four tips.

    positions_mm (4, 3); velocities_mm_s (4, 3) (zeros before the second measurement);
    position_cov_mm2 (4, 3, 3) per-teat position covariance; nis the normalised innovation
    squared of this update (None when there was no prediction to compare with);
    initialised: False for the first measurement (no velocity yet).
    """

    time_s: float
    positions_mm: NDArray[np.float64]
    velocities_mm_s: NDArray[np.float64]
    position_cov_mm2: NDArray[np.float64]
    nis: float | None = None
    initialised: bool = True


def as_measurement_cov(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """A (12, 12) measurement covariance from (3, 3) (every teat), (4, 3, 3) (per teat) or (12, 12)."""
    array = np.asarray(value, dtype=np.float64)
    if array.shape == (MEASUREMENT_DIM, MEASUREMENT_DIM):
        array = as_array(name, array, (MEASUREMENT_DIM, MEASUREMENT_DIM))
        if not np.allclose(array, array.T) or np.min(np.linalg.eigvalsh(array)) <= 0:
            raise ValueError(f"{name}: a (12, 12) measurement covariance must be symmetric positive definite")
        return array
    if array.shape not in ((3, 3), (TEAT_COUNT, 3, 3)):
        raise ValueError(f"{name}: expected shape (3, 3), (4, 3, 3) or (12, 12), got {array.shape}")
    try:
        return block_diagonal_measurement_cov(array)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None


@dataclass
class _Step:
    time_s: float
    x: NDArray[np.float64]
    P: NDArray[np.float64]
    F: NDArray[np.float64]
    Q: NDArray[np.float64]


@dataclass
class TeatTracker:
    """Joint constant-velocity filter of the four teat tips.

    process_noise: a Table 5.7 formulation (`AccelerationProcessNoise` for (i),
    `FixedProcessNoise` for (ii)/(iii)). measurement_cov_mm2: default measurement covariance,
    (3, 3), (4, 3, 3) or (12, 12); each `update` may pass its own. initial_cov_scale: None for
    the exact two-point covariance, or a number s for the thesis's P₀ = s·I.
    """

    process_noise: ProcessNoise
    measurement_cov_mm2: ArrayLike | None = None
    initial_cov_scale: float | None = None
    nis_window: int = 20
    nis_confidence: float = 0.95
    # Keep only the latest this many steps (None: all, for smoothing a recorded run). A live tracker
    # updating at camera rate for hours sets it: each step holds three 24×24 matrices.
    max_steps: int | None = None
    _trimmed: bool = field(init=False, default=False, repr=False)
    _kf: KalmanFilter = field(init=False, repr=False)
    _first: tuple[float, NDArray[np.float64], NDArray[np.float64]] | None = field(init=False, default=None, repr=False)
    _time_s: float | None = field(init=False, default=None, repr=False)
    _steps: list[_Step] = field(init=False, default_factory=list, repr=False)
    _first_estimate: TeatEstimate | None = field(init=False, default=None, repr=False)
    _monitor: NisMonitor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.process_noise, (AccelerationProcessNoise, FixedProcessNoise)):
            raise ValueError("process_noise: expected an AccelerationProcessNoise or FixedProcessNoise")
        if self.measurement_cov_mm2 is not None:
            self.measurement_cov_mm2 = as_measurement_cov("measurement_cov_mm2", self.measurement_cov_mm2)
        if self.initial_cov_scale is not None:
            self.initial_cov_scale = as_finite_scalar("initial_cov_scale", self.initial_cov_scale, positive=True)
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise ValueError(f"max_steps: expected None or an integer >= 1, got {self.max_steps!r}")
        self._monitor = NisMonitor(window=self.nis_window, confidence=self.nis_confidence)
        self._kf = KalmanFilter(dim_x=STATE_DIM, dim_z=MEASUREMENT_DIM)
        self._kf.H = measurement_matrix()

    # -- public API ---------------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        """True once two measurements have set position and velocity."""
        return self._time_s is not None

    @property
    def nis_status(self) -> NisStatus:
        return self._monitor.status()

    def update(
        self,
        tips_mm: ArrayLike,
        time_s: float,
        *,
        measurement_cov_mm2: ArrayLike | None = None,
        visible: ArrayLike | None = None,
    ) -> TeatEstimate:
        """Fold in one measurement of the four tips taken at time_s; return the filtered estimate.

        tips_mm: (4, 3) robot frame; rows of unseen teats (visible[i] False) are ignored and may
        hold anything finite. measurement_cov_mm2: this frame's covariance (see class doc).
        The first two measurements must show all four teats (they initialise the state).
        """
        tips = as_array("tips_mm", tips_mm, (TEAT_COUNT, 3))
        t = as_finite_scalar("time_s", time_s)
        seen = self._visible(visible)
        R = self._measurement_cov(measurement_cov_mm2)
        if self._first is None:
            if not seen.all():
                raise ValueError("visible: the first two measurements must show all four teats (they set the state)")
            self._first = (t, tips.reshape(-1).copy(), R)
            self._first_estimate = TeatEstimate(
                t, tips.copy(), np.zeros((TEAT_COUNT, 3)), _position_blocks(R), None, initialised=False
            )
            return self._first_estimate
        if self._time_s is None:
            return self._initialise(tips, t, R, seen)
        dt = t - self._time_s
        if dt <= 0:
            raise ValueError(f"time_s: must increase; got {t} after {self._time_s}")
        F = transition_matrix(dt)
        Q = self.process_noise.cov(dt)
        self._kf.predict(F=F, Q=Q)
        rows = np.repeat(seen, 3)
        H = self._kf.H[rows]
        z = tips.reshape(-1)[rows].reshape(-1, 1)  # column vector: see the filterpy pitfall above
        self._kf.update(z, R=R[np.ix_(rows, rows)], H=H)
        value = nis(self._kf.y, self._kf.S)
        self._monitor.add(value, int(rows.sum()))
        self._time_s = t
        self._steps.append(_Step(t, self._kf.x.copy(), self._kf.P.copy(), F, Q))
        if self.max_steps is not None and len(self._steps) > self.max_steps:
            del self._steps[: len(self._steps) - self.max_steps]
            self._trimmed = True
        return self._estimate(t, self._kf.x, self._kf.P, value)

    def estimate(self) -> TeatEstimate:
        """The latest filtered estimate (raises if there has been no measurement)."""
        if self._first is None:
            raise ValueError("tracker: no measurement yet")
        if not self._steps:
            return self._first_estimate  # type: ignore[return-value]
        last = self._steps[-1]
        return self._estimate(last.time_s, last.x, last.P, None)

    def predict_at(self, time_s: float) -> TeatEstimate:
        """Where the tips will be at time_s (≥ the last update), by the constant-velocity model."""
        t = as_finite_scalar("time_s", time_s)
        if self._time_s is None:
            raise ValueError("tracker: needs two measurements before it can predict")
        dt = t - self._time_s
        if dt < 0:
            raise ValueError(f"time_s: must not be before the last update ({self._time_s}), got {t}")
        x, P = self._steps[-1].x, self._steps[-1].P
        if dt > 0:
            F = transition_matrix(dt)
            x, P = F @ x, F @ P @ F.T + self.process_noise.cov(dt)
        return self._estimate(t, x, P, None)

    @property
    def state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(x (24,), P (24, 24)) of the latest update."""
        if not self._steps:
            raise ValueError("tracker: needs two measurements before it has a state")
        return self._steps[-1].x.reshape(-1).copy(), self._steps[-1].P.copy()

    @property
    def last_gain(self) -> NDArray[np.float64]:
        """The Kalman gain K (24, m) of the latest update (for the Tzafestas run-in)."""
        return np.array(self._kf.K)

    def smooth(self) -> list[TeatEstimate]:
        """Rauch–Tung–Striebel smoothed estimates of every measurement so far (for recorded runs).

        From the second measurement on this is filterpy's RTS smoother over the stored
        steps; the first measurement (before there was a velocity) is the smoothed second
        step propagated back one step by the model.
        """
        if not self._steps:
            raise ValueError("tracker: needs two measurements before it can smooth")
        if self._trimmed:
            raise ValueError(f"tracker: kept only the latest {self.max_steps} steps (max_steps); smoothing needs all")
        Xs = np.array([s.x for s in self._steps])
        Ps = np.array([s.P for s in self._steps])
        Fs = np.array([s.F for s in self._steps])
        Qs = np.array([s.Q for s in self._steps])
        xs, Ps_s, _, _ = self._kf.rts_smoother(Xs, Ps, Fs, Qs)
        out = []
        assert self._first is not None
        t0 = self._first[0]
        back = np.linalg.inv(transition_matrix(self._steps[0].time_s - t0))
        x0 = back @ xs[0]
        P0 = back @ Ps_s[0] @ back.T
        out.append(self._estimate(t0, x0, P0, None))
        out.extend(self._estimate(s.time_s, x, P, None) for s, x, P in zip(self._steps, xs, Ps_s))
        return out

    # -- internals -------------------------------------------------------------------------------

    def _initialise(self, tips, t, R2, seen) -> TeatEstimate:
        if not seen.all():
            raise ValueError("visible: the first two measurements must show all four teats (they set the state)")
        assert self._first is not None
        t1, z1, R1 = self._first
        dt = t - t1
        if dt <= 0:
            raise ValueError(f"time_s: must increase; got {t} after {t1}")
        z2 = tips.reshape(-1)
        x = state_from(z2, (z2 - z1) / dt)
        if self.initial_cov_scale is None:
            P = np.block([[R2, R2 / dt], [R2 / dt, (R1 + R2) / dt**2]])
        else:
            P = self.initial_cov_scale * np.eye(STATE_DIM)
        self._kf.x = x
        self._kf.P = P
        self._time_s = t
        F = transition_matrix(dt)
        self._steps.append(_Step(t, x.copy(), P.copy(), F, self.process_noise.cov(dt)))
        return self._estimate(t, x, P, None)

    def _visible(self, visible: ArrayLike | None) -> NDArray[np.bool_]:
        if visible is None:
            return np.ones(TEAT_COUNT, dtype=bool)
        seen = np.asarray(visible)
        if seen.shape != (TEAT_COUNT,) or seen.dtype != np.bool_:
            raise ValueError(f"visible: expected 4 booleans, got {seen!r}")
        if not seen.any():
            raise ValueError("visible: at least one teat must be visible (skip the update otherwise)")
        return seen

    def _measurement_cov(self, value: ArrayLike | None) -> NDArray[np.float64]:
        if value is not None:
            return as_measurement_cov("measurement_cov_mm2", value)
        if self.measurement_cov_mm2 is None:
            raise ValueError("measurement_cov_mm2: give one to the tracker or to this update")
        return np.asarray(self.measurement_cov_mm2)

    @staticmethod
    def _estimate(t, x, P, nis_value) -> TeatEstimate:
        return TeatEstimate(
            float(t), positions_of(x), velocities_of(x), _position_blocks(P[:MEASUREMENT_DIM, :MEASUREMENT_DIM]), nis_value
        )


def _position_blocks(P12: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([P12[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(TEAT_COUNT)])
