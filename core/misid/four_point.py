"""The thesis's four-point orthogonalisation (§4.6.3.1, eq. 4.30–4.34, Appendix A), faithfully.

Loop (100 times, as the thesis): the transform from the definitive points to the measured ones,
^C T_M = ^C p / ^M p (eq. 4.30–4.31; Matlab's right division of the 4×4 homogeneous point
matrices, points as columns — an exact affine map through the four pairs); its 3×3 part is
replaced by the nearest orthogonal matrix R = A S⁻¹ (eq. 4.33–4.34, `core.rigid_fit.nearest_rotation`),
the translation kept; the definitive points are mapped through it (eq. 4.32) and the worst
measured point is replaced by its mapped counterpart.

Failure mode (measured in `server/bench/bench_misid.py`; confirmed): det A = det[c₂−c₁, c₃−c₁,
c₄−c₁] / det[m₂−m₁, …], so A reverses orientation exactly when the misidentified point lies on
the other side of the plane of the three good ones — for a near-coplanar udder (heights within
a few mm) that is a coin toss. Appendix A's polar factor keeps every eigenvalue positive
(despite the appendix's claim of det R = +1), so it is then a reflection, and the loop settles
on the fixed point of a mirror map. With noise-free points this is the whole story: ~26% of
random udders fail and every failure ends in a reflection (the thesis's ~25%). With 1 mm
noise the near-coplanar affine map is so ill-conditioned that the loop also wanders without
converging, and most trials fail. The pattern's frame matters too: the translation is kept
from the affine fit, so a pattern whose origin is far from the teats diverges; the pattern is
used in its cluster frame (origin at the centroid). `FourPointResult.reflection` records it.

Audit against §4.6.3.1 as printed: (1) eq. 4.31 ^C T_M = Ĉp / ^M p on 4×4 homogeneous points —
the exact affine map through the four pairs; (2) eq. 4.33–4.34 R = A S⁻¹, S = P √Λ Pᵀ from the
eigen-decomposition of AᵀA, applied to the 3×3 part (on the whole 4×4 the unit-norm columns would
crush the translation); (3) eq. 4.32 maps the definitive points through the orthogonalised
transform; (4) only the detected point is replaced, the three good measured points stay fixed,
100 times. The update is therefore C_w ← C_w + (R − A)·M_w, whose fixed points satisfy
S·M_w = M_w: with exact good points the true position is one, but not the only one (a reflection
when det A < 0, which the formulas keep), and with noise the fixed point moves by about
noise × span / (M_w's height over the plane of the other three) — the amplification that makes
near-coplanar tips fail without a reflection (server/experiments/misid.py counts both).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.misid.distance_detection import detect_by_distances
from core.rigid_fit import nearest_rotation
from core.validation import as_points

__all__ = ["FourPointResult", "four_point_orthogonalisation"]


@dataclass(frozen=True)
class FourPointResult:
    """repaired_mm (4, 3): the measurement with the worst teat replaced; index: that teat (0-based);
    trajectory_mm (iterations, 3): the replaced point after each iteration; determinants
    (iterations,): det of the orthogonalised 3×3 part (−1 = reflection); reflection: the final
    one was a reflection; failed: reason when the loop could not run (singular matrix), else None."""

    repaired_mm: NDArray[np.float64]
    index: int
    trajectory_mm: NDArray[np.float64]
    determinants: NDArray[np.float64]
    reflection: bool
    failed: str | None = None


def _homogeneous(points: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.vstack([points.T, np.ones(len(points))])  # 4 × 4, points as columns


def four_point_orthogonalisation(
    pattern_mm: ArrayLike,
    measured_mm: ArrayLike,
    *,
    worst_index: int | None = None,
    iterations: int = 100,
    correct_reflection: bool = False,
) -> FourPointResult:
    """Thesis §4.6.3.1 on definitive points ^M p (4, 3) and measured points ^C p̂ (4, 3).

    worst_index: the teat to replace (0-based); by default the one eq. 4.29 picks.
    correct_reflection: False is the thesis; True flips the polar factor's weakest singular
    direction when it is a reflection (the Kabsch determinant correction) — the experiment
    that tests whether reflections are what make the loop fail.
    """
    M = as_points("pattern_mm", pattern_mm, count=4)
    C = as_points("measured_mm", measured_mm, count=4).copy()
    if worst_index is None:
        worst_index = detect_by_distances(M, C).worst_index
    if worst_index not in range(4):
        raise ValueError(f"worst_index: expected 0..3, got {worst_index!r}")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations!r}")
    M_h = _homogeneous(M)
    if np.linalg.cond(M_h) > 1e12:
        return FourPointResult(C, worst_index, np.empty((0, 3)), np.empty(0), False, "pattern_mm: the four points are coplanar")
    trajectory, determinants = [], []
    for _ in range(int(iterations)):
        T = _homogeneous(C) @ np.linalg.inv(M_h)  # eq. 4.31: Ĉ/M (Matlab mrdivide)
        try:
            polar = nearest_rotation(T[:3, :3])  # eq. 4.33–4.34
        except ValueError as error:
            return FourPointResult(C, worst_index, np.array(trajectory).reshape(-1, 3), np.array(determinants), False, str(error))
        T_O = T.copy()
        T_O[:3, :3] = polar.R
        if correct_reflection and polar.is_reflection:
            U, _, Vt = np.linalg.svd(T[:3, :3])
            T_O[:3, :3] = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
        mapped = (T_O @ M_h)[:3].T  # eq. 4.32
        C[worst_index] = mapped[worst_index]
        trajectory.append(C[worst_index].copy())
        determinants.append(polar.determinant)
    final_det = float(np.linalg.det(T_O[:3, :3]))
    return FourPointResult(C, worst_index, np.array(trajectory), np.array(determinants), final_det < 0)
