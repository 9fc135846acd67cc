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

Faults, per camera, on command (`inject_fault(side, kind, count=)`, `clear_fault(side)`), as a GigE
Vision camera has them: "timeout" (a triggered frame never comes: the read waits the driver's
FRAME_TIMEOUT_S of clock time, then raises DeviceTimeoutError), "corrupt" (the frame arrives with a
run of stream packets lost — those rows are whatever the buffer held —, and the driver refuses it
as a GenICam driver refuses an incomplete buffer: DeviceProtocolError, never a frame to measure),
"unplugged" (the camera drops off the network: every read fails, DeviceNotConnectedError
"connection lost", until `clear_fault` — the cable back in), "alarm" (the camera's over-temperature
alarm: it stops acquiring, DeviceFaultError, until `clear_fault`). Every read path sees them: a
camera's `read()`, `read_pair()` and `render_pair_at()`. Each refused or lost frame is kept in
`faults_seen` (clock time, camera, frame id, kind).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from core.frames import invert_transform
from drivers.camera import Camera, Frame
from drivers.errors import ConfigError, DeviceFaultError, DeviceNotConnectedError, DeviceProtocolError, \
    DeviceTimeoutError
from drivers.registry import register_device
from drivers.sim.clock import SimClock
from drivers.sim.render.effects import Effects
from drivers.sim.render.renderer import CameraRenderer, Scene
from drivers.sim.render.worker import RenderWorker
from drivers.sim.world import World

SIDES = ("left", "right")
CAMERA_FAULT_KINDS = ("timeout", "corrupt", "unplugged", "alarm")
LASTING_FAULTS = ("unplugged", "alarm")   # until clear_fault(side)
FRAME_TIMEOUT_S = 0.2   # clock s the driver waits for a triggered frame (a few frame periods at 15 fps)
PACKET_ROWS = 8         # image rows per stream packet (1360 px × 8 rows ≈ 11 kB: jumbo frames)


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
        self._faults: dict[str, list[str]] = {side: [] for side in SIDES}    # one-shot, the next frames
        self._lasting: dict[str, str | None] = {side: None for side in SIDES}  # every frame until cleared
        self.faults_seen: list[tuple[float, str, int, str]] = []   # (clock s, camera, frame id, kind)

    # -- faults (module docstring) ---------------------------------------------------------------

    def inject_fault(self, side: str, kind: str, *, count: int | None = 1) -> None:
        """Camera `side` fails its next `count` frames with `kind` (None: every frame until clear_fault;
        "unplugged" and "alarm" always last until then)."""
        if side not in SIDES:
            raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
        if kind not in CAMERA_FAULT_KINDS:
            raise ValueError(f"kind: expected one of {CAMERA_FAULT_KINDS}, got {kind!r}")
        if count is not None and count < 1:
            raise ValueError(f"count: expected at least 1 frame (or None: until clear_fault), got {count!r}")
        with self._lock:
            if kind in LASTING_FAULTS or count is None:
                self._lasting[side] = kind
            else:
                self._faults[side].extend([kind] * int(count))

    def clear_fault(self, side: str) -> None:
        """Camera `side` delivers again (the cable back in, the camera cooled, the trigger back)."""
        with self._lock:
            self._lasting[side] = None
            self._faults[side].clear()

    def _take_faults(self, sides: tuple[str, ...]) -> dict[str, str]:
        with self._lock:
            out = {}
            for side in sides:
                if self._lasting[side] is not None:
                    out[side] = self._lasting[side]
                elif self._faults[side]:
                    out[side] = self._faults[side].pop(0)
            return out

    def _camera_name(self, side: str) -> str:
        return self.left.name if side == "left" else self.right.name

    def _raise_if_not_delivered(self, faults: dict[str, str], frame_id: int) -> None:
        """A frame that never comes: the driver's frame timeout (clock time), or a camera gone or in alarm."""
        for side in SIDES:
            kind = faults.get(side)
            if kind is None or kind == "corrupt":
                continue
            name = self._camera_name(side)
            if kind == "timeout":
                self.clock.sleep_s(FRAME_TIMEOUT_S)
            self.faults_seen.append((self.clock.now_s(), name, int(frame_id), kind))
            if kind == "timeout":
                raise DeviceTimeoutError(name, f"no frame {frame_id} within {FRAME_TIMEOUT_S:.2f} s of its trigger; "
                                               "check the camera's trigger line, cable and power")
            if kind == "unplugged":
                raise DeviceNotConnectedError(name, "connection lost: the camera stopped answering its heartbeat "
                                                    "(off the network); check its cable and power, then reconnect")
            raise DeviceFaultError(name, "the camera reports DeviceTemperatureStatus Critical and stopped "
                                         "acquiring; let it cool, check its ventilation, then restart acquisition")

    def _checked(self, frame: Frame, kind: str | None) -> Frame:
        """The delivered buffer, checked as the driver checks one: a frame whose stream lost packets (the
        "corrupt" fault: the rows of the lost packets are whatever the buffer held) is refused, never measured."""
        if kind != "corrupt":
            return frame
        lost, total = _lost_packets(frame.image.shape[0], np.random.default_rng([self.seed, frame.frame_id, 7]))
        self.faults_seen.append((self.clock.now_s(), frame.camera, int(frame.frame_id), kind))
        raise DeviceProtocolError(frame.camera, f"frame {frame.frame_id} arrived incomplete ({lost} of {total} "
                                                "stream packets lost); dropped it — check the network cable and "
                                                "the receive buffers / packet size")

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
        benchmark's tracker on a virtual clock, server/tracking_on_demand.py). The cameras' faults
        apply (module docstring)."""
        faults = self._take_faults(SIDES)
        self._raise_if_not_delivered(faults, frame_id)
        scene = self.world.scene(t_s, frame_id)
        return (self._checked(self.render("left", frame_id, t_s, scene=scene), faults.get("left")),
                self._checked(self.render("right", frame_id, t_s, scene=scene), faults.get("right")))

    def read_pair(self) -> tuple[Frame, Frame]:
        """Both cameras at one new instant (rendered in two threads: cv2/numpy release the GIL)."""
        for camera in (self.left, self.right):
            if not camera.is_connected:
                camera.read()  # raises DeviceNotConnectedError naming it
        frame_id, t = self._next_instant("left")
        with self._lock:
            self._delivered["right"] = frame_id
        faults = self._take_faults(SIDES)
        self._raise_if_not_delivered(faults, frame_id)
        scene = self.world.scene(t, frame_id)  # one instant: built once for both cameras
        worker = self._worker
        if worker is not None:  # both in one request: the child renders them one after the other
            images = worker.render([self._job(side, frame_id, t, scene, None) for side in SIDES])
            return tuple(self._checked(Frame(camera.name, int(frame_id), float(t), image),  # type: ignore
                                       faults.get(side))
                         for camera, image, side in zip((self.left, self.right), images, SIDES))
        result: dict[str, Frame] = {}
        worker = threading.Thread(target=lambda: result.__setitem__("right", self.render("right", frame_id, t,
                                                                                          scene=scene)))
        worker.start()
        result["left"] = self.render("left", frame_id, t, scene=scene)
        worker.join()
        return self._checked(result["left"], faults.get("left")), self._checked(result["right"], faults.get("right"))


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
        faults = self.pair._take_faults((self.side,))
        self.pair._raise_if_not_delivered(faults, frame_id)
        return self.pair._checked(self.pair.render(self.side, frame_id, t), faults.get(self.side))


def _lost_packets(height_px: int, rng: np.random.Generator) -> tuple[int, int]:
    """A transfer that lost a run of stream packets from a random one on: (packets lost, packets in the frame)."""
    total = max(1, -(-int(height_px) // PACKET_ROWS))
    first = int(rng.integers(0, total))
    return int(rng.integers(1, total - first + 1)), total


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
