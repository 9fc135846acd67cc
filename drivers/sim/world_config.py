"""Build the simulated World from the `[world]` table of config (config/world.toml).

Every key is checked: an unknown or missing key is a ConfigError naming it (`world.rig.tipz_mm`).
The twins' physics objects are not built here; pass them as `effector` (an EffectorStateSource,
e.g. drivers.sim.effector_state.PhysicsJointState) and `robot_io` (RobotPhysics: the world sets its
cow_movement input).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from core.effector import EffectorConstants, cup_positions_robot, flange_pose, folded_joints
from core.frames import make_transform
from drivers.calibration_files import load_stereo_rig
from drivers.config_files import load_toml
from drivers.errors import ConfigError
from drivers.sim.clock import SimClock
from drivers.sim.cup_physics import CupPhysics
from drivers.sim.effector_state import EffectorStateSource
from drivers.sim.herd import Carousel, Herd
from drivers.sim.microscribe import Microscribe
from drivers.sim.render.effects import Effects
from drivers.sim.render.marker import MarkerMount
from drivers.sim.render.renderer import Lighting
from drivers.sim.teat_rig import TeatGeometry, TeatRig, vertical_axes
from drivers.sim.world import SCENES, CameraMount, Checkerboard, RenderSettings, World

_SECTIONS = {
    "": ("mode", "scene", "seed", "max_step_mm", "effector_file", "cameras", "rig", "cow", "cup_stand", "cups",
         "microscribe", "checkerboard", "render", "marker"),
    "cameras": ("true_calibration", "mount", "floor", "effector"),
    "cameras.floor": ("position_mm",),
    "cameras.effector": ("position_mm", "pitch_up_deg"),
    "rig": ("tips_mm", "tilts_deg", "lengths_mm", "diameters_mm", "hole_diameter_mm", "slider_direction",
            "slider_range_mm", "plate_size_mm", "plate_gap_mm"),
    "cow": ("herd_seed", "cow", "stall_origin_mm", "movement_rate_per_min", "sway_scale", "carousel_radius_mm",
            "carousel_omega_rad_s"),
    "cup_stand": ("flange_xyz_mm", "flange_yaw_deg"),
    "cups": ("capture_radius_mm", "insertion_depth_mm", "pick_tolerance_mm", "cup_length_mm"),
    "microscribe": ("base_mm", "near_distance_mm", "hole_play_mm"),
    "checkerboard": ("square_mm", "squares", "margin_mm"),
    "render": ("fps", "noise_sigma_dn", "blur_sigma_px", "glint_probability", "depth_of_field", "focus_distance_mm",
               "focal_length_mm", "f_number", "light_mm", "ambient", "diffuse"),
}


def load_world_table(path: str = "world.toml") -> dict[str, Any]:
    """The `[world]` table of a TOML file (config/world.toml by default)."""
    document = load_toml(path)
    if "world" not in document:
        raise ConfigError(f"{path}: no [world] table")
    return document["world"]


def check_world_table(table: Mapping[str, Any], where: str = "world") -> None:
    """Raise ConfigError naming the first unknown or missing key."""
    for section, allowed in _SECTIONS.items():
        sub: Any = table
        for part in filter(None, section.split(".")):
            sub = sub.get(part, {}) if isinstance(sub, Mapping) else {}
        if not isinstance(sub, Mapping):
            raise ConfigError(f"{where}.{section}: expected a table")
        unknown = sorted(set(sub) - set(allowed))
        if unknown:
            name = f"{where}.{section}" if section else where
            raise ConfigError(f"{name}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _get(table: Mapping[str, Any], dotted: str, where: str) -> Any:
    sub: Any = table
    for part in dotted.split("."):
        if not isinstance(sub, Mapping) or part not in sub:
            raise ConfigError(f"{where}.{dotted} is missing")
        sub = sub[part]
    return sub


def _array(table: Mapping[str, Any], dotted: str, where: str, shape: tuple[int, ...]) -> np.ndarray:
    value = _get(table, dotted, where)
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}.{dotted}: expected numbers of shape {shape}, got {value!r}") from error
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise ConfigError(f"{where}.{dotted}: expected finite numbers of shape {shape}, got shape {array.shape}")
    return array


def render_effects(table: Mapping[str, Any], where: str = "world") -> Effects:
    r = table.get("render", {})
    return Effects(noise_sigma_dn=float(r.get("noise_sigma_dn", 2.0)), blur_sigma_px=float(r.get("blur_sigma_px", 0.6)),
                   depth_of_field=bool(r.get("depth_of_field", False)),
                   focus_distance_mm=float(r.get("focus_distance_mm", 760.0)),
                   focal_length_mm=float(r.get("focal_length_mm", 12.0)), f_number=float(r.get("f_number", 4.0)))


def build_world(table: Mapping[str, Any], *, clock: SimClock, effector: EffectorStateSource | None = None,
                robot_io: Any = None, constants: EffectorConstants | None = None, where: str = "world") -> World:
    """The World described by `table` (the [world] table), on `clock`."""
    check_world_table(table, where)
    seed = int(table.get("seed", 0))
    if constants is None:
        constants = EffectorConstants.from_mapping(load_toml(table.get("effector_file", "effector.toml")))
    true_rig = load_stereo_rig(_get(table, "cameras.true_calibration", where))
    mount_kind = _get(table, "cameras.mount", where)
    if mount_kind == "floor":
        if true_rig.T_robot_camera is None:
            raise ConfigError(f"{where}.cameras.true_calibration: the file has no T_robot_camera to take the "
                              "floor cameras' rotation from")
        position = _array(table, "cameras.floor.position_mm", where, (3,))
        mount = CameraMount("floor", make_transform(np.array(true_rig.T_robot_camera[:3, :3]), position))
    elif mount_kind == "effector":
        position = _array(table, "cameras.effector.position_mm", where, (3,))
        pitch = math.radians(float(_get(table, "cameras.effector.pitch_up_deg", where)))
        z_c = np.array([math.cos(pitch), 0.0, math.sin(pitch)])   # optical axis: forward, tilted up
        x_c = np.array([0.0, -1.0, 0.0])                          # image right: the flange's right (−y)
        mount = CameraMount("effector", make_transform(np.column_stack([x_c, np.cross(z_c, x_c), z_c]), position))
    else:
        raise ConfigError(f"{where}.cameras.mount = {mount_kind!r}: expected 'floor' or 'effector'")

    geometry = TeatGeometry(_array(table, "rig.tips_mm", where, (4, 3)),
                            vertical_axes(_array(table, "rig.tilts_deg", where, (4, 2))),
                            _array(table, "rig.lengths_mm", where, (4,)), _array(table, "rig.diameters_mm", where, (4,)),
                            float(table["rig"].get("hole_diameter_mm", 2.0)))
    rig_table = table["rig"]
    rig = TeatRig(geometry, slider_direction=rig_table.get("slider_direction", (0.0, 1.0, 0.0)),
                  slider_range_mm=tuple(rig_table.get("slider_range_mm", (-100.0, 100.0))),
                  plate_size_mm=tuple(rig_table.get("plate_size_mm", (240.0, 160.0, 12.0))),
                  plate_gap_mm=float(rig_table.get("plate_gap_mm", 90.0)))

    cow_table = table.get("cow", {})
    herd = Herd(int(cow_table.get("herd_seed", 0)),
                stall_origin_robot_mm=cow_table.get("stall_origin_mm", (1660.0, 57.0, 250.0)),
                movement_rate_per_min=float(cow_table.get("movement_rate_per_min", 0.0)),
                carousel=Carousel(float(cow_table.get("carousel_radius_mm", 0.0)),
                                  float(cow_table.get("carousel_omega_rad_s", 0.0))),
                sway_scale=float(cow_table.get("sway_scale", 1.0)))

    stand_xyz = _array(table, "cup_stand.flange_xyz_mm", where, (3,))
    stand_yaw = math.radians(float(table["cup_stand"].get("flange_yaw_deg", 0.0)))
    x_L, theta = folded_joints(constants)
    stand_openings = cup_positions_robot(constants, flange_pose(stand_xyz, stand_yaw), x_L, theta)
    cups_table = table.get("cups", {})
    floor_z = 0.0
    cups = CupPhysics(stand_openings, capture_radius_mm=float(cups_table.get("capture_radius_mm", 5.0)),
                      insertion_depth_mm=float(cups_table.get("insertion_depth_mm", 20.0)),
                      pick_tolerance_mm=float(cups_table.get("pick_tolerance_mm", 5.0)),
                      floor_z_mm=floor_z, cup_length_mm=float(cups_table.get("cup_length_mm", 150.0)))

    ms = table.get("microscribe", {})
    microscribe = Microscribe(ms.get("base_mm", (1500.0, 450.0, 300.0)), seed=seed,
                              near_distance_mm=float(ms.get("near_distance_mm", 50.0)),
                              hole_play_mm=float(ms.get("hole_play_mm", 0.0)))
    cb = table.get("checkerboard", {})
    squares = tuple(int(v) for v in cb.get("squares", (8, 8)))
    if len(squares) != 2 or min(squares) < 3:
        raise ConfigError(f"{where}.checkerboard.squares: expected two counts ≥ 3, got {squares}")
    checkerboard = Checkerboard(float(cb.get("square_mm", 30.0)), squares, float(cb.get("margin_mm", 25.0)))
    r = table.get("render", {})
    lighting = Lighting(tuple(float(v) for v in r.get("light_mm", (1250.0, 400.0, 150.0))),
                        float(r.get("ambient", 0.25)), float(r.get("diffuse", 0.75)))
    render = RenderSettings(float(r.get("glint_probability", 0.15)), lighting)
    try:
        marker = MarkerMount.from_table(table.get("marker"), f"{where}.marker")
    except ValueError as error:
        raise ConfigError(str(error)) from None

    scene = table.get("scene", "lab")
    if scene not in SCENES:
        raise ConfigError(f"{where}.scene = {scene!r}: expected one of {list(SCENES)} (\"lab\": the thesis's "
                          "rig and cows drawn as in the lab; \"parlour\": cows drawn as in a parlour)")
    world = World(true_rig=true_rig, clock=clock, rig=rig, mount=mount, effector=effector, constants=constants,
                  cups=cups, robot_io=robot_io, microscribe=microscribe, herd=herd, checkerboard=checkerboard,
                  render=render, seed=seed, max_step_mm=float(table.get("max_step_mm", 2.0)), marker=marker,
                  scene=scene)
    mode = table.get("mode", "rig")
    if mode == "cow":
        world.new_cow(int(cow_table.get("cow", 0)))
    elif mode != "rig":
        raise ConfigError(f"{where}.mode = {mode!r}: expected 'rig' or 'cow'")
    return world


def default_world(clock: SimClock, **kwargs: Any) -> World:
    """The lab of config/world.toml on `clock` (kwargs as for build_world)."""
    return build_world(load_world_table(), clock=clock, **kwargs)
