"""Render one camera's 8-bit image of a scene by casting each pixel's ray through the true model.

Layers, cheapest first:
1. the static lab (floor, walls, doorframe, clutter): cast once per camera pose at
   `background_scale` of full resolution (it is far and out of focus) with the exact per-pixel
   point light, and cached (shared by renderers of the same camera, pose and lab); a camera on the
   moving effector gets it at `moving_background_scale` while it moves, finely once it stops;
2. the slowly changing layer (the teat rig and its plate, or the udder; the distractor): cast at
   full resolution onto a copy of the background and cached while its key is unchanged;
3. dynamic primitives (a cow's teats, glints, the effector and cups, the marker, the checkerboard),
   composited over layer 2 every frame — but only where something changed since the last frame
   (drivers/sim/render/compositor.py), and the lens blur re-done only there.

Every primitive of layers 2 and 3 is cast as a *patch*: only the rays of its conservative
screen-space box (drivers/sim/render/bounds.py — the pixels whose rays can meet the hull of the
primitive, read from the ray map itself, so exact under distortion) by its kernel
(drivers/sim/render/kernels.py), giving depth and grey level per pixel; the patch is then
composited by depth against what is already drawn. A dynamic primitive that is the same, in the
camera's frame, as in the previous frame (an effector standing still, a board held in place) keeps
its patch. `coarse` cylinders (cups, rods, the hose: big, near, never measured) are cast at every
second pixel (2×2 blocks at even pixel coordinates), each pixel depth-tested on its own; boxes
(the effector's chassis, plates) at every pixel, one grey level per face.
Each tip's 2 mm hole is supersampled 4×4 per pixel on its rim (drivers/sim/render/holes.py; the
sub-rays of all the frame's holes are cast together). Then effects (effects.py): depth of field,
blur, noise — neither in the steady state wakes OpenCV's thread pool, whose workers would keep a
core spinning after every call.

Nothing lights or shadows across primitives (no shadow rays) and a frame is one instant, so a patch
depends on its primitive alone. The parlour scene's shapes (drivers/sim/render/parlour.py: skin-
textured round cones and ellipsoids carrying their own lamp) are cast by their own kernels like the
others; its `Scene.look` (drivers/sim/render/look.py) applies the camera's exposure and uneven
light to each layer and patch as it is cast, and smears what moved during the exposure along its
image motion in the blurred image, before the noise.

`full_frame=True` is the reference: no cache of any kind and every primitive cast over the whole
frame; tests/drivers/sim/test_render_fast_path.py checks that the fast path draws the same images,
bit for bit.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import CameraModel
from drivers.sim.render import holes, kernels, parlour
from drivers.sim.render.bounds import RayGrid, Region, hull_points
from drivers.sim.render.compositor import FrameCompositor, Patch, composite, expand, prim_key
from drivers.sim.render.effects import Effects, add_noise, apply_effects, blur_by_depth
from drivers.sim.render.look import ImageLook
from drivers.sim.render.primitives import Box, Cylinder, GlintPatch, Quad
from drivers.sim.render.rays import _cached_rays, pixel_rays, rays_at
from drivers.sim.render.shading import Lighting
from drivers.sim.render.shading import shade as shade_point

__all__ = ["CameraRenderer", "Lighting", "Scene"]

NEAR_MM = 5.0  # a box or quad with a corner nearer than this is cast by its general `hit`
AXIS_MARGIN_PX = 8  # kept axis terms cover the cylinder's region grown by this

# Backgrounds shared by renderers of the same camera, pose and lab (several sim pairs in one
# process, e.g. tests, cast the lab once). Small, keyed by value; entries hold their primitives.
_STATIC_CACHE: dict[tuple, tuple[Any, NDArray[np.uint8], NDArray[np.float32]]] = {}
_STATIC_CACHE_LOCK = threading.Lock()


def _camera_key(camera: CameraModel) -> tuple:
    return (tuple(camera.fc), tuple(camera.cc), camera.alpha_c, tuple(camera.kc), camera.width_px, camera.height_px)


@functools.lru_cache(maxsize=8)
def _pixel_grid(key: tuple) -> RayGrid:
    rays = _cached_rays(key)
    return RayGrid(rays[:, :, 0], rays[:, :, 1])


@functools.lru_cache(maxsize=16)
def _background_grid(key: tuple, scale: float) -> tuple[NDArray[np.float64], RayGrid]:
    """The static layer's coarse rays (hs, ws, 3) float64 — pixel centres of the small image, in
    full-resolution pixel coordinates — and their RayGrid."""
    w, h = key[4], key[5]
    hs, ws = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    us = (np.arange(ws) + 0.5) / scale - 0.5
    vs = (np.arange(hs) + 0.5) / scale - 0.5
    gu, gv = np.meshgrid(us, vs)
    d = rays_at(_cached_rays(key), gu.ravel(), gv.ravel()).reshape(hs, ws, 3)
    d.setflags(write=False)
    return d, RayGrid(d[:, :, 0], d[:, :, 1])


@dataclass(frozen=True, eq=False)
class Scene:
    """What to draw, in the robot frame. `static_key`/`rig_key` change when those layers change."""

    static_key: Any
    static: Sequence[Any]
    rig_key: Any
    rig: Sequence[Any]
    dynamic: Sequence[Any] = field(default_factory=tuple)
    lighting: Lighting = field(default_factory=Lighting)
    # "lab" (the thesis's rig, or a cow drawn as in the lab) or "parlour" (drivers/sim/parlour_cow.py)
    kind: str = "lab"
    # what the parlour's camera adds before its noise (drivers/sim/render/look.py); None in the lab
    look: ImageLook | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("lab", "parlour"):
            raise ValueError(f"kind: expected 'lab' or 'parlour', got {self.kind!r}")


class CameraRenderer:
    """Renders scenes for one camera model (its true intrinsics and distortion).

    Not thread-safe: one thread at a time per renderer (SimStereoPair locks each camera's)."""

    def __init__(self, camera: CameraModel, *, background_scale: float = 0.25,
                 moving_background_scale: float = 0.08, full_frame: bool = False) -> None:
        self.camera = camera
        self.rays = pixel_rays(camera)
        self.grid = _pixel_grid(_camera_key(camera))
        self.background_scale = float(background_scale)
        self.moving_background_scale = float(moving_background_scale)
        self.full_frame = bool(full_frame)
        self._static_cache: tuple[Any, NDArray[np.uint8], NDArray[np.float32], bool] | None = None
        self._last_pose: bytes | None = None
        self._rig_cache: tuple[Any, NDArray[np.uint8], NDArray[np.float32], int] | None = None
        self._rig_version = 0
        self._frames = FrameCompositor()  # the last frame's dynamic patches and buffers
        # per cylinder axis (camera frame) and sampling step: its rays' axis terms over a region a
        # little bigger than the cylinder's (a swaying teat moves a pixel a frame without turning)
        self._axis_rays: dict[tuple, list[tuple[Region, kernels.AxisRays]]] = {}
        self._axis_rays_used: dict[tuple, list[tuple[Region, kernels.AxisRays]]] = {}

    # --- public -------------------------------------------------------------------------------

    def render(self, T_camera_robot: NDArray[np.float64], scene: Scene, effects: Effects,
               rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
        image, depth = self._compose(T_camera_robot, scene)
        lens = replace(effects, noise_sigma_dn=0.0)  # the optics' part: blur only
        if effects.depth_of_field:
            out = apply_effects(blur_by_depth(image, depth, self.camera, effects), lens)
        elif effects.blur_sigma_px > 0.0 and not self.full_frame:
            out = self._frames.blur(effects.blur_sigma_px)
        else:
            out = apply_effects(image, lens)
        if scene.look is not None:  # the parlour camera: what moved during the exposure is smeared
            out = scene.look.smear(out, self.camera, T_camera_robot)
        out = add_noise(out, effects, rng)
        return out.copy() if self._frames.owns(out) else out

    def render_clean(self, T_camera_robot: NDArray[np.float64], scene: Scene
                     ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(image uint8 (H, W), depth float32 (H, W) mm, inf where nothing) before effects."""
        image, depth = self._compose(T_camera_robot, scene)
        return image.copy(), depth.copy()

    # --- layers -------------------------------------------------------------------------------

    def _compose(self, T_camera_robot: NDArray[np.float64], scene: Scene
                 ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """The clean image and depth: the compositor's own buffers — copy to keep."""
        light = T_camera_robot[:3, :3] @ np.asarray(scene.lighting.light_robot_mm, float) + T_camera_robot[:3, 3]
        pose_key = np.round(T_camera_robot, 6).tobytes()
        static_key = (scene.static_key, pose_key, scene.lighting)
        cached = self._static_cache
        if (self.full_frame or cached is None or cached[0] != static_key
                or (cached[3] and self._last_pose == pose_key)):
            # A camera on the moving effector sees a new background every frame: cast it coarsely
            # (`moving_background_scale`) while it moves, finely once it has stopped (same pose twice).
            moving = self._last_pose is not None and self._last_pose != pose_key
            scale = self.moving_background_scale if moving else self.background_scale
            image, depth = self._render_static(T_camera_robot, static_key, scene.static, scene.lighting, light,
                                               scale=scale, share=not moving)
            self._static_cache = (static_key, image, depth, moving)
            self._rig_cache = None
        self._last_pose = pose_key
        # the parlour camera's exposure and uneven light: applied to each layer and patch as it is cast
        look = scene.look
        look_key = None if look is None else look.gain_key
        rig_key = (static_key, scene.rig_key, look_key)
        if self.full_frame or self._rig_cache is None or self._rig_cache[0] != rig_key:
            image, depth = self._static_cache[1].copy(), self._static_cache[2].copy()
            self._draw(image, depth, [p.transformed(T_camera_robot) for p in scene.rig], scene.lighting, light)
            if look is not None:
                look.expose(image, (0, 0), image.shape)
            image.setflags(write=False)
            depth.setflags(write=False)
            self._rig_version += 1
            self._rig_cache = (rig_key, image, depth, self._rig_version)
        context = (light.tobytes(), scene.lighting, look_key)
        entries, pending, fresh = [], [], []
        for prim in (p.transformed(T_camera_robot) for p in scene.dynamic):
            key = None if self.full_frame else prim_key(prim, context)
            found, patch = self._frames.cached(key)
            if not found:
                patch = self._patch(prim, scene.lighting, light, pending)
                fresh.append(patch)
            entries.append((key, patch))
        holes.supersample(pending, self.grid.x, self.grid.y, self.grid.max_step)
        if look is not None:
            for patch in fresh:
                if patch is not None:
                    look.expose(patch.grey, (patch.region.v0, patch.region.u0), (self.grid.height, self.grid.width))
        self._axis_rays, self._axis_rays_used = self._axis_rays_used, {}
        return self._frames.compose(self._rig_cache[1:3], self._rig_cache[3], entries)

    def _render_static(self, T: NDArray, static_key: Any, prims: Sequence[Any], lighting: Lighting, light: NDArray,
                       *, scale: float, share: bool = True) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        key = (_camera_key(self.camera), static_key, scale)
        if not self.full_frame:
            with _STATIC_CACHE_LOCK:
                cached = _STATIC_CACHE.get(key)
            if cached is not None:
                return cached[1], cached[2]
        h, w = self.camera.height_px, self.camera.width_px
        d_all, grid = _background_grid(_camera_key(self.camera), scale)
        shade = np.full(grid.x.shape, 40.0)  # what nothing looks like: a dim void
        depth = np.full(grid.x.shape, np.inf)
        for prim in (p.transformed(T) for p in prims):
            region = grid.whole_region() if self.full_frame else grid.region(hull_points(prim))
            if region is None:
                continue
            rows, cols = region.slices
            z, s = depth[rows, cols], shade[rows, cols]
            d = d_all[rows, cols].reshape(-1, 3)
            t, normal, albedo, emission = prim.hit(d)
            front = (t - getattr(prim, "depth_bias_mm", 0.0)) < z.ravel()
            if np.any(front):
                value = shade_point(d[front], t[front], normal[front], albedo[front], emission[front], prim,
                                    lighting, light)
                s[front.reshape(z.shape)] = value
                z[front.reshape(z.shape)] = t[front]
        small = np.clip(shade, 0, 255).astype(np.uint8)
        image = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        depth_full = cv2.resize(depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        image.setflags(write=False)
        depth_full.setflags(write=False)
        if share and not self.full_frame:
            with _STATIC_CACHE_LOCK:
                if len(_STATIC_CACHE) >= 8:
                    _STATIC_CACHE.pop(next(iter(_STATIC_CACHE)))
                _STATIC_CACHE[key] = (prims, image, depth_full)
        return image, depth_full

    # --- primitives ---------------------------------------------------------------------------

    def _draw(self, image: NDArray[np.uint8], depth: NDArray[np.float32], prims: Sequence[Any],
              lighting: Lighting, light: NDArray) -> None:
        """Composite each primitive's patch, in order."""
        pending: list = []
        patches = [self._patch(prim, lighting, light, pending) for prim in prims]
        holes.supersample(pending, self.grid.x, self.grid.y, self.grid.max_step)
        for patch in patches:
            if patch is not None:
                composite(image, depth, patch)

    def _patch(self, prim: Any, lighting: Lighting, light: NDArray, pending: list | None = None) -> Patch | None:
        """The primitive's patch; a holed cylinder's rim is supersampled here, or, given `pending`,
        left there for holes.supersample (the patch is not finished before that)."""
        # boxes are cast at every pixel, coarse or not: their edges (the chassis over the teats) stay sharp
        step = 2 if getattr(prim, "coarse", False) and not isinstance(prim, Box) else 1
        region = self.grid.whole_region(step) if self.full_frame else self.grid.region(hull_points(prim), step)
        if region is None:
            return None
        rows, cols = region.sample_slices
        x, y = self.grid.x[rows, cols], self.grid.y[rows, cols]
        in_front = isinstance(prim, (Box, Quad)) and bool(np.all(prim.corners()[:, 2] > NEAR_MM))
        tip = None
        if isinstance(prim, Cylinder):
            # lit from its centre (a teat spans < 2° of the lamp's and the eye's directions)
            centre = prim.base + prim.axis * (0.5 * prim.length_mm)
            t, grey, tip = kernels.cylinder(prim, x, y, centre, lighting, light, self._rays_along(prim.axis, region))
        elif isinstance(prim, Box) and in_front:
            t, grey = self._box(prim, region, lighting, light)
        elif isinstance(prim, Quad) and in_front:
            t, grey = kernels.quad(prim, x, y, lighting, light)
        elif isinstance(prim, GlintPatch):
            t, grey = kernels.glint(prim, x, y)
        elif isinstance(prim, parlour.RoundCone):  # a parlour teat keeps its axis while it sways
            t, grey = prim.cast(x, y, self._rays_along(prim.axis, region))
        elif isinstance(prim, parlour.Ellipsoid):
            t, grey = prim.cast(x, y)
        else:
            t, grey = kernels.generic_grid(prim, x, y, lighting, light)
        if step > 1:
            t, grey = expand(t, region.shape), expand(grey, region.shape)
            if tip is not None:
                tip = tip._replace(on_cap=expand(tip.on_cap, region.shape), rho2=expand(tip.rho2, region.shape))
        if tip is not None:
            hole = holes.Hole(prim, (region.v0, region.u0), grey, tip.on_cap, tip.rho2, tip.cap_level, tip.hole_level)
            if pending is None:
                holes.supersample([hole], self.grid.x, self.grid.y, self.grid.max_step)
            else:
                pending.append(hole)  # finished with the frame's other holes (their sub-rays cast at once)
        return Patch(region, t, grey, float(getattr(prim, "depth_bias_mm", 0.0)))

    def _rays_along(self, axis: NDArray, region: Region) -> kernels.AxisRays | None:
        """kernels.axis_rays over `region`, cut from those of a slightly bigger region kept for
        this axis; None in the reference renderer (it keeps nothing)."""
        if self.full_frame:
            return None
        key = (axis.tobytes(), region.step)
        used = self._axis_rays_used.setdefault(key, [])
        kept = next((k for k in used + self._axis_rays.get(key, [])
                     if k[0].v0 <= region.v0 and region.v1 <= k[0].v1 and k[0].u0 <= region.u0
                     and region.u1 <= k[0].u1), None)  # several cylinders may share an axis (the cups)
        if kept is None:
            s, h, w = region.step, self.grid.height, self.grid.width
            v0, u0 = max(0, region.v0 - AXIS_MARGIN_PX), max(0, region.u0 - AXIS_MARGIN_PX)
            v0, u0 = v0 - v0 % s, u0 - u0 % s
            big = Region(v0, min(h, region.v1 + AXIS_MARGIN_PX), u0, min(w, region.u1 + AXIS_MARGIN_PX), s)
            rows, cols = big.sample_slices
            kept = (big, kernels.axis_rays(axis, self.grid.x[rows, cols], self.grid.y[rows, cols]))
        if not any(k is kept for k in used):
            used.append(kept)
        big, rays = kept
        s = region.step
        n_rows, n_cols = region.sample_shape
        r0, c0 = (region.v0 - big.v0) // s, (region.u0 - big.u0) // s
        return kernels.AxisRays(*(a[r0:r0 + n_rows, c0:c0 + n_cols] for a in rays))

    def _box(self, box: Box, region: Region, lighting: Lighting, light: NDArray
             ) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """The faces turned to the camera, each over its own part of the box's region."""
        t_all = np.full(region.sample_shape, kernels.INF, np.float32)
        grey_all = np.zeros(region.sample_shape, np.uint8)
        s = region.step
        for k, (corners, normal) in enumerate(box.faces()):
            if float(corners.mean(axis=0) @ normal) >= 0.0:
                continue  # facing away
            face = region if self.full_frame else self.grid.region(corners, s)
            if face is None:
                continue
            v0, v1 = max(face.v0, region.v0), min(face.v1, region.v1)
            u0, u1 = max(face.u0, region.u0), min(face.u1, region.u1)
            if v0 >= v1 or u0 >= u1:
                continue
            axis = k // 2
            t = kernels.box_face(corners, normal, box, ((axis + 1) % 3, (axis + 2) % 3),
                                 self.grid.x[v0:v1:s, u0:u1:s], self.grid.y[v0:v1:s, u0:u1:s])
            sub = (slice((v0 - region.v0) // s, (v0 - region.v0) // s + t.shape[0]),
                   slice((u0 - region.u0) // s, (u0 - region.u0) // s + t.shape[1]))
            nearer = t < t_all[sub]
            np.copyto(t_all[sub], t, where=nearer)
            np.copyto(grey_all[sub], kernels.face_grey(corners, normal, box, lighting, light), where=nearer)
        return t_all, grey_all
