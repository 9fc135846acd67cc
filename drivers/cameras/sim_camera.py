"""Simulated stereo cameras: images rendered from the world's TRUE camera models.

A `SimStereoPair` owns one shared frame counter: frame N of the left camera and frame N of the
right camera are the same world instant (as a hardware-triggered pair). Reading a camera that has
already delivered the newest instant starts a new instant (the clock's now, or the next 1/fps tick
if `fps` > 0, sleeping on the clock until then); reading the other camera then delivers that same
instant. So a loop reading left then right always gets matching ids; a camera read twice in a row
skips ahead (dropping a frame, as a real pair would). `read_pair()` renders both at one instant
(the world's scene of that instant built once for both).

Renderer per camera (drivers/sim/render/renderer.py), effects from config; a frame's noise is
seeded from (seed, frame id, side), so a run is reproducible.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from core.frames import invert_transform
from drivers.camera import Camera, Frame
from drivers.errors import ConfigError
from drivers.registry import register_device
from drivers.sim.clock import SimClock
from drivers.sim.render.effects import Effects
from drivers.sim.render.renderer import CameraRenderer, Scene
from drivers.sim.render.worker import RenderWorker
from drivers.sim.world import World

SIDES = ("left", "right")


class SimStereoPair:
    """The left and right simulated cameras of one world, sharing frame ids (see module docstring)."""

    def __init__(self, world: World, *, effects: Effects | None = None, fps: float = 0.0, seed: int = 0,
                 names: tuple[str, str] = ("left", "right"), render_process: bool = False) -> None:
        """render_process: render in a child process (drivers/sim/render/worker.py), as `mothership serve`
        does; the images are the same as rendered here."""
        if fps < 0:
            raise ValueError(f"fps: must be ≥ 0 (0 = no pacing), got {fps}")
        self.world = world
        self.effects = effects or Effects()
        self.fps = float(fps)
        self.seed = int(seed)
        self.left = SimCamera(names[0], self, "left")
        self.right = SimCamera(names[1], self, "right")
        self._renderers: dict[str, CameraRenderer] = {}
        self._lock = threading.Lock()
        self._render_locks = {side: threading.Lock() for side in SIDES}
        self._latest: tuple[int, float] = (0, -math.inf)
        self._delivered = {side: 0 for side in SIDES}
        self._floor_views: tuple | None = None  # (mount, rig, T_left_robot, T_right_robot)
        self.render_process = bool(render_process)
        self._worker: RenderWorker | None = None
        self._connected_sides: set[str] = set()

    @property
    def clock(self) -> SimClock:
        return self.world.clock

    def renderer(self, side: str) -> CameraRenderer:
        with self._lock:
            if side not in self._renderers:
                self._renderers[side] = CameraRenderer(self.world.camera_model(side))
            return self._renderers[side]

    def _camera_connected(self, side: str) -> None:
        if not self.render_process:
            self.renderer(side)  # precompute the ray map and the background now, not mid-stream
            return
        with self._lock:
            self._connected_sides.add(side)
            if self._worker is None:
                self._worker = RenderWorker({s: self.world.camera_model(s) for s in SIDES})

    def _camera_disconnected(self, side: str) -> None:
        with self._lock:
            self._connected_sides.discard(side)
            worker = self._worker if not self._connected_sides else None
            if worker is not None:
                self._worker = None
        if worker is not None:
            worker.close()

    def _job(self, side: str, frame_id: int, t_s: float, scene: Scene, effects: Effects | None) -> tuple:
        """One frame's inputs for the render process (the same as a render here takes)."""
        return (side, self._camera_from_robot(side, t_s), scene, effects or self.effects,
                (self.seed, int(frame_id), SIDES.index(side)))

    def _next_instant(self, side: str) -> tuple[int, float]:
        wait_s = 0.0
        with self._lock:
            frame_id, t = self._latest
            if self._delivered[side] >= frame_id:
                now = self.clock.now_s()
                if self.fps > 0:
                    tick = math.ceil(now * self.fps - 1e-9) / self.fps
                    tick = max(tick, t + 1.0 / self.fps)
                    wait_s, t = tick - now, tick
                else:
                    t = max(now, t)
                frame_id += 1
                self._latest = (frame_id, t)
            self._delivered[side] = frame_id
        if wait_s > 0:
            self.clock.sleep_s(wait_s)
        return frame_id, t

    def render(self, side: str, frame_id: int, t_s: float, *, effects: Effects | None = None,
               scene: Scene | None = None) -> Frame:
        """The frame of `side` for instant (frame_id, t_s); `scene`: the world's scene of that instant,
        if already built (both cameras of a pair see the same one)."""
        if side not in SIDES:
            raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
        if scene is None:
            scene = self.world.scene(t_s, frame_id)
        name = self.left.name if side == "left" else self.right.name
        worker = self._worker
        if worker is not None:
            image = worker.render([self._job(side, frame_id, t_s, scene, effects)])[0]
            return Frame(name, int(frame_id), float(t_s), image)
        renderer = self.renderer(side)
        T_camera_robot = self._camera_from_robot(side, t_s)
        rng = np.random.default_rng([self.seed, int(frame_id), SIDES.index(side)])
        with self._render_locks[side]:  # a renderer's caches are not shared between threads
            image = renderer.render(T_camera_robot, scene, effects or self.effects, rng)
        return Frame(name, int(frame_id), float(t_s), image)

    def _camera_from_robot(self, side: str, t_s: float) -> np.ndarray:
        """T_camera_robot of `side` at t_s; cameras on the floor stand still, so theirs is kept
        (while the world's mount and rig are the same objects)."""
        world = self.world
        mount, rig = world.mount, world.true_rig
        if mount.kind != "floor":
            T_left, T_right = world.camera_poses(t_s)
            return invert_transform(T_left if side == "left" else T_right)
        views = self._floor_views
        if views is None or views[0] is not mount or views[1] is not rig:
            T_left, T_right = world.camera_poses(t_s)
            views = (mount, rig, invert_transform(T_left), invert_transform(T_right))
            self._floor_views = views
        return views[2] if side == "left" else views[3]

    def render_pair_at(self, frame_id: int, t_s: float) -> tuple[Frame, Frame]:
        """Both cameras at the instant (frame_id, t_s), in the caller's thread, outside the pair's own
        frame sequence: for a reader that keeps its own camera instants on the lab's clock (a
        benchmark's tracker on a virtual clock, server/tracking_on_demand.py)."""
        scene = self.world.scene(t_s, frame_id)
        return (self.render("left", frame_id, t_s, scene=scene), self.render("right", frame_id, t_s, scene=scene))

    def read_pair(self) -> tuple[Frame, Frame]:
        """Both cameras at one new instant (rendered in two threads: cv2/numpy release the GIL)."""
        for camera in (self.left, self.right):
            if not camera.is_connected:
                camera.read()  # raises DeviceNotConnectedError naming it
        frame_id, t = self._next_instant("left")
        with self._lock:
            self._delivered["right"] = frame_id
        scene = self.world.scene(t, frame_id)  # one instant: built once for both cameras
        worker = self._worker
        if worker is not None:  # both in one request: the child renders them one after the other
            images = worker.render([self._job(side, frame_id, t, scene, None) for side in SIDES])
            return tuple(Frame(camera.name, int(frame_id), float(t), image)  # type: ignore[return-value]
                         for camera, image in zip((self.left, self.right), images))
        result: dict[str, Frame] = {}
        worker = threading.Thread(target=lambda: result.__setitem__("right", self.render("right", frame_id, t,
                                                                                          scene=scene)))
        worker.start()
        result["left"] = self.render("left", frame_id, t, scene=scene)
        worker.join()
        return result["left"], result["right"]


class SimCamera(Camera):
    """One side of a SimStereoPair."""

    def __init__(self, name: str, pair: SimStereoPair, side: str) -> None:
        super().__init__(name)
        self.pair = pair
        self.side = side

    @property
    def resolution(self) -> tuple[int, int]:
        model = self.pair.world.camera_model(self.side)
        return model.width_px, model.height_px

    def _connect(self) -> None:
        self.pair._camera_connected(self.side)

    def _disconnect(self) -> None:
        self.pair._camera_disconnected(self.side)

    def _read(self) -> Frame:
        frame_id, t = self.pair._next_instant(self.side)
        return self.pair.render(self.side, frame_id, t)


@register_device("camera", "sim")
@dataclass(frozen=True)
class SimCameraConfig:
    """`[devices.cameras] type = "sim"`: a SimStereoPair of the simulated world.

    `build(world=...)` renders that world (the one the twins move: pass it). Without one, a world is
    built from `world_file` on a real-time clock, with no effector (cameras and rig only).
    Effects default to the [world.render] table of `world_file`; keys here override them.
    """

    world_file: str = "world.toml"
    fps: float = 15.0
    seed: int = 0
    noise_sigma_dn: float = -1.0   # < 0: take it from the world file
    blur_sigma_px: float = -1.0
    left_name: str = "left"
    right_name: str = "right"
    # render in a child process (drivers/sim/render/worker.py): `mothership serve` asks for it, so the
    # console process carries only what it will on hardware; tests and benches render in process
    render_process: bool = False

    def __post_init__(self) -> None:
        if self.fps < 0:
            raise ConfigError(f"fps: must be ≥ 0, got {self.fps}")

    def build(self, world: World | None = None, *, render_process: bool | None = None) -> SimStereoPair:
        from drivers.sim.clock import RealTimeClock
        from drivers.sim.world_config import build_world, load_world_table, render_effects

        table = load_world_table(self.world_file)
        if world is None:
            world = build_world(table, clock=RealTimeClock())
        effects = render_effects(table)
        overrides = {}
        if self.noise_sigma_dn >= 0:
            overrides["noise_sigma_dn"] = self.noise_sigma_dn
        if self.blur_sigma_px >= 0:
            overrides["blur_sigma_px"] = self.blur_sigma_px
        if overrides:
            effects = Effects(**{**effects.__dict__, **overrides})
        return SimStereoPair(world, effects=effects, fps=self.fps, seed=self.seed,
                             names=(self.left_name, self.right_name),
                             render_process=self.render_process if render_process is None else render_process)
