"""The parlour's stereo steps of core/vision/teat_detect.py (issue 17): where a parlour teat's tip is
from its end circles (`parlour_tips`, `tip_pixels`), and looking again in one image for an end the
other image found (`look_again`).

A parlour candidate (core/vision/parlour_candidates.py) is the outline circle of a teat's rounded
end: its centre is where the end sphere's centre is seen, its radius the sphere's apparent radius.
The tip — the truth, drivers/sim/parlour_cow.py — is the sphere's lowest point: its centre less
its radius along the robot's up, inside the outline as the floor cameras look up at it.

Pure computation on its inputs.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.stereo_rig import StereoRig
from core.vision.parlour_candidates import find_parlour_candidates_near
from core.vision.teat_candidates import TipCandidate

if TYPE_CHECKING:
    from core.vision.teat_detect import DetectionSettings, StereoMatch

__all__ = ["look_again", "parlour_tips", "tip_pixels"]

SIDES = ("left", "right")


def _rays(rig: StereoRig, side: str, pixels: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n, 3) the rays (x, y, 1) of pixels in their camera's frame (teat_detect.py's own, here too)."""
    camera = rig.left if side == "left" else rig.right
    if len(pixels) == 0:
        return np.zeros((0, 3))
    return np.column_stack([camera.undistort_pixels(pixels), np.ones(len(pixels))])


def tip_pixels(rig: StereoRig, side: str, candidates: list[TipCandidate], z_camera: NDArray[np.float64]
               ) -> NDArray[np.float64]:
    """(n, 2) where each parlour candidate's tip is seen in its own image: the end sphere's centre
    C = Z·d on the ray d of the circle's centre, its radius r = R·Z/f from the circle's radius R,
    the tip C − r·ẑ (ẑ: the robot's up in this camera) = Z·(d − (R/f)·ẑ), whose pixel does not
    depend on the unknown depth Z."""
    if not candidates:
        return np.zeros((0, 2))
    camera = rig.left if side == "left" else rig.right
    d = _rays(rig, side, np.array([c.pixel for c in candidates]))
    R_over_f = np.array([c.size_px for c in candidates]) / float(np.mean(camera.fc))
    return camera.project(d - R_over_f[:, None] * z_camera[None, :])


def parlour_tips(rig: StereoRig, T: NDArray[np.float64], candidates: dict[str, list[TipCandidate]],
                 matches: list[StereoMatch]) -> tuple[list[StereoMatch], dict[str, NDArray[np.float64]]]:
    """The parlour's tips: each match's point moved from the end sphere's centre (the midpoint of
    the circle centres' rays) down to its lowest point, C − r·ẑ, r the mean of the two images'
    radius × depth / f (the truth is that lowest point: drivers/sim/parlour_cow.py); and each
    candidate's tip pixel in its own image (`tip_pixels`)."""
    z_left = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])          # the robot's up in the left camera
    z_right = rig.R_right_left @ z_left
    moved = []
    f_l, f_r = float(np.mean(rig.left.fc)), float(np.mean(rig.right.fc))
    for m in matches:
        C = m.point_camera_mm
        z_r = float((rig.R_right_left @ C + rig.T)[2])
        size_l = candidates["left"][m.left].reading(m.readings[0])[1]
        size_r = candidates["right"][m.right].reading(m.readings[1])[1]
        r = 0.5 * (size_l * C[2] / f_l + size_r * z_r / f_r)
        moved.append(replace(m, point_camera_mm=C - r * z_left))
    tips = {"left": tip_pixels(rig, "left", candidates["left"], z_left),
            "right": tip_pixels(rig, "right", candidates["right"], z_right)}
    return moved, tips


def look_again(rig: StereoRig, images: dict[str, ArrayLike], candidates: dict[str, list[TipCandidate]],
               matches: list[StereoMatch], s: DetectionSettings) -> dict[str, list[TipCandidate]] | None:
    """The candidate lists with the ends found by looking again (DetectionSettings.recover_min_score)
    where the other image's unmatched candidates say they should be; None when none was found."""
    used = {"left": {m.left for m in matches}, "right": {m.right for m in matches}}
    lonely = sorted(((c.score, side, k) for side in SIDES for k, c in enumerate(candidates[side])
                     if k not in used[side] and c.score >= s.recover_min_score), reverse=True)[:s.recover_max]
    if not lonely:
        return None
    if matches:
        depths = [m.point_camera_mm[2] for m in matches]
        low, high = min(depths) - s.recover_depth_band_mm, max(depths) + s.recover_depth_band_mm
    else:
        low, high = 500.0, 1200.0
    low, high = max(low, s.depth_range_mm[0]), min(high, s.depth_range_mm[1])
    R, T = rig.R_right_left, rig.T
    seeds: dict[str, list[tuple[float, float, float]]] = {"left": [], "right": []}
    for _, side, k in lonely:
        other = "right" if side == "left" else "left"
        c = candidates[side][k]
        ray = _rays(rig, side, c.pixel[None, :])[0]
        points = np.linspace(low, high, 120)[:, None] * ray[None, :]          # its own camera's frame
        points = points @ R.T + T if side == "left" else (points - T) @ R     # ... in the other's
        camera = rig.right if other == "right" else rig.left
        pixels = camera.project(points[points[:, 2] > 1.0])
        inside = pixels[camera.contains_pixels(pixels)]
        if len(inside) == 0:
            continue
        # seeds half the end's radius apart along its epipolar line
        step = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(inside, axis=0).T))])
        marks = np.arange(0.0, step[-1] + 1e-9, 0.5 * c.size_px)
        seeds[other] += [(float(u), float(v), float(c.size_px))
                         for u, v in inside[np.searchsorted(step, marks).clip(0, len(inside) - 1)]]
    out = {side: list(candidates[side]) for side in SIDES}
    added = False
    for side in SIDES:
        if not seeds[side]:
            continue
        for new in find_parlour_candidates_near(images[side], seeds[side]):
            if all(np.hypot(*(new.pixel - c.pixel)) > 0.6 * max(new.size_px, c.size_px) for c in out[side]):
                out[side].append(new)
                added = True
    return out if added else None
