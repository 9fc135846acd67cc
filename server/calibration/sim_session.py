"""Simulation plumbing for the calibration procedures: the robot twin on a pty with its driver, the
marker observer, and the ground-truth check of a calibration in the robot frame.

Used by the calibration benchmark and tests (and by the console in simulation). The twin runs
on a fast real-time clock (`sim_speed`× the wall clock) so a dozen slow moves take a second.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import serial
from numpy.typing import ArrayLike, NDArray

from core.calibration.compare import exact_pixels
from core.calibration.volume import working_volume_grid
from core.frames import transform_points
from core.stereo_rig import StereoRig
from core.triangulation import triangulate
from drivers.robot_line.driver import RobotLineDriver
from drivers.sim.clock import RealTimeClock
from drivers.sim.robot_physics import RobotPhysics, RobotPhysicsParams
from drivers.sim.robot_twin import RobotTwin
from drivers.sim.transport import TwinEndpoint
from drivers.sim.world import World
from drivers.sim.render.effects import Effects
from drivers.sim.render.marker import marker_primitive
from drivers.sim.render.renderer import CameraRenderer, Scene
from server.calibration.camera_to_robot_procedure import SimPointObserver, SnapMarkerObserver

# The marked point on the effector, in the flange frame: the centre of the dot on the calibration
# marker's post (drivers/sim/render/marker.py), 120 mm up at the height where a teat tip sits when
# the cups are applied (so it moves through the teats' working volume) and on a bracket 110 mm to
# the side of the chassis, where the floor cameras see it past the chassis and the cups (at y = 0
# the chassis hides it from both cameras).
DEFAULT_MARKER_FLANGE_MM = np.array([60.0, 110.0, 120.0])


@contextlib.contextmanager
def sim_robot(*, seed: int = 0, sim_speed: float = 50.0, exact: bool = False, bias_only: bool = False
              ) -> Iterator[tuple[RobotTwin, RobotLineDriver]]:
    """A connected (twin, driver) pair over a real pty. exact=True: no Table 5.4 pose error;
    bias_only=True: Table 5.4's mean error on every move but no per-move scatter."""
    params = None
    if exact:
        params = RobotPhysicsParams(error_mean_mm=(0.0, 0.0, 0.0), error_sigma_mm=(0.0, 0.0, 0.0))
    elif bias_only:
        params = RobotPhysicsParams(error_sigma_mm=(0.0, 0.0, 0.0))
    twin = RobotTwin(RobotPhysics(seed=seed, params=params), RealTimeClock(sim_speed), seed=seed)
    endpoint = TwinEndpoint(twin, listen="pty")
    url = endpoint.start()
    port = serial.serial_for_url(url, baudrate=115200, timeout=0.02)
    driver = RobotLineDriver(port, name="robot", timeout_s=0.3, retries=2)
    try:
        driver.connect()
        yield twin, driver
    finally:
        driver.disconnect()
        if port.is_open:
            port.close()
        endpoint.stop()


class RenderedMarkerFeed:
    """The floor cameras' images with the calibration marker on the robot's TRUE flange (the twin's
    physics), rendered through the world's TRUE camera models with its image effects (noise, blur):
    what the cameras would deliver. The teat rig is taken down (as for the board: the marker goes
    where the teats hang); the effector and its cups stay in the picture when the world draws them.
    Calling it returns (left, right) uint8 images; the truth stays inside the renderer."""

    def __init__(self, world: World, twin: RobotTwin, *, marker_flange_mm: ArrayLike = DEFAULT_MARKER_FLANGE_MM,
                 effects: Effects | None = None, seed: int = 0, hide_rig: bool = True) -> None:
        self.world, self.twin = world, twin
        self.marker = np.asarray(marker_flange_mm, dtype=np.float64)
        self.effects = effects or Effects()
        self.hide_rig = hide_rig
        self.rng = np.random.default_rng([seed, 65537])
        self.renderers = {side: CameraRenderer(world.camera_model(side)) for side in ("left", "right")}
        self.frames = 0

    def __call__(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        from core.frames import invert_transform  # noqa: PLC0415

        t = self.world.clock.now_s()
        T_robot_left, T_robot_right = self.world.camera_poses(t)
        scene = self.world.scene(t, frame_id=10_000_000 + self.frames)
        self.frames += 1
        dynamic = list(scene.dynamic)
        rig, rig_key = scene.rig, scene.rig_key
        if self.hide_rig:
            dynamic = [p for p in dynamic if str(getattr(p, "name", "")).startswith(("effector", "cup"))]
            rig, rig_key = [], ("calibration: rig taken down",)
        flange = self.twin.physics.flange_pose(self.twin.clock.now_s())
        dynamic.append(marker_primitive(flange, self.marker))
        scene = Scene(scene.static_key, scene.static, rig_key, rig, dynamic, scene.lighting)
        return tuple(self.renderers[side].render(invert_transform(T), scene, self.effects, self.rng)
                     for side, T in (("left", T_robot_left), ("right", T_robot_right)))


def snap_marker_observer(world: World, twin: RobotTwin, rig: StereoRig, T_robot_camera_guess: ArrayLike, *,
                         marker_flange_mm: ArrayLike = DEFAULT_MARKER_FLANGE_MM, repeats: int = 1, seed: int = 0,
                         effects: Effects | None = None) -> SnapMarkerObserver:
    """The measurement the procedure uses in simulation: snap to the marker in the rendered images,
    predicted from `rig` and `T_robot_camera_guess` (the believed calibration, never the truth)."""
    feed = RenderedMarkerFeed(world, twin, marker_flange_mm=marker_flange_mm, effects=effects, seed=seed)
    return SnapMarkerObserver(feed, rig, T_robot_camera_guess=T_robot_camera_guess, repeats=repeats)


def marker_observer(world: World, twin: RobotTwin, *, marker_flange_mm: ArrayLike = DEFAULT_MARKER_FLANGE_MM,
                    sigma_px: float = 0.0, seed: int = 0) -> SimPointObserver:
    """TEST ORACLE: the marker on the TRUE flange (twin physics) projected by the world's TRUE floor
    cameras (exact pixels plus optional click noise) — to check the image path against, never to
    calibrate with."""
    marker = np.asarray(marker_flange_mm, dtype=np.float64)
    T_robot_camera = world.camera_poses(0.0)[0]
    return SimPointObserver(
        world.true_rig,
        lambda: transform_points(twin.physics.flange_pose(twin.clock.now_s()), marker[None, :])[0],
        lambda: T_robot_camera, sigma_px=sigma_px, seed=seed)


class SimMarkerProbe:
    """The world's Microscribe with its tip on the marker of the TRUE flange (twin physics): what
    the probe reports, in the microscribe frame (Tables 6.2–6.3 error model, drivers/sim/microscribe.py)."""

    def __init__(self, world: World, twin: RobotTwin, *, marker_flange_mm: ArrayLike = DEFAULT_MARKER_FLANGE_MM) -> None:
        if world.microscribe is None:
            raise ValueError("world: this world has no Microscribe (world.microscribe in config)")
        self.microscribe = world.microscribe
        self.twin = twin
        self.marker = np.asarray(marker_flange_mm, dtype=np.float64)

    def true_point_robot(self) -> NDArray[np.float64]:
        return transform_points(self.twin.physics.flange_pose(self.twin.clock.now_s()), self.marker[None, :])[0]

    def measure(self) -> NDArray[np.float64]:
        return self.microscribe.measure(self.true_point_robot()[None, :])[0]


def true_tips_over_volume(world: World, **grid) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(tips_robot (N, 3) true positions over the working volume, exact left (N, 2), right (N, 2) pixels)."""
    points_camera = working_volume_grid(world.true_rig, **grid)
    left, right = exact_pixels(world.true_rig, points_camera)
    return transform_points(world.camera_poses(0.0)[0], points_camera), left, right


def tips_in_robot_frame(rig: StereoRig, T_robot_camera: ArrayLike, left: NDArray, right: NDArray) -> NDArray[np.float64]:
    """Triangulate pixel pairs with `rig` and map them with T_robot_camera into the robot frame."""
    return transform_points(np.asarray(T_robot_camera), triangulate(rig, left, right, method="optimal").points_mm)


def sim_ground_truth_check(world: World, twin: RobotTwin, rig: StereoRig, T_robot_camera: ArrayLike) -> dict:
    """After a re-fit, in simulation only (the truth is used here and nowhere in the estimate):
    triangulate the true teat-tip positions over the working volume from their exact pixels with
    `rig` and `T_robot_camera`, and compare them

    - with the ground truth AS THE ROBOT REALISES IT (`robot_mm`, the acceptance figure): the
      command that puts the tool on each point, true − the robot's mean pose error (the robot
      frame is defined by the controller);
    - with the simulated world's frame (`world_mm`): the same plus the constant mean error
      (thesis Table 5.4: −0.44, −0.45, 0.02 mm, 0.63 mm long), which no robot-referenced
      calibration can see (thesis §6.1: it may be the Microscribe→robot transform)."""
    tips, left, right = true_tips_over_volume(world)
    estimate = tips_in_robot_frame(rig, T_robot_camera, left, right)
    mean_error = np.asarray(twin.physics.params.error_mean_mm, dtype=np.float64)
    realised = tips - mean_error
    def stats(distance):
        return {"median": float(np.median(distance)), "p95": float(np.percentile(distance, 95)),
                "max": float(np.max(distance))}
    return {"points": len(tips),
            "robot_mm": stats(np.linalg.norm(estimate - realised, axis=1)),
            "world_mm": stats(np.linalg.norm(estimate - tips, axis=1)),
            "robot_mean_error_mm": mean_error.tolist(),
            "what": "tips over the working volume (exact pixels) after the re-fit. robot_mm: against the ground "
                    "truth as the robot realises it (the command that puts the tool on each tip) — the acceptance "
                    "figure, what cup placement sees; world_mm: against the simulated world's frame, which "
                    f"includes the robot's mean pose error {np.round(mean_error, 2).tolist()} mm (thesis Table 5.4) "
                    "that no robot-referenced calibration can see"}
