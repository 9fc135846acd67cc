"""The one factory that builds the whole lab — devices, and in simulation their twins and the world.

`build_lab(config)` reads the top-level config (config/default.toml by default) and returns a
`Lab`: the robot arm with its I/O board, the four linear axes, the four servos, the stereo
cameras, the calibration in use, the effector constants, and — in simulation — the ground-truth
world and the twins the drivers talk to.

A device's `port = "twin:NAME"` means: in simulation, start the wire-level twin NAME and hand the
real driver its port — a pty on a real-time clock, an in-process link timed by the clock on a
virtual one (drivers/sim/inproc.py). The drivers cannot tell a twin from the lab: they open whatever
`serial.serial_for_url` opens. In hardware mode a `twin:` port is an error naming the key.
"""

from __future__ import annotations

import inspect

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from core.effector import EffectorConstants
from core.stereo_rig import StereoRig
from drivers.calibration_files import load_stereo_rig
from drivers.camera import Camera
from drivers.config_files import load_toml, resolve_config_path
from drivers.digital_io import DigitalIO
from drivers.errors import ConfigError
from drivers.linear import LinearAxes
from drivers.registry import config_from_table
from drivers.robot import RobotArm
from drivers.servo import ServoAxis
from drivers.clock import Clock, RealTimeClock
from drivers.sim.inproc import InProcessEndpoint
from drivers.sim.transport import TwinEndpoint

# Importing the driver modules registers their config types.
import drivers.cameras.opencv_camera  # noqa: F401,E402
import drivers.cameras.replay_camera  # noqa: F401,E402
import drivers.cameras.sim_camera  # noqa: F401,E402
import drivers.epos.driver  # noqa: F401,E402
import drivers.grbl.driver  # noqa: F401,E402
import drivers.robot_line.driver  # noqa: F401,E402
from drivers.platform import PlatformConfig  # noqa: E402

DEFAULT_CONFIG = "default.toml"
SERVO_KEYS = ("servo_1", "servo_2", "servo_3", "servo_4")
CAMERA_KEYS = ("camera_left", "camera_right")
TOP_LEVEL_KEYS = {"mode", "sim", "calibration", "effector", "motion", "devices", "server", "platform"}

# A twin on a pty shares the host's cores with the drivers that talk to it, so on a busy host its
# "answer time" is the scheduler's, not a device's: a read timeout sized for a real EPOS (ms)
# would turn a descheduled twin thread into a device fault. Twin links on a real-time clock get
# at least these read timeouts (seconds, per the driver type's keys); a silent twin is still a
# timeout, just a later one. In-process twins on a virtual clock keep the configured values: they
# answer in clock time and the host's load cannot delay them.
PTY_TWIN_TIMEOUT_FLOOR_S: dict[str, dict[str, float]] = {
    "epos": {"timeout_s": 1.0},
    "line": {"timeout_s": 1.5},
    "grbl": {"status_timeout_s": 1.5, "command_timeout_s": 2.0},
}


@dataclass
class Lab:
    """Everything the server and the executor drive. `world` is None on real hardware."""

    mode: str
    config: dict[str, Any]
    clock: Clock
    robot: RobotArm
    io: DigitalIO
    linear: LinearAxes
    servos: tuple[ServoAxis, ServoAxis, ServoAxis, ServoAxis]
    stereo: Any  # .left, .right (Camera) and read_pair() -> (Frame, Frame)
    rig: StereoRig | None  # None only when built with require_calibration=False (see calibration_error)
    effector: EffectorConstants
    motion_table: dict[str, Any]
    world: Any = None
    twins: dict[str, Any] = field(default_factory=dict)
    endpoints: list[TwinEndpoint | InProcessEndpoint] = field(default_factory=list)
    # Why `rig` is None (build_lab(require_calibration=False) with a missing or unreadable file):
    # the console then runs without an active calibration until one is made and activated.
    calibration_error: str | None = None
    # The milking platform (drivers/platform.py): the standing stall, or a rotary parlour's axis.
    platform: PlatformConfig = field(default_factory=PlatformConfig)

    @property
    def cameras(self) -> dict[str, Camera]:
        return {"left": self.stereo.left, "right": self.stereo.right}

    @property
    def devices(self) -> list[Any]:
        unique: list[Any] = []
        for device in (self.robot, self.io, self.linear, *self.servos, *self.cameras.values()):
            if all(device is not seen for seen in unique):
                unique.append(device)
        return unique

    def connect(self) -> None:
        for device in self.devices:
            device.connect()

    def close(self) -> None:
        """Disconnect every device (errors ignored: closing must always finish), then stop the twins."""
        for device in self.devices:
            try:
                device.disconnect()
            except Exception:  # noqa: BLE001 - a broken device must not keep the others open
                pass
        for endpoint in self.endpoints:
            endpoint.stop()
        self.endpoints.clear()

    def __enter__(self) -> Lab:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def load_lab_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    config = load_toml(path or DEFAULT_CONFIG)
    unknown = sorted(set(config) - TOP_LEVEL_KEYS)
    if unknown:
        raise ConfigError(f"unknown top-level key(s) {unknown}; allowed: {sorted(TOP_LEVEL_KEYS)}")
    mode = config.get("mode", "sim")
    if mode not in ("sim", "hardware"):
        raise ConfigError(f"mode = {mode!r}: expected 'sim' or 'hardware'")
    config["mode"] = mode
    return config


def build_lab(config: Mapping[str, Any] | str | os.PathLike[str] | None = None, *,
              clock: Clock | None = None, seed: int | None = None, open_ports: bool = True,
              require_calibration: bool = True, sim_render_process: bool = False) -> Lab:
    """Build (not connect) the lab described by `config` (a table or a TOML path).

    The console builds with `open_ports=False` (each serial port is opened by the device's connect(),
    so an unplugged device is a device to reconnect, not a failed build) and `require_calibration=False`
    (a missing or unreadable calibration file leaves `rig` None and says why in `calibration_error`:
    the console must start so that its calibration page can make the file). `sim_render_process`: the
    simulated cameras render in a child process (drivers/sim/render/worker.py), as `mothership serve` asks."""
    table = dict(config) if isinstance(config, Mapping) else load_lab_config(config)
    mode = table.get("mode", "sim")
    platform = PlatformConfig.from_mapping(table.get("platform"))
    devices = _table(table, "devices", "devices")
    effector = EffectorConstants.from_mapping(load_toml(_table(table, "effector", "effector").get("file", "effector.toml")))
    motion_table = load_toml(_table(table, "motion", "motion").get("file", "motion.toml"))
    rotary = motion_table.get("rotary", {}) if isinstance(motion_table.get("rotary", {}), Mapping) else {}
    if platform.rotary and not (rotary.get("follow_stall") and rotary.get("conveyor_tracking", True)):
        raise ConfigError("platform.kind = 'rotary' needs [rotary] follow_stall = true and conveyor_tracking = true "
                          "in the motion file (the robot tracks the stall from the platform encoder); set them, "
                          "or kind = 'static'")
    calibration_file = _table(table, "calibration", "calibration").get("file", "calibration/sim_lab.yaml")
    rig: StereoRig | None = None
    calibration_error: str | None = None
    try:
        rig = load_stereo_rig(calibration_file)
    except ConfigError as error:  # names the file and what is wrong with it
        if require_calibration:
            raise
        calibration_error = f"calibration.file: {error}"

    endpoints: list[TwinEndpoint | InProcessEndpoint] = []
    twins: dict[str, Any] = {}
    world = None
    sim = _table(table, "sim", "sim") if mode == "sim" else {}
    if mode == "sim":
        unknown = sorted(set(sim) - {"clock_speed", "seed", "world_file"})
        if unknown:
            raise ConfigError(f"sim: unknown key(s) {unknown}; allowed: clock_speed, seed, world_file")
        clock = clock or RealTimeClock(float(sim.get("clock_speed", 1.0)))
        seed = int(sim.get("seed", 0)) if seed is None else seed
        world, twins = _build_sim_world(sim, clock=clock, seed=seed, effector=effector)
    else:
        clock = clock or RealTimeClock(1.0)

    link_clock = clock.link_clock()  # the drivers' timeouts and the links: host time unless virtual
    try:
        def port_for(key: str, device_table: Mapping[str, Any]) -> dict[str, Any]:
            values = dict(device_table)
            port = values.get("port", "")
            twin_name = twin_of_port(key, port, mode, twins)
            if twin_name is not None:
                # A virtual clock's twins answer in-process, in clock time; a real-time one's on a pty.
                endpoint = (InProcessEndpoint(twins[twin_name], link_clock, name=twin_name) if link_clock.is_virtual
                            else TwinEndpoint(twins[twin_name]))
                if hasattr(twins[twin_name], "attach_endpoint"):
                    twins[twin_name].attach_endpoint(endpoint)
                elif hasattr(twins[twin_name], "drop_hook"):
                    twins[twin_name].drop_hook = endpoint.drop_requested.set
                values["port"] = endpoint.start()
                endpoints.append(endpoint)
                if isinstance(endpoint, TwinEndpoint):
                    for name, floor_s in PTY_TWIN_TIMEOUT_FLOOR_S.get(str(values.get("type")), {}).items():
                        values[name] = max(float(values.get(name, 0.0)), floor_s)
            return values

        robot_table = port_for("robot", _table(devices, "robot", "devices.robot"))
        robot = config_from_table("robot", robot_table, where="devices.robot").build(clock=link_clock,
                                                                                     open_port=open_ports)
        linear = config_from_table("linear", port_for("linear", _table(devices, "linear", "devices.linear")),
                                   where="devices.linear").build(clock=link_clock, open_port=open_ports)
        servos = tuple(
            config_from_table("servo", port_for(key, _table(devices, key, f"devices.{key}")),
                              where=f"devices.{key}").build(clock=link_clock, open_port=open_ports)
            for key in SERVO_KEYS
        )
        stereo = _build_cameras(devices, world, clock, sim_render_process=sim_render_process)
        unknown_devices = sorted(set(devices) - {"robot", "linear", "cameras", *SERVO_KEYS, *CAMERA_KEYS})
        if unknown_devices:
            raise ConfigError(f"devices: unknown device(s) {unknown_devices}")
    except BaseException:
        for endpoint in endpoints:
            endpoint.stop()
        raise

    io = robot if isinstance(robot, DigitalIO) else None
    if io is None:
        raise ConfigError("devices.robot: this robot driver does not carry the digital I/O the lab needs")
    return Lab(mode=mode, config=dict(table), clock=clock, robot=robot, io=io, linear=linear,
               servos=servos, stereo=stereo, rig=rig, effector=effector, motion_table=motion_table,
               world=world, twins=twins, endpoints=endpoints, calibration_error=calibration_error,
               platform=platform)


def _build_sim_world(sim: Mapping[str, Any], *, clock: Clock, seed: int, effector: EffectorConstants):
    """The twins' physics, the twins, and the world that reads the physics."""
    from drivers.sim.effector_state import PhysicsJointState
    from drivers.sim.epos_twin import make_axis_twin
    from drivers.sim.linear_physics import LinearAxesPhysics, LinearPhysicsConfig
    from drivers.sim.linear_twin import GrblTwin
    from drivers.sim.robot_physics import RobotPhysics
    from drivers.sim.robot_twin import RobotTwin
    from drivers.sim.world_config import build_world

    robot_physics = RobotPhysics(seed=seed)
    robot_twin = RobotTwin(robot_physics, clock, seed=seed)
    linear_physics = LinearAxesPhysics(LinearPhysicsConfig(), seed=seed + 1)
    linear_twin = GrblTwin(linear_physics, clock, fault_seed=seed + 2)
    servo_twins = [make_axis_twin(index, seed + 3, clock) for index in range(4)]
    # The twins count from their home sensors; the world wants eq. 2.1's joint values.
    source = PhysicsJointState.from_constants(robot_physics, linear_physics, [twin.physics for twin in servo_twins],
                                              effector)
    world_file = sim.get("world_file", "world.toml")
    world_table = load_toml(resolve_config_path(world_file)).get("world")
    if world_table is None:
        raise ConfigError(f"sim.world_file = {world_file!r}: the file has no [world] table")
    world = build_world(world_table, clock=clock, effector=source, robot_io=robot_physics, constants=effector)
    # The controller's platform encoder reads the current cow's carousel (TRACK ON, docs/protocols/robot.md).
    robot_physics.attach_platform_encoder(world.platform_angle_rad)
    twins: dict[str, Any] = {"robot": robot_twin, "linear": linear_twin}
    twins.update({key: twin for key, twin in zip(SERVO_KEYS, servo_twins)})
    return world, twins


def twin_of_port(key: str, port: Any, mode: str, twin_names: Any) -> str | None:
    """The twin a device's `port = "twin:NAME"` names (None for a real port); ConfigError naming the key
    for a twin outside simulation or an unknown name. The lab factory's rule, shared with `doctor`."""
    if not (isinstance(port, str) and port.startswith("twin:")):
        return None
    twin = port.removeprefix("twin:")
    if mode != "sim":
        raise ConfigError(f"devices.{key}.port = {port!r}: twins exist only in simulation "
                          "(mode = 'sim'); give a real port such as /dev/ttyUSB0")
    if twin not in twin_names:
        raise ConfigError(f"devices.{key}.port = {port!r}: no twin named {twin!r}; choose one of {sorted(twin_names)}")
    return twin


def _build_cameras(devices: Mapping[str, Any], world: Any, clock: Clock | None = None, *,
                   sim_render_process: bool = False) -> Any:
    """`[devices.cameras]` (a pair: "sim" or "replay") or `[devices.camera_left]` + `[devices.camera_right]`."""
    if "cameras" in devices:
        if any(key in devices for key in CAMERA_KEYS):
            raise ConfigError("devices: give either [devices.cameras] (a stereo pair) or "
                              "[devices.camera_left] and [devices.camera_right], not both")
        table = _table(devices, "cameras", "devices.cameras")
        config = config_from_table("camera", table, where="devices.cameras")
        if table.get("type") == "sim":
            if world is None:
                raise ConfigError("devices.cameras.type = 'sim' needs mode = 'sim' (there is no simulated world)")
            return config.build(world=world, render_process=True) if sim_render_process else config.build(world=world)
        # a pair paced by time (a replay) takes the lab's clock, as the serial devices take theirs
        takes_clock = clock is not None and "clock" in inspect.signature(config.build).parameters
        pair = config.build(clock=clock) if takes_clock else config.build()
        if not hasattr(pair, "read_pair"):
            raise ConfigError(f"devices.cameras.type = {table.get('type')!r} is a single camera; use "
                              "[devices.camera_left] and [devices.camera_right] for two of those")
        return pair
    missing = [key for key in CAMERA_KEYS if key not in devices]
    if missing:
        raise ConfigError(f"devices: missing {missing}; give [devices.cameras] or both camera tables")
    left, right = (config_from_table("camera", _table(devices, key, f"devices.{key}"), where=f"devices.{key}").build()
                   for key in CAMERA_KEYS)
    return CameraPair(left, right)


class CameraPair:
    """Two independent cameras read one after the other (no shared trigger: ids may differ)."""

    def __init__(self, left: Camera, right: Camera) -> None:
        self.left, self.right = left, right

    def read_pair(self) -> tuple[Any, Any]:
        return self.left.read(), self.right.read()


def _table(parent: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    value = parent.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a table, got {value!r:.60}")
    return dict(value)


def replace_config(config: Mapping[str, Any], **sections: Any) -> dict[str, Any]:
    """A copy of `config` with top-level sections replaced (for tests and experiments)."""
    copy = {key: (dict(value) if isinstance(value, Mapping) else value) for key, value in config.items()}
    copy.update(sections)
    return copy


__all__ = ["Lab", "build_lab", "load_lab_config", "replace_config", "twin_of_port"]
