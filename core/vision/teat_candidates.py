"""Teat-tip candidates in one image, found with no prediction (issue 17; thesis §5.2, §7.2).

The first stage of `core/vision/teat_detect.py`: each scene kind has its own candidate finder,
chosen by name from `CANDIDATE_FINDERS` (`find_candidates(image, scene=...)`), and every finder
returns the same `TipCandidate`s, so the stereo matching and labelling after it do not care how a
tip was found (but for where the tip is from what was found: teat_detect.py's parlour tip model). A finder only says where a tip may be in one image, how sure it is, and how big
the feature it found looks (`size_px`) beside how big that feature is (`size_mm`): the matching
uses the pair to check a candidate's stereo depth against its apparent size.

"parlour" — real-looking rounded teats with no hole: core/vision/parlour_candidates.py (registered
here lazily, as it imports this module), whose candidates are the ends' outline circles.

"lab" — the thesis's dummy teat rig (§2.1.6, §5.2) and the simulated herd's teats in the lab: a
grey cylinder hanging down, its flat lower end bright under the lamp by the cameras, with a dark
2 mm axial hole at the centre of that end face. A tip is accepted from the hole AND the end face
around it:

1. seeds: a morphological black-hat (closing minus image) over a square a little wider than the
   largest hole expected lights up every dark feature narrower than the square; its components
   of hole size are the seeds. Cheap (a few ms a frame) and it misses no hole of any contrast
   worth having.
2. the hole: in a window around the seed the dark blob is cut at half depth between the window's
   darkest and its typical level (as core/vision/hole_match.py does); its darkness-weighted
   centroid over the blob grown by two pixels (the anti-aliased rim in whole, the darkness counted
   from the face right around it) is the tip pixel, to a few hundredths of a pixel. A glint on the
   rim (§5.2, Fig. 5.2b) is brighter than the face, so it weighs nothing and never makes a
   candidate of its own: it cuts a sector out of the hole, which moves the centroid by a fraction
   of the hole's radius (≤ ~0.5 px) — towards the same physical point in both images, so it costs
   ~0.1–0.3 mm in 3-D, not the "several millimetres" of a misplaced click. The blob's second
   moments give its ellipse (semi-axes a ≥ b, the blur's variance taken off): a is the hole's
   radius as seen (`size_px`), b/a its foreshortening; with a glint beside it (pixels well above
   the face) the hole may look smaller than it is (`size_is_lower_bound`).
3. the end face: an elliptic ring 2.5–5 hole radii out (inside the face of any teat: its radius
   is 10–14 hole radii) must be one uniform, brighter level in most directions — a dark spot on a
   wall texture, a doorframe corner, the gap between two boxes or the dark end of a rod are not;
   directions where it is not (a cup or another teat hiding part of the face, the image's edge)
   only lower the score. Then, in the directions that are face, the face's edge is looked for
   along rays in the hole's own ellipse coordinates (the face is a concentric circle in the same
   plane, so the same ellipse scaled by R/r): the median distance where the level leaves the
   face's is its size in hole radii, `face_ratio`. Teats have 10–13.5 (20–27 mm teats, a 2 mm
   hole); below 7 the bright region is too small for a teat's end (refused). Rays running up the
   teat's side, or a face against a background of its own brightness, may not find an edge, which
   the median tolerates and the score marks as less sure.

Things that pass as a hole on a face in one image are refused later on their stereo depth: the
effector's calibration marker (a white post, 3 mm dot: a "hole" 1.5× too big for its depth and a
face ratio of 8) and the hose nozzle by the rig (5 mm bore, face ratio ~5).

Pure computation on numpy images: no I/O, no state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["CANDIDATE_FINDERS", "LabCandidateSettings", "TipCandidate", "as_gray", "find_candidates",
           "find_lab_candidates", "find_parlour_candidates"]


@dataclass(frozen=True)
class TipCandidate:
    """One possible teat tip in one image.

    pixel (2,): the tip (u, v), sub-pixel (the parlour's: the centre of the end's outline circle,
    see CANDIDATE_FINDERS).  score: 0..1, how tip-like it looks in this image.
    size_px: the apparent radius of the feature the finder measured (lab: the hole's major
    semi-axis), whose physical radius is size_mm (lab: 1.0 for the 2 mm hole) — the stereo depth
    must agree with the apparent size; size_is_lower_bound: part of the feature may be hidden (lab: a
    glint over the hole's rim), so it may look smaller than it is, never bigger. features: the
    finder's own measurements (for reports and tuning: contrast, roundness, face_ratio, ...).
    alternatives: other readings (u, v, size_px) of the same feature, less likely than this one
    (the parlour: the end's outline one parallel edge in or out); the stereo matching may take one
    of them instead when it agrees better with the other image.
    """

    pixel: NDArray[np.float64]
    score: float
    size_px: float
    size_mm: float
    features: dict[str, float] = field(default_factory=dict)
    size_is_lower_bound: bool = False
    alternatives: tuple[tuple[float, float, float], ...] = ()

    def reading(self, k: int) -> tuple[NDArray[np.float64], float]:
        """(pixel (2,), size_px) of reading k: 0 its own, k ≥ 1 its alternative k."""
        if k == 0:
            return self.pixel, self.size_px
        u, v, size_px = self.alternatives[k - 1]
        return np.array([u, v]), size_px


@dataclass(frozen=True)
class LabCandidateSettings:
    """Tuning of the lab finder (defaults tuned on rendered pairs of herd cows 0–599, none of the
    benchmark's held-out ones: server/bench/bench_detect.py). Sizes in pixels unless named otherwise."""

    hole_radius_mm: float = 1.0          # the 2 mm axial hole (§5.2)
    blackhat_px: int = 17                # square of the black-hat: wider than the largest hole (~14 px at 400 mm)
    min_blackhat_dn: float = 30.0        # a seed's depth below its closing
    max_seed_area_px: int = 400
    max_hole_radius_px: float = 9.0
    min_hole_radius_px: float = 1.3
    min_contrast: float = 0.45           # (face − hole) / face
    min_depth_dn: float = 35.0           # face − hole, grey levels
    min_roundness: float = 0.35          # b / a of the hole's ellipse (foreshortening)
    ring_inner: float = 2.5              # the face ring, in hole radii
    ring_outer: float = 5.0
    min_ring_uniform: float = 0.55       # fraction of the ring's directions all at the face's level
    face_ratio_range: tuple[float, float] = (7.0, 22.0)  # R_face / r_hole: refused below; half score above
    face_ratio_ideal: tuple[float, float] = (9.5, 14.5)  # ... and scored fully between
    rays: int = 32
    ray_reach: float = 24.0              # hole radii
    min_edge_rays: float = 0.3           # fraction of rays finding the face's edge below which it is unsure
    min_score: float = 0.15
    blur_variance_px2: float = 0.45      # lens blur σ² plus a pixel's 1/12, taken off the moments


def as_gray(image: ArrayLike) -> NDArray[np.uint8]:
    """`image` (H, W) or (H, W, 3) as a contiguous uint8 grey image (ValueError naming `image` otherwise)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image: expected a (H, W) or (H, W, 3) image, got shape {np.shape(image)}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _seeds(gray: NDArray[np.uint8], s: LabCandidateSettings) -> list[tuple[int, int, int]]:
    """(u, v, extent) of each black-hat component of hole size: its darkest pixel and its bbox size."""
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (s.blackhat_px, s.blackhat_px))
    hat = cv2.morphologyEx(gray, cv2.MORPH_BLACKHAT, kernel)
    mask = (hat >= s.min_blackhat_dn).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    seeds = []
    limit = 2 * int(math.ceil(s.max_hole_radius_px)) + 4
    for label in range(1, count):
        x, y, w, h, area = (int(v) for v in stats[label])
        if area > s.max_seed_area_px or w > limit or h > limit or area < 2:
            continue
        block = gray[y:y + h, x:x + w].astype(np.int32)
        block = np.where(labels[y:y + h, x:x + w] == label, block, 1 << 20)
        dv, du = np.unravel_index(int(np.argmin(block)), block.shape)
        seeds.append((x + int(du), y + int(dv), max(w, h)))
    return seeds


def _percentile(values: NDArray, q: float) -> float:
    flat = values.ravel()
    k = min(len(flat) - 1, max(0, int(round(q / 100.0 * (len(flat) - 1)))))
    return float(np.partition(flat, k)[k])


def _hole(gray: NDArray[np.uint8], u0: int, v0: int, extent: int, s: LabCandidateSettings) -> dict[str, Any] | None:
    """The dark blob at the seed: centroid, ellipse, levels; None when it is not a closed dark blob."""
    height, width = gray.shape
    half = max(10, extent + 6)
    left, top = max(0, u0 - half), max(0, v0 - half)
    right, bottom = min(width, u0 + half + 1), min(height, v0 + half + 1)
    raw = gray[top:bottom, left:right].astype(np.float32)
    window = cv2.GaussianBlur(raw, (3, 3), 0.7)
    dark = float(window[v0 - top, u0 - left])
    dark = min(dark, float(window.min()))
    typical = _percentile(window, 70.0)
    if typical - dark < s.min_depth_dn:
        return None
    mask = (window < 0.5 * (dark + typical)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    label = int(labels[v0 - top, u0 - left])
    if label == 0:
        return None
    x, y, w, h, area = (int(v) for v in stats[label])
    if x == 0 or y == 0 or x + w >= mask.shape[1] or y + h >= mask.shape[0]:
        return None  # cut by the window: part of something bigger than a hole
    blob = (labels == label).astype(np.uint8)
    region = cv2.dilate(blob, np.ones((5, 5), np.uint8)).astype(bool)
    ring = cv2.dilate(blob, np.ones((9, 9), np.uint8)).astype(bool) & ~region
    if not ring.any():
        return None
    face = float(np.median(raw[ring]))
    yy, xx = np.nonzero(region)
    weights = np.clip(face - raw[region].astype(np.float64), 0.0, None)
    total = float(weights.sum())
    if total <= 0.0:
        return None
    cu = float(np.sum(xx * weights) / total)
    cv = float(np.sum(yy * weights) / total)
    du, dv = xx - cu, yy - cv
    cov = np.array([[np.sum(weights * du * du), np.sum(weights * du * dv)],
                    [np.sum(weights * du * dv), np.sum(weights * dv * dv)]]) / total
    eigval, eigvec = np.linalg.eigh(cov)
    minor2, major2 = (max(float(v) - s.blur_variance_px2, 0.05) for v in eigval)
    a, b = 2.0 * math.sqrt(major2), 2.0 * math.sqrt(minor2)
    # a glint on the rim: pixels round the hole well above the face (it hides a sector of the hole)
    near = cv2.dilate(blob, np.ones((7, 7), np.uint8)).astype(bool)
    glint = int(np.count_nonzero(raw[near] > face + max(20.0, 0.15 * (face - dark))))
    return {"u": cu + left, "v": cv + top, "a": a, "b": b, "major_dir": eigvec[:, 1].copy(), "face_near": face,
            "dark": dark, "area_px": float(total / max(face - dark, 1.0)), "glint_px": glint}


def _face(gray: NDArray[np.uint8], hole: dict[str, Any], s: LabCandidateSettings) -> dict[str, float] | None:
    """The end face around the hole: its level, uniformity on the ring and size in hole radii."""
    height, width = gray.shape
    e1 = np.asarray(hole["major_dir"], dtype=np.float64)
    e2 = np.array([-e1[1], e1[0]])
    a, b = hole["a"], hole["b"]
    theta = np.linspace(0.0, 2.0 * np.pi, s.rays, endpoint=False)
    # unit steps of the hole's ellipse along each ray: s·(a cosθ e1 + b sinθ e2)
    step = (a * np.cos(theta))[:, None] * e1[None, :] + (b * np.sin(theta))[:, None] * e2[None, :]   # (R, 2)
    ring_s = np.linspace(s.ring_inner, s.ring_outer, 6)
    ring_pts = np.array([hole["u"], hole["v"]]) + ring_s[None, :, None] * step[:, None, :]
    reach = s.ray_reach
    n = max(8, int(math.ceil((reach - s.ring_outer) * a)))   # about one pixel a sample along the major axis
    ray_s = np.linspace(s.ring_outer, reach, n)
    ray_pts = np.array([hole["u"], hole["v"]]) + ray_s[None, :, None] * step[:, None, :]
    pts = np.concatenate([ring_pts.reshape(-1, 2), ray_pts.reshape(-1, 2)]).astype(np.float32)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= width - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= height - 1)
    values = cv2.remap(gray, pts[:, 0:1].copy(), pts[:, 1:2].copy(), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)[:, 0].astype(np.float64)
    ring_count = ring_pts.shape[0] * ring_pts.shape[1]
    ring_vals = values[:ring_count].reshape(s.rays, -1)
    ring_in = inside[:ring_count].reshape(s.rays, -1).all(axis=1)
    if ring_in.mean() < 0.3:   # a tip at the image's edge: its face is partly outside
        return None
    level = float(np.median(ring_vals[ring_in]))
    depth = level - hole["dark"]
    if depth < s.min_depth_dn:
        return None
    tol = max(10.0, 0.12 * depth)
    # the directions in which the ring is all face: the rest is hidden (a cup, another teat) or off the face
    face_dirs = ring_in & np.all(np.abs(ring_vals - level) <= tol, axis=1)
    if face_dirs.sum() < 3:
        return None
    level = float(np.median(ring_vals[face_dirs]))
    uniform = float(face_dirs.sum() / ring_in.sum())
    ray_vals = values[ring_count:].reshape(s.rays, n)[face_dirs]
    ray_in = inside[ring_count:].reshape(s.rays, n)[face_dirs]
    off = (np.abs(ray_vals - level) > max(12.0, 0.2 * depth)) & ray_in
    # the edge: the first of two samples in a row off the face's level (noise makes single ones)
    off2 = off[:, :-1] & off[:, 1:]
    found = off2.any(axis=1)
    first = np.argmax(off2, axis=1)
    # a ray that leaves the image before finding an edge says nothing
    usable = found | ray_in.all(axis=1)
    edges = np.where(found, ray_s[first], np.inf)[usable]
    if len(edges) < 3:
        return None
    ratio = float(np.median(edges))
    return {"face": level, "uniform": uniform, "face_ratio": ratio if math.isfinite(ratio) else float("inf"),
            "edge_rays": float(np.mean(np.isfinite(edges)))}


def _ramp(x: float, zero: float, one: float) -> float:
    """0 at `zero`, 1 at `one` (either order), linear between, clipped."""
    if one == zero:
        return 1.0 if x >= one else 0.0
    return float(min(1.0, max(0.0, (x - zero) / (one - zero))))


def find_lab_candidates(image: ArrayLike, settings: LabCandidateSettings | None = None) -> list[TipCandidate]:
    """Teat tips of the lab scene (module docstring) in one image (H, W) or (H, W, 3) uint8,
    best score first."""
    s = settings or LabCandidateSettings()
    gray = as_gray(image)
    found: list[TipCandidate] = []
    for u0, v0, extent in _seeds(gray, s):
        hole = _hole(gray, u0, v0, extent, s)
        if hole is None or not s.min_hole_radius_px <= hole["a"] <= s.max_hole_radius_px:
            continue
        roundness = hole["b"] / hole["a"]
        if roundness < s.min_roundness:
            continue
        if any(math.hypot(hole["u"] - c.pixel[0], hole["v"] - c.pixel[1]) < 1.5 for c in found):
            continue  # two seeds of one hole
        face = _face(gray, hole, s)
        if face is None:
            continue
        contrast = (face["face"] - hole["dark"]) / max(face["face"], 1.0)
        low, high = s.face_ratio_range
        ideal_low, ideal_high = s.face_ratio_ideal
        ratio = face["face_ratio"]
        # too small a bright region round the hole is not a teat's end (the hose nozzle's ~5); a face
        # whose edge is not found (against a background of its own brightness) is only less sure
        if contrast < s.min_contrast or face["uniform"] < s.min_ring_uniform or ratio < low:
            continue
        if ratio < ideal_low:
            size_term = _ramp(ratio, low, ideal_low)
        elif ratio <= ideal_high:
            size_term = 1.0
        else:
            size_term = 1.0 - 0.5 * _ramp(ratio, ideal_high, high)
        score = (_ramp(contrast, s.min_contrast, 0.7) ** 0.5
                 * _ramp(roundness, s.min_roundness, 0.6) ** 0.5
                 * _ramp(face["uniform"], 0.4, 0.9) ** 0.5
                 * size_term
                 * (0.5 + 0.5 * _ramp(face["edge_rays"], s.min_edge_rays, 0.75)))
        score = float(min(1.0, max(score, 0.0)))
        if score < s.min_score:
            continue
        found.append(TipCandidate(np.array([hole["u"], hole["v"]]), score, float(hole["a"]), s.hole_radius_mm,
                                  {"contrast": round(contrast, 4), "roundness": round(roundness, 4),
                                   "face_ratio": round(ratio, 3), "uniform": round(face["uniform"], 4),
                                   "edge_rays": round(face["edge_rays"], 4), "minor_px": round(float(hole["b"]), 4),
                                   "face_dn": round(face["face"], 2), "hole_dn": round(hole["dark"], 2),
                                   "glint_px": hole["glint_px"]},
                                  size_is_lower_bound=hole["glint_px"] >= 2))
    found.sort(key=lambda c: -c.score)
    return found


def find_parlour_candidates(image: ArrayLike) -> list[TipCandidate]:
    """Teat-end candidates of the parlour scene (core/vision/parlour_candidates.py: the end circle's
    centre as `pixel`, its radius as `size_px`)."""
    from core.vision.parlour_candidates import find_parlour_candidates as find  # noqa: PLC0415 - it imports this module

    return find(image)


CandidateFinder = Callable[[ArrayLike], list[TipCandidate]]
# Scene kind → its candidate finder: a function of the image returning TipCandidates with the
# `size_px`/`size_mm` of whatever it measures. "lab": the hole at the tip (its pixel is the tip);
# "parlour": the rounded end's outline circle (its pixel is the end sphere's centre as seen, and
# teat_detect.py puts the tip in 3-D below it).
CANDIDATE_FINDERS: dict[str, CandidateFinder] = {"lab": find_lab_candidates, "parlour": find_parlour_candidates}


def find_candidates(image: ArrayLike, *, scene: str = "lab") -> list[TipCandidate]:
    """The teat-tip candidates of `image` by the finder of `scene` (see CANDIDATE_FINDERS)."""
    finder = CANDIDATE_FINDERS.get(scene)
    if finder is None:
        raise ValueError(f"scene: no candidate finder for {scene!r}; "
                         f"known scenes: {', '.join(sorted(CANDIDATE_FINDERS))}")
    return finder(image)
