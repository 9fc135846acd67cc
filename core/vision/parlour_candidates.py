"""Teat-end candidates in one image of the parlour scene (issue 17; core/vision/teat_candidates.py
registers this finder as "parlour").

A parlour teat (drivers/sim/parlour_cow.py) is a tapered round cone hanging from the udder with a
rounded end and no hole; skin-toned, with dirt specks, against the udder, the belly, the legs or
the lab. Seen by the floor cameras it is a "U": the end sphere's outline, a circle of radius R
(14–60 px here), continued upward by the cone's two sides, each tangent to the circle and opened
outward by the taper. The lowest point of the end (the truth) is inside that outline, not on it:
so a candidate here is the END CIRCLE — its centre (`pixel`: the end sphere's centre as seen) and
radius (`size_px`) — and core/vision/teat_detect.py puts the tip in 3-D at the triangulated
centre minus the radius along the robot's −z.

Per image:

1. proposals at a quarter of the resolution: Canny edges vote, along their normal turned to point
   down the image, for the centre of a circle of each radius they could lie on the lower half of
   (a Hough transform for ends hanging down); the strongest peaks (`proposals` of them);
2. at full resolution, round each proposal: sharp radial edges along rays (the gradient of the
   σ = 1 px image at a local maximum along the ray, ≥ `min_grad_dn`, and at least `min_step`
   times the σ ≈ 2.4 px gradient there: a rendered outline is a step, the shading inside a teat a
   ramp); circles through random triples of them (a RANSAC), the best few;
3. each circle with the U's axis (±40°) and taper (0–10°) scored on the image: the fraction of
   samples along the arc and along the two sides within 1.5 px of a sharp edge whose gradient
   follows the outline's normal (`align`: an L-shaped corner of the lab's boxes or a straight rim
   has its gradient along the arc's normal only at a few samples); below `min_hypothesis_score`
   the proposal is dropped, else the best U is fitted by least squares to the edges along 72 rays
   (the arc, and each side as a line tangent to it, Gauss–Newton within a shrinking band);
4. the end's rim is dark (its skin turns away from the lamp by the cameras), so the strongest
   outline is often the rim's inner edge, 2–6 px inside the true one, and a background edge may
   lie just outside: the mean gradient across the arc, against the offset from the fitted
   outline, has a peak at each parallel outline; the U is fitted again at each (to the strongest
   edge along each ray near it), and again with one side out and not the other when the two
   halves of the arc say so (the rim is wide on the side turned from the lamp, none on the other:
   `side_outward`, else the end's centre is off sideways, and the stereo depth with it); the
   outermost is the candidate and the others its `alternatives` (the stereo matching takes the
   reading the other image agrees with);
5. the score: the best reading's, on the U's samples again (a jagged rendered outline's gradient
   turns with each pixel step: the rim's inner edge often scores better than the outline itself);
   an end with a dark hole in its middle is no teat's (`_has_hole`: the hose nozzle's bore, the
   calibration marker's dot); candidates at the same end merged, the better kept.

Things that pass as a teat's end here and are refused later on their stereo geometry
(teat_detect.py): the cups' flat bottoms (22 mm: too big for a teat end), the tail's switch
(35 mm), a corner of the lab's boxes; the labelling leaves out any that do not fit an udder.

The live tracker (core/vision/end_match.py) rounds an end from a seed where its prediction puts it
(`find_parlour_candidates_near`: steps 2–5), or from the U it had in the previous frame
(`find_parlour_ends_from`: steps 3–5, no search).

Pure computation on numpy images: no I/O, no state (the RANSAC's random numbers are seeded per
proposal from its place, so an image gives the same candidates every time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.vision.end_outline import N_RAYS, THETA, Gradients, parallels, ray_edges, side_offsets, snap, u_fit, u_scores
from core.vision.teat_candidates import TipCandidate, as_gray

__all__ = ["ParlourCandidateSettings", "find_parlour_candidates", "find_parlour_candidates_near",
           "find_parlour_ends_from"]


@dataclass(frozen=True)
class ParlourCandidateSettings:
    """Tuning of the parlour finder (tuned on the bench's scene set-up with herd cows 0–399 drawn in
    the parlour and scenario streams rng([7, k]), none of its held-out ones: server/bench/
    bench_detect.py). Sizes in full-resolution pixels unless named otherwise."""

    end_radius_mm: float = 8.0           # nominal end radius (size_mm): the stereo check allows 4–16 mm
    radius_px: tuple[float, float] = (13.0, 70.0)
    proposal_scale: int = 4
    proposals: int = 16
    proposal_min_score: float = 0.08
    proposal_radius_power: float = 0.7   # votes over (0.75 π R^p): p < 1 favours the larger ends
    proposal_separation: float = 0.7     # peaks nearer than this many radii to a stronger one are dropped
    proposal_canny: tuple[float, float] = (20.0, 40.0)
    min_grad_dn: float = 2.5             # DN per pixel on the σ = 1 px image
    min_step: float = 1.3                # fine over coarse gradient at an outline
    align: float = 0.95                  # |∇I·n| / |∇I| of an edge that follows the outline
    circle_ray_step_px: float = 0.5
    circle_ray_stride: int = 2           # every k-th ray below the proposal for the circles
    ransac_triples: int = 150
    circles_kept: int = 3
    fit_ray_stride: int = 1              # every k-th of the 72 rays for the U's fit
    fit_edges_per_ray: int = 4
    axis_deg: tuple[float, ...] = (-40.0, -20.0, 0.0, 20.0, 40.0)     # the grid the U is first scored on
    taper_deg: tuple[float, ...] = (0.0, 10.0)
    side_reach: float = 1.4              # side samples up to this many radii above the tangent points
    outward_reach_px: float = 8.0
    outward_fraction: float = 0.35
    side_outward: bool = True            # ... and one side out on its own (end_outline.side_offsets)
    alternatives: int = 3                # other readings of an end's outline kept for the stereo matching
    min_hypothesis_score: float = 0.4    # the best U on the grid below this: no end here, not fitted
    min_score: float = 0.4
    hole_contrast: float = 0.5           # a teat's end has no hole (_has_hole)
    hole_area: float = 0.006
    skip_inside: float = 0.6             # proposals this many radii from an end found are not refined
    seed: int = 17


_LOWER = np.flatnonzero(np.abs(THETA) <= np.radians(120.0))   # rays below and beside a proposal


# --- 1. proposals ---------------------------------------------------------------------------


def _proposals(gray: NDArray[np.uint8], s: ParlourCandidateSettings) -> list[tuple[float, float, float, float]]:
    """(u, v, R, votes) full-resolution: centres of circles whose lower half the edges outline."""
    k = s.proposal_scale
    height, width = gray.shape
    small = cv2.resize(gray, (width // k, height // k), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (5, 5), 1.0)
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3)
    ys, xs = np.nonzero(cv2.Canny(small, *s.proposal_canny, L2gradient=True))
    if len(xs) == 0:
        return []
    nx, ny = gx[ys, xs], gy[ys, xs]
    norm = np.hypot(nx, ny) + 1e-6
    sign = np.where(ny < 0, -1.0, 1.0) / norm          # the normal turned to point down the image
    nx, ny = nx * sign, ny * sign
    weight = np.clip(ny + 0.2, 0.0, 1.0)                # only downward-facing edges outline a hanging end
    H, W = small.shape
    # radii a pixel apart, then 15 % apart (the proposal's radius only seeds the search round it)
    r0, r1 = max(3.0, s.radius_px[0] / k - 1.0), s.radius_px[1] / k * 1.1
    radii = np.concatenate([np.arange(r0, min(8.0, r1) + 0.01), np.geomspace(9.0, r1, max(2, int(np.log(r1 / 9.0) / np.log(1.15)) + 1))])
    votes = np.empty((len(radii), H, W), np.float32)
    for i, radius in enumerate(radii):
        cu = np.rint(xs - radius * nx).astype(np.int64)
        cv = np.rint(ys - radius * ny).astype(np.int64)
        inside = (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
        layer = np.bincount(cv[inside] * W + cu[inside], weights=weight[inside], minlength=H * W)
        votes[i] = cv2.GaussianBlur(layer.reshape(H, W).astype(np.float32), (5, 5), 0.8)
        votes[i] *= np.float32(1.0 / (0.75 * np.pi * radius ** s.proposal_radius_power))
    best = votes.max(axis=0)
    peaks = np.argwhere((best >= cv2.dilate(best, np.ones((5, 5), np.uint8))) & (best >= s.proposal_min_score))
    values = best[peaks[:, 0], peaks[:, 1]]
    out: list[tuple[float, float, float, float]] = []
    for j in np.argsort(-values, kind="stable"):
        y, x = peaks[j]
        radius = float(radii[int(np.argmax(votes[:, y, x]))])
        if any(math.hypot(x - ox, y - oy) < s.proposal_separation * max(radius, orad) for ox, oy, orad, _ in out):
            continue
        out.append((float(x), float(y), radius, float(values[j])))
        if len(out) >= s.proposals:
            break
    return [((x + 0.5) * k - 0.5, (y + 0.5) * k - 0.5, r * k, v) for x, y, r, v in out]


# --- 2. circles through the edges below a proposal ---------------------------------------------


def _circles_through(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres (H, 2) and radii (H,) of the circles through point triples (H, 3, 2)."""
    x1, y1, x2, y2, x3, y3 = p[:, 0, 0], p[:, 0, 1], p[:, 1, 0], p[:, 1, 1], p[:, 2, 0], p[:, 2, 1]
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / d
        v = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / d
    return np.stack([u, v], axis=1), np.hypot(x1 - u, y1 - v)


def _circle_fit(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Algebraic (Kåsa) circle through points (n, 2)."""
    A = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    try:
        sol = np.linalg.solve(A.T @ A, A.T @ -(p[:, 0] ** 2 + p[:, 1] ** 2))
    except np.linalg.LinAlgError:
        return np.zeros(2), 0.0
    centre = -0.5 * sol[:2]
    return centre, math.sqrt(max(float(centre @ centre - sol[2]), 1e-6))


def _circles(g: Gradients, start: NDArray[np.float64], radius0: float, s: ParlourCandidateSettings,
             rng: np.random.Generator) -> list[tuple[NDArray[np.float64], float]]:
    """The best few distinct circles on the edges below and beside a proposal (RANSAC)."""
    r_min, r_max = s.radius_px
    reach = min(r_max * 1.15, max(2.5 * radius0, radius0 + 30.0))
    points, ray = ray_edges(g, start, np.arange(max(3.0, 0.4 * radius0), reach, s.circle_ray_step_px),
                             _LOWER[::s.circle_ray_stride], s)
    n = len(points)
    if n < 10:
        return []
    idx = rng.integers(0, n, (s.ransac_triples, 3))
    distinct = (ray[idx[:, 0]] != ray[idx[:, 1]]) & (ray[idx[:, 1]] != ray[idx[:, 2]]) & (ray[idx[:, 0]] != ray[idx[:, 2]])
    centres, radii = _circles_through(points[idx[distinct]])
    ok = (np.isfinite(radii) & (radii >= r_min) & (radii <= r_max)
          & (np.hypot(*(centres - start).T) <= 0.9 * np.maximum(radii, radius0)))
    centres, radii = centres[ok], radii[ok]
    if len(radii) == 0:
        return []
    d = points[None, :, :] - centres[:, None, :]
    dist = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    # inliers on each circle's lower part (within 110° of image-down as seen from its centre)
    inlier = (np.abs(dist - radii[:, None]) < np.maximum(1.2, 0.035 * radii)[:, None]) & (d[..., 1] > -0.342 * dist)
    support = inlier.sum(axis=1)
    out: list[tuple[NDArray[np.float64], float]] = []
    for h in np.argsort(-support, kind="stable")[:20]:
        if support[h] < 6 or len(out) >= s.circles_kept:
            break
        if any(np.hypot(*(centres[h] - c)) < 0.12 * radii[h] + 1.5 and abs(radii[h] - r) < 0.08 * radii[h] + 1.5
               for c, r in out):
            continue
        centre, radius = _circle_fit(points[inlier[h]])
        if 0.8 * r_min <= radius <= 1.2 * r_max:
            out.append((centre, radius))
    return out


def _best_u(g: Gradients, circles: list[tuple[NDArray[np.float64], float]], s: ParlourCandidateSettings
            ) -> tuple[NDArray[np.float64], float]:
    """(u, v, R, axis, taper_l, taper_r) of the best-scoring U over the circles × axes × tapers, its score."""
    axes, tapers = np.radians(s.axis_deg), np.radians(s.taper_deg)
    n_a, n_t = len(axes), len(tapers)
    c = np.repeat(np.array([c for c, _ in circles]), n_a * n_t, axis=0)
    R = np.repeat(np.array([r for _, r in circles]), n_a * n_t)
    axis = np.tile(np.repeat(axes, n_t), len(circles))
    taper = np.tile(tapers, len(circles) * n_a)
    score, _, _ = u_scores(g, c, R, axis, taper, taper, s)
    h = int(np.argmax(score))
    return np.array([c[h, 0], c[h, 1], R[h], axis[h], taper[h], taper[h]]), float(score[h])


def _refine(g: Gradients, u0: float, v0: float, radius0: float, s: ParlourCandidateSettings
            ) -> dict[str, float] | None:
    """The U at a proposal, or None."""
    start = np.array([u0, v0])
    rng = np.random.default_rng([s.seed, int(round(u0)), int(round(v0))])
    circles = _circles(g, start, radius0, s, rng)
    if not circles:
        return None
    th, first_score = _best_u(g, circles, s)
    if first_score < s.min_hypothesis_score:
        return None
    return _round_end(g, th, s)


def _round_end(g: Gradients, th: NDArray[np.float64], s: ParlourCandidateSettings) -> dict[str, float] | None:
    """The end whose U was first guessed as th (steps 3–5: the U fitted, its parallel readings, its
    score), or None."""
    centre, R = th[:2], th[2]
    points, _ = ray_edges(g, centre, np.arange(0.5 * R, 2.4 * R, 0.5), np.arange(0, N_RAYS, s.fit_ray_stride), s,
                          per_ray=s.fit_edges_per_ray)
    fit = u_fit(points, th, s)
    if fit is None:
        return None
    # The end's rim is dark: its inner edge may be the strongest outline, the true one a few pixels
    # out (or a background edge outside may have been taken for it). The outermost parallel outline
    # is the reading; the others are kept as alternatives for the stereo matching to choose from.
    if not s.radius_px[0] <= fit[0][2] <= s.radius_px[1]:
        return None
    readings = [fit]
    for offset in sorted(parallels(g, fit[0], s), reverse=True):
        moved = fit[0].copy()
        moved[2] += offset
        again = u_fit(snap(g, moved, s), moved, s, bands=(3.0, 2.0, 1.5, 1.2))
        # the same U one edge in or out: kept when the fit stays there
        if (again is not None and s.radius_px[0] <= again[0][2] <= s.radius_px[1]
                and abs(again[0][2] - moved[2]) < 2.5 and np.hypot(*(again[0][:2] - moved[:2])) < 0.25 * moved[2]
                and all(abs(again[0][2] - r[0][2]) > 1.0 for r in readings)):
            readings.append(again)
    if s.side_outward:
        left, right = side_offsets(g, fit[0], s)
        if abs(left - right) >= 1.5:   # one side one edge further out than the other
            down = np.array([math.sin(fit[0][3]), math.cos(fit[0][3])])
            moved = fit[0].copy()
            moved[:2] += 0.5 * (right - left) * np.array([down[1], -down[0]])
            moved[2] += 0.5 * (left + right)
            again = u_fit(snap(g, moved, s), moved, s, bands=(3.0, 2.0, 1.5, 1.2))
            if (again is not None and s.radius_px[0] <= again[0][2] <= s.radius_px[1]
                    and abs(again[0][2] - moved[2]) < 2.5 and np.hypot(*(again[0][:2] - moved[:2])) < 0.25 * moved[2]
                    and all(abs(again[0][2] - r[0][2]) > 1.0 or np.hypot(*(again[0][:2] - r[0][:2])) > 1.0
                            for r in readings)):
                readings.append(again)
    main = max(readings, key=lambda r: r[0][2])
    readings = [main] + [r for r in readings if r is not main]
    # the score: the best reading's (a jagged outline's gradient turns with each pixel step, the
    # shading inside it does not: the rim's inner edge often scores better than the outline)
    U = np.array([r[0] for r in readings])
    scores, arcs, sides = u_scores(g, U[:, :2], U[:, 2], U[:, 3], U[:, 4], U[:, 5], s)
    best = int(np.argmax(scores))
    th, inlier, part = main
    return {"u": float(th[0]), "v": float(th[1]), "R": float(th[2]), "axis": float(th[3]), "taper_l": float(th[4]),
            "taper_r": float(th[5]), "score": float(scores[best]), "arc": float(arcs[best]),
            "side_l": float(sides[best, 1]), "side_r": float(sides[best, 0]),
            "arc_points": int(np.sum(inlier & (part == 0))), "side_points": int(np.sum(inlier & (part > 0))),
            "alternatives": [(float(r[0][0]), float(r[0][1]), float(r[0][2])) for r in readings[1:s.alternatives + 1]]}


def _has_hole(gray: NDArray[np.uint8], u: float, v: float, R: float, s: ParlourCandidateSettings) -> bool:
    """A dark hole in the end (a hose nozzle's bore, a dummy teat's): a blob in the end's middle,
    darker than the closing of the image over a window wider than it by `hole_contrast` of the end's
    level, compact, well inside the outline and at least `hole_area` of the end's area (dirt specks
    are a few pixels and fainter)."""
    height, width = gray.shape
    # the end's middle, reaching further down: a flat end's outline is an ellipse whose lower arc's
    # circle is centred above the face (and its bore)
    x0, x1 = max(0, int(u - 0.8 * R)), min(width, int(u + 0.8 * R) + 1)
    y0, y1 = max(0, int(v - 0.5 * R)), min(height, int(v + 0.9 * R) + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return False
    patch = cv2.GaussianBlur(gray[y0:y1, x0:x1], (5, 5), 1.2)
    size = max(9, int(0.6 * R) | 1)
    hat = cv2.morphologyEx(patch, cv2.MORPH_BLACKHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    level = float(np.median(patch))
    dark = (hat.astype(np.float32) >= s.hole_contrast * max(level, 20.0)).astype(np.uint8)
    count, _, stats, centroids = cv2.connectedComponentsWithStats(dark, connectivity=8)
    h, w = dark.shape
    for (x, y, bw, bh, area), (cx, cy) in zip(stats[1:], centroids[1:]):
        # a hole: a compact blob clear of the window's edges, well inside the outline (the dark rim
        # just inside it is an arc)
        if (area >= s.hole_area * np.pi * R * R and x > 0 and y > 0 and x + bw < w and y + bh < h
                and max(bw, bh) <= 3 * min(bw, bh) and area >= 0.45 * bw * bh
                and math.hypot(cx + x0 - u, cy + y0 - v) < 0.6 * R):
            return True
    return False


def find_parlour_candidates(image: ArrayLike, settings: ParlourCandidateSettings | None = None
                            ) -> list[TipCandidate]:
    """The teat-end candidates of a parlour image (module docstring), best score first. `pixel`:
    the end circle's centre, `size_px`: its radius, `size_mm`: the nominal end radius."""
    s = settings or ParlourCandidateSettings()
    gray = as_gray(image)
    return _candidates(gray, Gradients(gray), [p[:3] for p in _proposals(gray, s)], s)


def find_parlour_candidates_near(image: ArrayLike, seeds: list[tuple[float, float, float]],
                                 settings: ParlourCandidateSettings | None = None) -> list[TipCandidate]:
    """The teat-end candidates of a parlour image found from given seeds (u, v, R px) instead of
    the image's own proposals: where the other image of a stereo pair says an end should be
    (core/vision/teat_detect.py looks there for an end one image found and the other did not)."""
    s = settings or ParlourCandidateSettings()
    gray = as_gray(image)
    return _candidates(gray, Gradients(gray), seeds, s)


def find_parlour_ends_from(image: ArrayLike, outlines: list[ArrayLike],
                           settings: ParlourCandidateSettings | None = None) -> list[TipCandidate]:
    """The teat-end candidates of a parlour image rounded from given first guesses of their U
    (u, v, R, axis, taper_l, taper_r; end_outline.py), each checked on the image (its U's score at
    least `min_hypothesis_score`) and then fitted, read and scored as the finder does its own (steps
    3–5) without the search for it (steps 1–2): for a tracker that knows each end's outline from the
    previous frame, so the same image gives the same outline whatever the prediction."""
    s = settings or ParlourCandidateSettings()
    gray = as_gray(image)
    g = Gradients(gray)
    guesses = []
    for outline in outlines:
        th = np.asarray(outline, dtype=np.float64).reshape(6)
        score, _, _ = u_scores(g, th[None, :2], th[2:3], th[3:4], th[4:5], th[5:6], s)
        guesses.append(th if float(score[0]) >= s.min_hypothesis_score else None)
    return _candidates(gray, g, [(float(th[0]), float(th[1]), float(th[2])) for th in guesses if th is not None], s,
                       first_guesses=[th for th in guesses if th is not None])


def _candidates(gray: NDArray[np.uint8], g: Gradients, seeds: list[tuple[float, float, float]],
                s: ParlourCandidateSettings, first_guesses: list[NDArray[np.float64]] | None = None
                ) -> list[TipCandidate]:
    """Each seed (u, v, R) rounded into an end (steps 2–5; from its U's first guess instead of the
    search when `first_guesses` are given, one per seed), the ends kept as candidates."""
    found: list[dict[str, float]] = []
    for k, (u0, v0, radius0) in enumerate(seeds):
        # a proposal inside an end already found is that end again (its highlight, its rim)
        if any(math.hypot(u0 - e["u"], v0 - e["v"]) < s.skip_inside * e["R"] for e in found):
            continue
        end = _refine(g, u0, v0, radius0, s) if first_guesses is None else _round_end(g, first_guesses[k], s)
        if end is not None and end["score"] >= s.min_score and not _has_hole(gray, end["u"], end["v"], end["R"], s):
            found.append(end)
    found.sort(key=lambda e: -e["score"])
    kept: list[dict[str, float]] = []
    for end in found:   # one candidate per end: several proposals may round the same one
        if all(math.hypot(end["u"] - k["u"], end["v"] - k["v"]) > 0.6 * max(end["R"], k["R"]) for k in kept):
            kept.append(end)
    return [TipCandidate(np.array([e["u"], e["v"]]), float(min(1.0, e["score"])), e["R"], s.end_radius_mm,
                         {k: round(v, 4) for k, v in e.items() if k not in ("u", "v", "alternatives")},
                         alternatives=tuple(e["alternatives"])) for e in kept]
