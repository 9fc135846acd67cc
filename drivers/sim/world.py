"""The simulated lab's ground truth: teats, effector and cups, cameras, checkerboard, Microscribe.

Everything that moves is a function of clock time (the teat rig and the cow, the twins' physics
through an `EffectorStateSource`), so the world has no thread: whoever needs the world at time t
(a simulated camera, the server) calls `update(t_s)` / `state(t_s)`. The one thing with memory is
the cups (drivers/sim/cup_physics.py): whether a cup is pulled on depends on the path the
effector took. `update` therefore samples the effector's path between the previous update and
t_s adaptively — an interval is halved while any cup opening or teat tip moves more than
`max_step_mm` (default 2 mm) across it, while a pad switches inside it (down to 1 ms), or while it is
longer than 0.25 s — and the cup rule interpolates the tip-height crossing inside each sample,
so an attach or a miss does not depend on how often cameras happen to render.

What the cameras see (`scene`): the lab — the rig's aluminium teats with their 2 mm holes, or a cow
drawn the same way under a dark udder — or, for a cow brought in with `new_cow(seed, scene="parlour")`
(or `[world] scene = "parlour"`), the parlour scene (drivers/sim/parlour_cow.py): skin-toned teats
with rounded ends and no hole under an udder, legs, tail, her own light and exposure. There each
tip's truth is the lowest point of the teat's rounded end, and the teats' length, width and tilt are
the parlour's drawing of her (the herd places the tips).

Cameras: the TRUE stereo model (intrinsics, distortion, om/T — thesis Table 3.1) is part of the
world; the left camera's pose is either fixed on the floor (T_robot_camera) or carried by the
effector (T_robot_flange(t) @ T_flange_camera, thesis §3.2.1 / §5.4). What the rest of the
software believes is whatever calibration it was given.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.camera import CameraModel
from core.effector import EffectorConstants, cup_positions_robot
from core.frames import invert_transform, transform_points
from core.stereo_rig import StereoRig
from core.validation import as_array, as_transform
from drivers.camera import Frame
from drivers.sim.clock import SimClock
from drivers.sim.cup_physics import CupPhysics, CupReport
from drivers.sim.effector_state import EffectorStateSource, JointState
from drivers.sim.herd import Cow, CowMovement, Herd
from drivers.sim.microscribe import Microscribe
from drivers.sim.parlour_cow import ParlourCow, draw_parlour_cow, stall_pose
from drivers.sim.render.marker import MarkerMount
from drivers.sim.render.primitives import GlintPatch
from drivers.sim.render.renderer import Lighting, Scene
from drivers.sim.scene import (
    LabLayout,
    checkerboard_corners_board,
    checkerboard_primitive,
    cup_stand_primitives,
    distractor_primitives,
    effector_primitives,
    lab_primitives,
    plate_primitive,
    rod_primitives,
    teat_primitives,
)
from drivers.sim.teat_rig import TeatGeometry, TeatRig

SCENES = ("lab", "parlour")  # how a cow is drawn: as in the lab, or the parlour scene (parlour_cow.py)
MIN_SAMPLE_S = 1e-3
MAX_SAMPLE_S = 0.25



# A new cow on a turning carousel comes in from this far upstream of her stall's origin (mm of arc):
# the floor cameras see a typical stall from ~85 mm upstream (server/bench/bench_rotary.py).
ARRIVE_UPSTREAM_MM = 100.0

@dataclass(frozen=True, eq=False)
class CameraMount:
    """kind "floor": T is T_robot_camera (left camera). kind "effector": T is T_flange_camera."""

    kind: str
    T: NDArray[np.float64]

    def __post_init__(self) -> None:
        if self.kind not in ("floor", "effector"):
            raise ValueError(f"kind: expected 'floor' or 'effector', got {self.kind!r}")
        object.__setattr__(self, "T", as_transform("T", self.T))


@dataclass(frozen=True)
class Checkerboard:
    """The calibration target (§3.2.2: 8×8 squares, 81 corners counting the outer ones)."""

    square_mm: float = 30.0
    squares: tuple[int, int] = (8, 8)
    margin_mm: float = 25.0

    @property
    def inner_corners(self) -> tuple[int, int]:
        """Pattern size as OpenCV's findChessboardCorners wants it (inner corners per row, per column)."""
        return self.squares[0] - 1, self.squares[1] - 1


@dataclass(frozen=True)
class RenderSettings:
    glint_probability: float = 0.15
    lighting: Lighting = field(default_factory=Lighting)


@dataclass(frozen=True, eq=False)
class WorldState:
    t_s: float
    teats: TeatGeometry
    joints: JointState | None
    cups: list[CupReport]
    T_robot_camera_left: NDArray[np.float64]
    T_robot_camera_right: NDArray[np.float64]
    T_robot_board: NDArray[np.float64] | None
    cow_moving: bool


class World:
    """Ground truth of the simulated lab. Thread-safe: cameras and the server call it from threads."""

    def __init__(self, *, true_rig: StereoRig, clock: SimClock, rig: TeatRig, mount: CameraMount,
                 effector: EffectorStateSource | None = None, constants: EffectorConstants | None = None,
                 cups: CupPhysics | None = None, robot_io: Any = None, microscribe: Microscribe | None = None,
                 herd: Herd | None = None, layout: LabLayout | None = None, checkerboard: Checkerboard | None = None,
                 render: RenderSettings | None = None, seed: int = 0, max_step_mm: float = 2.0,
                 marker: MarkerMount | None = None, scene: str = "lab") -> None:
        if effector is not None and constants is None:
            raise ValueError("constants: an effector source needs the effector's kinematic constants")
        # the scene a cow is drawn in unless new_cow says otherwise ("lab" or "parlour"; the rig is the lab's)
        self.default_scene = _check_scene(scene)
        self._parlour: tuple[Cow, ParlourCow] | None = None  # the parlour look of that cow
        self._parlour_rig: tuple | None = None  # (rig key, her look, its primitives) last drawn
        self.true_rig = true_rig
        self.clock = clock
        self.rig = rig
        self.mount = mount
        self.effector = effector
        self.constants = constants
        self.cups = cups
        self.robot_io = robot_io
        self.microscribe = microscribe
        self.herd = herd or Herd(seed)
        self.layout = layout or LabLayout()
        self.checkerboard = checkerboard or Checkerboard()
        self.render_settings = render or RenderSettings()
        # The calibration marker on the effector (drivers/sim/render/marker.py): drawn in every
        # rendered frame when enabled and the world has an effector to carry it.
        self.marker = marker if marker is not None else MarkerMount()
        self.seed = int(seed)
        self.max_step_mm = float(max_step_mm)
        self.cow: Cow | None = None
        self._T_robot_board: NDArray[np.float64] | None = None
        self._board_version = 0
        self._lock = threading.RLock()
        self._t_last: float | None = None
        self._pads_last: NDArray[np.bool_] | None = None  # the pads as the last update ended (see _advance)
        self._pads_override: NDArray[np.bool_] | None = None
        self._cow_moving = False
        self._lab = lab_primitives(self.layout, seed=self.seed)
        self._distractor = distractor_primitives(self.layout)
        stand = None if cups is None else tuple(np.round(cups.stand_openings_mm, 3).ravel())
        self._lab_key = ("lab", self.layout, self.seed, stand)
        if cups is not None:
            self._lab += cup_stand_primitives(cups.stand_openings_mm, cup_length_mm=cups.cup_length_mm,
                                              floor_z_mm=self.layout.floor_z_mm)

    # --- the teats ----------------------------------------------------------------------------

    @property
    def mode(self) -> str:
        return "cow" if self.cow is not None else "rig"

    def teat_geometry(self, t_s: float) -> TeatGeometry:
        cow = self.cow
        return cow.geometry_at(t_s) if cow is not None else self.rig.geometry()

    def true_tips_robot(self, t_s: float | None = None) -> NDArray[np.float64]:
        """(4, 3) true teat-tip positions in the robot frame, mm: the centres of the tip holes, or in
        the parlour scene the lowest points of the teats' rounded ends."""
        return self.teat_geometry(self._t(t_s)).tips_mm.copy()

    def set_teats(self, tips_mm: ArrayLike, axes: ArrayLike | None = None) -> None:
        """Set the rig's teats on their universal joints (and use the rig, not a cow)."""
        with self._lock:
            self.rig.set_teats(tips_mm, axes)
            self.cow = None

    def set_slider_mm(self, reading_mm: float) -> int:
        with self._lock:
            self.cow = None
            return self.rig.set_slider_mm(reading_mm)

    def new_cow(self, seed: int, scene: str | None = None, *, upstream_mm: float | None = None) -> Cow:
        """Bring in cow number `seed` of the herd (cow mode), drawn in `scene` ("lab" or "parlour";
        default: `default_scene`). The same seed is the same cow; in the parlour her teats' lengths,
        widths and tilts are the parlour's drawing of her (drivers/sim/parlour_cow.py), tips the herd's.
        upstream_mm: on a turning carousel, her stall is that far (mm of arc) before its origin now,
        coming in (the console's sim API gives ARRIVE_UPSTREAM_MM by default); None keeps the herd's
        carousel timing (a bench sets it); on a standing stall it is refused."""
        kind = self.default_scene if scene is None else _check_scene(scene)
        with self._lock:
            cow = self.herd.cow(int(seed))
            if upstream_mm is not None and cow.carousel.stall_speed_mm_s > 0.0:
                cow.carousel = cow.carousel.arriving(float(upstream_mm), self.clock.now_s())
            elif upstream_mm is not None:
                raise ValueError("upstream_mm: the stall stands still (world.cow carousel_radius_mm or "
                                 "carousel_omega_rad_s is 0): there is no upstream")
            if kind == "parlour":
                look = draw_parlour_cow(self.herd.seed, cow)
                cow.udder = look.udder
                self._parlour = (cow, look)
            self.cow = cow
            return cow

    @property
    def scene_kind(self) -> str:
        """What the cameras show now: "parlour" with a cow brought in for the parlour scene, else "lab"."""
        return "parlour" if self.parlour_cow is not None else "lab"

    @property
    def parlour_cow(self) -> ParlourCow | None:
        """How the parlour scene draws the cow in the stall (None: no cow, or one drawn as in the lab)."""
        cow, entry = self.cow, self._parlour
        return entry[1] if cow is not None and entry is not None and entry[0] is cow else None

    def move_cow(self, kind: str, displacement_mm: ArrayLike, duration_s: float, t_s: float | None = None) -> CowMovement:
        """The cow in the stall makes a sudden movement (a step or a kick) starting at `t_s` (now): her
        teats move with it and the cow-movement sensor reports it while it lasts."""
        with self._lock:
            if self.cow is None:
                raise ValueError("no cow in the stall (the teat rig is in use): bring a cow in first")
            movement = CowMovement(self._t(t_s), kind, tuple(float(v) for v in as_array(
                "displacement_mm", displacement_mm, (3,))), float(duration_s))
            self.cow.movements = [*self.cow.movements, movement]
            return movement

    def use_rig(self) -> None:
        with self._lock:
            self.cow = None

    def platform_angle_rad(self, t_s: float) -> float:
        """The rotary platform's encoder: the current cow's carousel angle at t_s (0 with no cow: the
        rig stands still). The cow is read each time, so a new cow's carousel is what it reads — a
        cow replaced while the robot tracks makes the reading jump (the controller faults ENCODER
        on a large jump), so TRACK OFF before bringing in the next cow."""
        cow = self.cow
        return 0.0 if cow is None else float(cow.carousel.angle_rad(t_s))

    def platform_centre_robot_mm(self) -> NDArray[np.float64] | None:
        """(3,) the current cow's carousel axis in the robot frame (the centre for TRACK ON: the teats
        turn about it, herd.Cow.geometry_at), None with no cow or a still stall."""
        cow = self.cow
        if cow is None or cow.carousel.radius_mm <= 0.0:
            return None
        return cow.stall_origin_robot_mm + np.array([cow.carousel.radius_mm, 0.0, 0.0])

    def probe_tips(self, t_s: float | None = None) -> NDArray[np.float64]:
        """(4, 3) what the Microscribe reads with its tip in each teat's hole, in the ROBOT frame
        (its frame translated back; Table 6.2/6.3 noise and the tip's play in the hole)."""
        if self.microscribe is None:
            raise ValueError("this world has no Microscribe; give one (world.microscribe in config)")
        return self.microscribe.measure_robot(self.true_tips_robot(t_s), in_hole=True)

    # --- calibration target -------------------------------------------------------------------

    @property
    def draws_marker(self) -> bool:
        """Whether the rendered frames show the calibration marker (enabled, and an effector carries it)."""
        return self.marker.enabled and self.effector is not None and self.constants is not None

    def true_marker_robot(self, t_s: float | None = None) -> NDArray[np.float64]:
        """(3,) the marker dot's centre on the TRUE flange at t_s, robot frame (ground truth, tests only)."""
        if self.effector is None:
            raise ValueError("this world has no effector to carry the calibration marker; give an effector source")
        return self.marker.position_robot(self.effector.joint_state(self._t(t_s)).T_robot_flange)

    def place_checkerboard(self, T_robot_board: ArrayLike | None) -> None:
        """Hold the checkerboard at a pose (board frame: x, y along the squares, z its normal), or remove it."""
        with self._lock:
            self._T_robot_board = None if T_robot_board is None else as_transform("T_robot_board", T_robot_board)
            self._board_version += 1

    def checkerboard_corners_robot(self) -> NDArray[np.float64]:
        """(49, 3) true inner corners of the placed board in the robot frame (OpenCV's order)."""
        if self._T_robot_board is None:
            raise ValueError("no checkerboard is placed; call place_checkerboard(T_robot_board) first")
        b = self.checkerboard
        return transform_points(self._T_robot_board, checkerboard_corners_board(b.square_mm, b.squares))

    # --- cameras ------------------------------------------------------------------------------

    def camera_poses(self, t_s: float | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(T_robot_camera_left, T_robot_camera_right) true poses at t_s."""
        t = self._t(t_s)
        if self.mount.kind == "floor":
            T_left = self.mount.T
        else:
            if self.effector is None:
                raise ValueError("the cameras are mounted on the effector but the world has no effector source")
            T_left = self.effector.joint_state(t).T_robot_flange @ self.mount.T
        return T_left, T_left @ self.true_rig.T_left_right

    def true_stereo_rig(self, t_s: float | None = None) -> StereoRig:
        """The TRUE rig with its true T_robot_camera at t_s: a perfect calibration, for a console that
        should start calibrated (save it with drivers.calibration_files.save_stereo_rig)."""
        return self.true_rig.with_T_robot_camera(self.camera_poses(t_s)[0])

    def camera_model(self, side: str) -> CameraModel:
        if side not in ("left", "right"):
            raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
        return self.true_rig.left if side == "left" else self.true_rig.right

    def true_pixels(self, frame_or_t: Frame | float | None = None) -> dict[str, NDArray[np.float64]]:
        """{"left": (4, 2), "right": (4, 2)} true pixels of the four tips (through the true distorted
        model) at the frame's instant. A tip behind a camera is NaN there."""
        t = frame_or_t.timestamp_s if isinstance(frame_or_t, Frame) else self._t(frame_or_t)
        tips = self.true_tips_robot(t)
        out = {}
        for side, T in zip(("left", "right"), self.camera_poses(t)):
            points = transform_points(invert_transform(T), tips)
            pixels = np.full((4, 2), np.nan)
            front = points[:, 2] > 0.0
            if np.any(front):
                pixels[front] = self.camera_model(side).project(points[front])
            out[side] = pixels
        return out

    # --- time ---------------------------------------------------------------------------------

    def state(self, t_s: float | None = None) -> WorldState:
        return self.update(self._t(t_s))

    def update(self, t_s: float) -> WorldState:
        """Bring the cups' history up to t_s (sampling the path since the last update) and report."""
        with self._lock:
            t_s = float(t_s)
            t_prev = t_s if self._t_last is None else min(self._t_last, t_s)
            if self._t_last is None:
                self._t_last = t_s
                self._step_cups(t_s)
            elif t_s > self._t_last:
                self._advance(self._t_last, t_s)
                self._t_last = t_s
            self._update_cow_input(t_prev, t_s)
            joints = self.effector.joint_state(t_s) if self.effector is not None else None
            T_left, T_right = self.camera_poses(t_s)
            cups = self.cups.reports() if self.cups is not None else []
            return WorldState(t_s, self.teat_geometry(t_s), joints, cups, T_left, T_right, self._T_robot_board,
                              self._cow_moving)

    def _advance(self, t0: float, t1: float) -> None:
        if self.cups is None or self.effector is None:
            return
        # The pads are live outputs (the I/O twin's current state), not a function of time: read them
        # ONCE per update, with the sample at t1. Every earlier sample of this update uses the state
        # the previous update ended with, so a pad that switches while this update samples is taken
        # to switch at the end of the interval (refined down to MIN_SAMPLE_S by the split rule),
        # never before samples that come earlier in time (a held cup marked dropped below the teat).
        end = self._sample(t1)
        before = end[1] if self._pads_last is None else self._pads_last
        self._pads_override = before
        try:
            a = self._sample(t0)
            stack = [(t0, a, t1, end)]
            self._advance_samples(stack)
        finally:
            self._pads_override = None
        self._pads_last = end[1].copy()

    def _advance_samples(self, stack: list) -> None:
        # depth-first, earliest half first, so samples are stepped in time order
        while stack:
            ta, sa, tb, sb = stack.pop()
            if self._needs_split(ta, sa, tb, sb):
                tm = 0.5 * (ta + tb)
                sm = self._sample(tm)
                stack.append((tm, sm, tb, sb))
                stack.append((ta, sa, tm, sm))
                continue
            self._apply(sb)

    def _sample(self, t: float) -> tuple[NDArray, NDArray, TeatGeometry]:
        js = self.effector.joint_state(t)
        openings = cup_positions_robot(self.constants, js.T_robot_flange, js.x_L_mm, js.theta_rad)
        pads = js.pads_on if self._pads_override is None else self._pads_override
        return openings, pads, self.teat_geometry(t)

    def _needs_split(self, ta: float, sa: tuple, tb: float, sb: tuple) -> bool:
        dt = tb - ta
        if dt <= MIN_SAMPLE_S:
            return False
        if dt > MAX_SAMPLE_S or np.any(sa[1] != sb[1]):
            return True
        moved = max(float(np.max(np.abs(sa[0] - sb[0]))), float(np.max(np.abs(sa[2].tips_mm - sb[2].tips_mm))))
        return moved > self.max_step_mm

    def _apply(self, sample: tuple) -> None:
        openings, pads, teats = sample
        self.cups.step(openings, pads, teats)

    def _step_cups(self, t: float) -> None:
        if self.cups is not None and self.effector is not None:
            sample = self._sample(t)
            self._pads_last = np.array(sample[1], bool)
            self._apply(sample)

    def _update_cow_input(self, t_prev: float, t_s: float) -> None:
        """The cow-movement sensor: on if a sudden movement lasted at any time since the last update
        (a 0.3 s step between two updates 1 s apart is reported once, not missed)."""
        if self.cow is None:
            moving = False
        elif self._cow_moving and not self.cow.moving_at(t_s):
            moving = self.cow.moving_at(t_s)  # it was reported; now it is over
        else:
            moving = self.cow.moving_between(t_prev, t_s)
        if moving != self._cow_moving:
            self._cow_moving = moving
            setter: Callable[[str, bool], None] | None = getattr(self.robot_io, "set_input", None)
            if setter is not None:
                setter("cow_movement", moving)

    def _t(self, t_s: float | None) -> float:
        return self.clock.now_s() if t_s is None else float(t_s)

    # --- what the cameras see -----------------------------------------------------------------

    def scene(self, t_s: float, frame_id: int) -> Scene:
        """Render primitives for the instant of frame `frame_id` (the glints are drawn per frame)."""
        state = self.update(t_s)
        teats = state.teats
        rng = np.random.default_rng([self.seed, 7919, int(frame_id)])
        dynamic: list = []
        p = self.render_settings.glint_probability
        for i in range(4):
            if rng.random() < p:
                dynamic.append(GlintPatch(teats.tips_mm[i], teats.axes[i], teats.hole_diameter_mm / 2.0,
                                          float(rng.uniform(-np.pi, np.pi))))
        parlour = self.parlour_cow
        look = None
        if parlour is not None:
            rig_key, rig, dynamic, look = self._parlour_layers(parlour, teats, t_s)
        elif self.cow is None:
            rig_key = ("rig", self.rig.version, self.rig.slider_mm)
            plate = self.rig.plate_centre_mm()
            rig = (teat_primitives(teats) + rod_primitives(teats, float(plate[2]))
                   + [plate_primitive(plate, self.rig.plate_size_mm)])
        else:
            # The udder is drawn at the cow's mean place (re-cast when that moves 5 mm or more);
            # the teats sway under it every frame.
            mean = self.cow.stall_origin_robot_mm + self.cow.movement_mm(t_s)
            key = tuple(np.round(mean / 5.0).astype(int))
            rig_key = ("cow", self.cow.seed, key, round(self.cow.carousel.angle_rad(t_s), 2))
            udder = self.cow.geometry_at(t_s)
            roots = udder.tips_mm + udder.axes * udder.lengths_mm[:, None]
            centre = roots.mean(axis=0)
            centre[2] = roots[:, 2].max() - 5.0
            size = (np.ptp(roots[:, 0]) + 160.0, np.ptp(roots[:, 1]) + 120.0, 140.0)
            rig = [plate_primitive(centre, size, albedo=0.3, name="udder")]
            dynamic = teat_primitives(teats, metal=False) + dynamic
        if self.effector is not None and state.joints is not None and self.constants is not None:
            dynamic += effector_primitives(state.joints.T_robot_flange, state.cups,
                                           cup_radius_mm=self.constants.cup_radius_mm,
                                           cup_rim_height_mm=self.constants.cup_rim_height_mm,
                                           cup_length_mm=self.cups.cup_length_mm if self.cups else 150.0,
                                           chassis_half_width_mm=self.constants.chassis_half_width_mm)
            if self.marker.enabled:
                dynamic.append(self.marker.primitive(state.joints.T_robot_flange))
        if state.T_robot_board is not None:
            b = self.checkerboard
            dynamic.append(checkerboard_primitive(state.T_robot_board, square_mm=b.square_mm, squares=b.squares,
                                                  margin_mm=b.margin_mm, focal_px=float(self.true_rig.left.fc.mean())))
        rig = rig + self._distractor
        return Scene(self._lab_key, self._lab, rig_key, rig, dynamic, self.render_settings.lighting,
                     kind="parlour" if parlour is not None else "lab", look=look)

    def _parlour_layers(self, parlour: ParlourCow, teats: TeatGeometry, t_s: float) -> tuple:
        """(rig_key, rig, dynamic, look) of the parlour scene: her udder, legs and tail at her mean
        place (re-cast when that moves 5 mm, as the lab's udder), her teats swaying every frame, no
        glints (no hole), and the teats' motion during the exposure smeared."""
        cow = self.cow
        mean = cow.stall_origin_robot_mm + cow.movement_mm(t_s)
        angle = round(cow.carousel.angle_rad(t_s), 2)
        key = ("parlour", cow.seed, tuple(np.round(mean / 5.0).astype(int)), angle)
        lamp = cow.stall_origin_robot_mm + parlour.lamp_offset_mm
        kept = self._parlour_rig
        if kept is None or kept[0] != key or kept[1] is not parlour:
            kept = (key, parlour, parlour.static_primitives(stall_pose(cow, t_s), lamp))
            self._parlour_rig = kept
        half = parlour.exposure_s / 2.0
        shift = cow.geometry_at(t_s + half).tips_mm - cow.geometry_at(t_s - half).tips_mm
        return key, kept[2], parlour.teat_primitives(teats, lamp), parlour.look(teats, shift)


def _check_scene(scene: str) -> str:
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
    return scene


def checkerboard_pose_in_view(T_robot_camera: ArrayLike, distance_mm: float, board: Checkerboard, *,
                              tilt_deg: tuple[float, float] = (0.0, 0.0), offset_mm: tuple[float, float] = (0.0, 0.0)
                              ) -> NDArray[np.float64]:
    """T_robot_board holding the board's centre on a camera's optical axis at `distance_mm` (shifted
    by offset_mm in the camera's x, y), squares along the image axes, tilted about camera x then y."""
    from core.frames import make_transform, rotation_x, rotation_y

    R = rotation_y(np.radians(tilt_deg[1])) @ rotation_x(np.radians(tilt_deg[0]))
    centre_board = np.array([board.squares[0] * board.square_mm / 2.0, board.squares[1] * board.square_mm / 2.0, 0.0])
    centre_cam = np.array([offset_mm[0], offset_mm[1], float(distance_mm)])
    T_camera_board = make_transform(R, centre_cam - R @ centre_board)
    return as_transform("T_robot_camera", T_robot_camera) @ T_camera_board
