"""Simulation plumbing for the calibration procedures: the robot twin on a pty with its driver, the
lab the procedure measures in (`sim_calibration_lab`: the twin carrying the world's effector and
marker, the world's stereo cameras), and the ground-truth check of a calibration in the robot frame.

Used by the calibration benchmark, the CLI and tests (the console's simulated lab is built by
drivers/lab.py and measured through its camera hub). The twin runs on a fast real-time clock
(`sim_speed`× the wall clock) so a dozen slow moves take a second. The measurement is the
hardware's: a pair read from the lab's cameras after the robot reported stopped, the marker
snapped in both images. `RenderedMarkerFeed` and `marker_observer` are test oracles only.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import serial
from numpy.typing import ArrayLike, NDArray

from core.calibration.compare import exact_pixels
from core.calibration.volume import working_volume_grid
from core.frames import transform_points
from core.stereo_rig import StereoRig
from core.triangulation import triangulate
from drivers.cameras.sim_camera import SimStereoPair
from drivers.robot_line.driver import RobotLineDriver
from drivers.sim.clock import RealTimeClock
from drivers.sim.robot_physics import RobotPhysics, RobotPhysicsParams
from drivers.sim.robot_twin import RobotTwin
from drivers.sim.transport import TwinEndpoint
from drivers.sim.world import World
from drivers.sim.render.effects import Effects
from drivers.sim.render.marker import DEFAULT_MARKER_FLANGE_MM as DEFAULT_MARKER_MOUNT_FLANGE_MM
from drivers.sim.render.marker import marker_primitive
from drivers.sim.render.renderer import CameraRenderer, Scene
from server.calibration.camera_to_robot_procedure import SimPointObserver, SnapMarkerObserver, StereoImages

# The marked point on the effector, in the flange frame: the centre of the dot on the calibration
# marker's post as the simulated world carries it ([world.marker] in config/world.toml,
# drivers/sim/render/marker.py): 120 mm up at the height where a teat tip sits when the cups are
# applied (so it moves through the teats' working volume) and on a bracket 110 mm to the side of
# the chassis, where the floor cameras see it past the chassis and the cups.
DEFAULT_MARKER_FLANGE_MM = np.array(DEFAULT_MARKER_MOUNT_FLANGE_MM)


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
    """TEST ORACLE for the image path, not what the procedure measures with: images rendered apart
    from the lab's cameras, the marker on the robot twin's TRUE flange and the teat rig taken down
    (nothing can hide the marker). The procedures take their pairs from the lab's stereo cameras
    (`SimCalibrationLab.images()`, the console's camera hub), where the world itself draws the
    marker (drivers/sim/world.py). Tests use this feed to check the snap against an unoccluded view
    and to doctor images (blanked frames). Calling it returns (left, right) uint8 images."""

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


class _TwinFlangeJoints:
    """EffectorStateSource for a world carried by a robot twin alone: its TRUE flange (physics, Table
    5.4 error included) with the arms folded and the vacuum pads off (the calibration moves only the
    robot; the console's lab composes all the twins' physics instead)."""

    def __init__(self, physics: RobotPhysics, x_L_mm, theta_rad) -> None:
        from drivers.sim.effector_state import JointState  # noqa: PLC0415

        self._JointState = JointState
        self.physics, self.x_L_mm, self.theta_rad = physics, np.asarray(x_L_mm, float), np.asarray(theta_rad, float)

    def joint_state(self, t_s: float):
        return self._JointState(self.physics.flange_pose(t_s), self.x_L_mm, self.theta_rad, np.zeros(4, bool))


@dataclass
class SimCalibrationLab:
    """The lab the calibration needs, simulated: the robot twin on a pty behind its real driver
    (`robot`), the world carried by the twin's TRUE flange (it draws the effector and the marker in
    every frame) on the twin's clock, and the world's stereo cameras (`stereo`, read_pair())."""

    twin: RobotTwin
    robot: RobotLineDriver
    world: World
    stereo: SimStereoPair

    @property
    def marker_flange_mm(self) -> NDArray[np.float64]:
        """The marked point as configured for this lab ([world.marker] flange_mm)."""
        return self.world.marker.flange

    def images(self) -> StereoImages:
        """The image source the procedures snap in: a pair from the lab's cameras, read when asked."""
        return StereoImages(self.stereo)


@contextlib.contextmanager
def sim_calibration_lab(table: Mapping[str, Any] | None = None, *, seed: int = 0, sim_speed: float = 50.0,
                        exact: bool = False, bias_only: bool = False, fps: float | None = None
                        ) -> Iterator[SimCalibrationLab]:
    """A SimCalibrationLab from a [world] table (default config/world.toml; its seed, render
    effects and [world.marker]); the robot twin as for `sim_robot`. fps: the cameras' frame rate
    (default [world.render] fps) — a read waits for the next frame on the twin's clock."""
    from core.effector import folded_joints  # noqa: PLC0415
    from drivers.sim.world_config import build_world, load_world_table, render_effects  # noqa: PLC0415

    table = load_world_table() if table is None else table
    rate = float(table.get("render", {}).get("fps", 15.0)) if fps is None else float(fps)
    with sim_robot(seed=seed, sim_speed=sim_speed, exact=exact, bias_only=bias_only) as (twin, driver):
        from core.effector import EffectorConstants  # noqa: PLC0415
        from drivers.config_files import load_toml  # noqa: PLC0415

        constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
        x_L, theta = folded_joints(constants)
        world = build_world(table, clock=twin.clock, effector=_TwinFlangeJoints(twin.physics, x_L, theta),
                            constants=constants)
        # Only the robot moves here and the pads stay off, so the cups cannot leave their stand
        # (out of the floor cameras' view): the world need not sample the cup physics along every
        # move (half the cost of a frame). The console's lab keeps them.
        world.cups = None
        stereo = SimStereoPair(world, effects=render_effects(table), fps=rate, seed=seed)
        for camera in (stereo.left, stereo.right):
            camera.connect()
        try:
            yield SimCalibrationLab(twin, driver, world, stereo)
        finally:
            for camera in (stereo.left, stereo.right):
                camera.disconnect()


def snap_marker_observer(lab: SimCalibrationLab, rig: StereoRig, T_robot_camera_guess: ArrayLike | None = None, *,
                         repeats: int = 1, click=None) -> SnapMarkerObserver:
    """The measurement the procedure uses in simulation — the same as on hardware: a pair from the
    lab's stereo cameras after the robot stopped, the marker snapped near the pixels predicted from
    `rig` and `T_robot_camera_guess` (the believed calibration, never the truth) or an operator's click."""
    return SnapMarkerObserver(lab.images(), rig, T_robot_camera_guess=T_robot_camera_guess, repeats=repeats,
                              click=click, dot_diameter_mm=lab.world.marker.dot_diameter_mm)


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
