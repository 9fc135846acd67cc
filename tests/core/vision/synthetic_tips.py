"""Synthetic stereo pairs of four tip holes, drawn in code for the tracker's core tests.

Each tip is a bright round face with a dark 2 mm hole at its centre, on a mid-grey background,
both discs anti-aliased by 4×4 supersampling so the hole's centroid is its true projection. The
rig is the thesis's Table 3.1 pair with the robot frame placed on the left camera (T = I)."""

from __future__ import annotations

import numpy as np

from core.stereo_rig import StereoRig
from tests.core.thesis_rig import thesis_rig

BACKGROUND_DN, FACE_DN, HOLE_DN = 120.0, 205.0, 35.0
TIPS_CAMERA_MM = np.array([[-40.0, -30.0, 760.0], [40.0, -30.0, 770.0], [-45.0, 35.0, 745.0], [45.0, 35.0, 755.0]])


def rig_with_robot_on_left_camera() -> StereoRig:
    return thesis_rig().with_T_robot_camera(np.eye(4))


def _disc(image: np.ndarray, centre: np.ndarray, radius: float, value: float) -> None:
    """Blend a disc of `value` into `image`, coverage from 4×4 samples per pixel."""
    r = int(np.ceil(radius)) + 2
    u0, v0 = int(np.floor(centre[0])), int(np.floor(centre[1]))
    us, vs = np.arange(u0 - r, u0 + r + 1), np.arange(v0 - r, v0 + r + 1)
    sub = (np.arange(4) + 0.5) / 4.0 - 0.5
    su = (us[:, None] + sub[None, :]).reshape(-1)
    sv = (vs[:, None] + sub[None, :]).reshape(-1)
    inside = (su[None, :] - centre[0]) ** 2 + (sv[:, None] - centre[1]) ** 2 <= radius ** 2
    coverage = inside.reshape(len(vs), 4, len(us), 4).mean(axis=(1, 3))
    patch = image[vs[0]:vs[-1] + 1, us[0]:us[-1] + 1]
    patch[:] = patch * (1.0 - coverage) + value * coverage


def render_pair(rig: StereoRig, tips_robot_mm: np.ndarray, *, hide: dict[str, list[int]] | None = None,
                shift_right_px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) uint8 images of the tips (robot frame = left camera). `hide`: tip indices not
    drawn per side; `shift_right_px` (4, 2): move each hole in the right image off its projection."""
    hide = hide or {}
    out = []
    points_left = np.asarray(tips_robot_mm, dtype=np.float64)
    for side, camera, points in (("left", rig.left, points_left),
                                 ("right", rig.right, points_left @ rig.R_right_left.T + rig.T)):
        image = np.full((camera.height_px, camera.width_px), BACKGROUND_DN)
        pixels = camera.project(points)
        for i, (pixel, depth) in enumerate(zip(pixels, points[:, 2])):
            if i in hide.get(side, []):
                continue
            hole_r = 1.0 * float(np.mean(camera.fc)) / depth
            centre = pixel + (shift_right_px[i] if side == "right" and shift_right_px is not None else 0.0)
            _disc(image, pixel, 4.0 * hole_r, FACE_DN)
            _disc(image, centre, hole_r, HOLE_DN)
        out.append(np.clip(np.round(image), 0, 255).astype(np.uint8))
    return out[0], out[1]


def projections(rig: StereoRig, tips_robot_mm: np.ndarray) -> dict[str, np.ndarray]:
    points = np.asarray(tips_robot_mm, dtype=np.float64)
    return {"left": rig.left.project(points), "right": rig.right.project(points @ rig.R_right_left.T + rig.T)}
