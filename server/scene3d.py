"""The viser 3D view of the lab: robot, effector, cups, teats, cameras, stand and plan (issue 6).

`Scene3D(lab, host=..., port=...)` owns one `viser.ViserServer` on its own port. The server calls
`update(state)` (≥ 10 Hz while a job runs) with what the devices report, so the effector drawn is
the *actual* one, not the plan: the robot driver's T_robot_flange, the linear axes' and servos'
drive positions → `core.effector.joints_from_actuators` → the arm chains of eq. 2.1.

Units: the viser scene is in METRES (viser's grid, camera and orbit controls expect metres); every
input here is in mm (Mothership's unit) and is divided by 1000 on the way in. The scene's world
frame is the robot frame (x forward toward the cow, y left, z up).

The effector is a kinematic tree of scene nodes, so one update moves only poses:
    /robot/flange                    T_robot_flange (from the robot driver)
    /robot/flange/arm{n}             revolute axis of arm n at (x_On + s_n·x_Ln, y_On, rim), Rot(z, θ_n)
    /robot/flange/arm{n}/cup         the cup on its pad, h_n along the link (eq. 2.1's Trans(h_n, 0, 0))
Cups that have left their pads (attached to a teat, dropped — the simulated world knows) are drawn
separately in the robot frame at the opening the world reports.

`update(state)` takes a mapping; every key is optional and a missing key leaves that part as it was:
    T_robot_flange   (4, 4) mm            or  robot: {T_robot_flange | pose: (4, 4)}
    linear_mm        (4,) drive positions or  effector: {linear_mm, servo_rad} (or x_L_mm, theta_rad joints)
    servo_rad        (4,) drive angles
    teats            [{robot_mm: (3,), sigma_mm: scalar | (3,) | (3, 3) covariance}, ...] (estimates)
                     or teats_robot_mm (4, 3) + teats_sigma_mm
    true_tips_mm     (4, 3) (simulation; read from lab.world when absent and the lab is simulated)
    cups             [{state: "held"|"attached"|"dropped"|"on_stand", opening_mm: (3,)}, ...]
    path_mm          (N, 3) planned toolplate path (polyline); or plan: {path_mm: ...}
`state_from_lab(lab)` builds such a mapping by asking the drivers themselves. A core.planning Plan
is drawn with `set_plan(plan)` (its robot moves' waypoints and targets, in time order).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.effector import EffectorConstants, cup_positions_flange, folded_joints, joints_from_actuators
from server.latest_call import LatestCall

__all__ = ["Scene3D", "state_from_lab", "plan_path_mm", "MM"]

MM = 1e-3  # metres per millimetre: every position goes into the scene through this

_CUP_LENGTH_MM = 150.0
_COLOURS = {
    "base": (60, 60, 60),
    "chassis": (120, 130, 150),
    "rail": (90, 90, 110),
    "link": (200, 140, 40),
    "cup_held": (70, 120, 220),
    "cup_attached": (40, 180, 80),
    "cup_dropped": (220, 50, 50),
    "cup_on_stand": (150, 150, 170),
    "estimate": (250, 120, 20),
    "truth": (20, 200, 200),
    "camera_left": (200, 40, 40),
    "camera_right": (40, 40, 200),
    "stand": (110, 90, 70),
    "path": (230, 30, 200),
}
_CUP_STATE_COLOUR = {"held": "cup_held", "attached": "cup_attached", "dropped": "cup_dropped",
                     "on_stand": "cup_on_stand"}


def _wxyz(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3)."""
    import viser.transforms as vtf

    return np.asarray(vtf.SO3.from_matrix(np.asarray(R, dtype=float)).wxyz, dtype=float)


def _z_rotation_wxyz(theta_rad: float) -> NDArray[np.float64]:
    return np.array([math.cos(theta_rad / 2.0), 0.0, 0.0, math.sin(theta_rad / 2.0)])


def _finite(name: str, value: Any, shape: tuple[int, ...]) -> NDArray[np.float64] | None:
    """value as a finite float array of `shape`, or None (a bad field is skipped, never drawn)."""
    if value is None:
        return None
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if array.shape != shape or not np.all(np.isfinite(array)):
        return None
    return array


def _get(mapping: Mapping[str, Any], *paths: str) -> Any:
    """The first present value among dotted key paths ("robot.pose")."""
    for path in paths:
        node: Any = mapping
        for key in path.split("."):
            if isinstance(node, Mapping) and key in node:
                node = node[key]
            else:
                node = None
                break
        if node is not None:
            return node
    return None


def _sigma_ellipsoid(sigma: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """(scale (3,) mm, wxyz (4,)) of the 1σ ellipsoid for σ given as a scalar, (3,) or a (3, 3) covariance."""
    if sigma is None:
        return None
    try:
        s = np.asarray(sigma, dtype=float)
    except (TypeError, ValueError):
        return None
    if not np.all(np.isfinite(s)):
        return None
    if s.shape == ():
        return np.full(3, abs(float(s))), np.array([1.0, 0.0, 0.0, 0.0])
    if s.shape == (3,):
        return np.abs(s), np.array([1.0, 0.0, 0.0, 0.0])
    if s.shape == (3, 3):
        values, vectors = np.linalg.eigh(0.5 * (s + s.T))
        if np.any(values < 0):
            return None
        if np.linalg.det(vectors) < 0:
            vectors[:, 0] = -vectors[:, 0]
        return np.sqrt(values), _wxyz(vectors)
    return None


def plan_path_mm(plan: Any) -> NDArray[np.float64]:
    """(N, 3) mm: the toolplate path of a core.planning Plan — its initial pose, then every robot
    move's waypoints and target in the order the moves start. (0, 3) if it has no robot move."""
    points: list[NDArray[np.float64]] = []
    initial = getattr(getattr(plan, "initial", None), "T_robot_flange", None)
    if initial is not None:
        points.append(np.asarray(initial, dtype=float)[:3, 3])
    steps = sorted(getattr(plan, "steps", ()), key=lambda step: float(getattr(step, "start_s", 0.0)))
    for step in steps:
        action = getattr(step, "action", None)
        target = getattr(action, "T_robot_flange", None)
        if target is None or not hasattr(action, "speed"):  # robot moves only
            continue
        for waypoint in getattr(action, "waypoints", ()) or ():
            waypoint = np.asarray(waypoint, dtype=float)
            points.append(waypoint[:3, 3] if waypoint.shape == (4, 4) else waypoint.reshape(-1)[:3])
        points.append(np.asarray(target, dtype=float)[:3, 3])
    return np.array(points, dtype=float).reshape(-1, 3)


def state_from_lab(lab: Any) -> dict[str, Any]:
    """The device state `update` draws, read from the lab's drivers (robot pose, drive positions)
    and, in simulation, the world's cups and true teats. A device that does not answer is left out."""
    state: dict[str, Any] = {}
    try:
        state["T_robot_flange"] = np.asarray(lab.robot.pose(), dtype=float)
    except Exception:  # noqa: BLE001 - a silent device leaves its part of the scene as it was
        pass
    try:
        state["linear_mm"] = np.asarray(lab.linear.positions_mm(), dtype=float)
    except Exception:  # noqa: BLE001
        pass
    try:
        state["servo_rad"] = np.array([servo.angle_rad() for servo in lab.servos], dtype=float)
    except Exception:  # noqa: BLE001
        pass
    world = getattr(lab, "world", None)
    if world is not None:
        cups = getattr(world, "cups", None)
        if cups is not None:
            state["cups"] = [{"state": str(getattr(r.state, "value", r.state)), "opening_mm": list(r.opening_mm)}
                             for r in cups.reports()]
    return state


class Scene3D:
    """The 3D view of one lab, served by viser on its own port (see the module docstring)."""

    def __init__(self, lab: Any, *, host: str = "127.0.0.1", port: int = 8080) -> None:
        self.lab = lab
        self.host = host
        self.requested_port = int(port)
        self.constants: EffectorConstants = lab.effector
        self._server: Any = None
        self._lock = threading.Lock()
        self._arms: list[Any] = []
        self._cups_on_pads: list[Any] = []
        self._loose_cups: list[Any] = []
        self._estimates: list[tuple[Any, Any]] = []
        self._truth: list[Any] = []
        self._flange: Any = None
        self._path: Any = None
        self._path_key: tuple | None = None
        self._cup_length_mm = _CUP_LENGTH_MM
        # post_teat_estimates: drawn off the caller's thread, at most 10 times a second (the tracker has ~15)
        self._later = LatestCall("scene3d-estimates", min_interval_s=0.1)
        world = getattr(lab, "world", None)
        cups = getattr(world, "cups", None) if world is not None else None
        if cups is not None:
            self._cup_length_mm = float(getattr(cups, "cup_length_mm", _CUP_LENGTH_MM))

    # --- lifecycle ------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The port viser listens on (it may move off the requested one if that is taken)."""
        return int(self._server.get_port()) if self._server is not None else self.requested_port

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def is_running(self) -> bool:
        return self._server is not None

    def start(self) -> None:
        """Start the viser server and draw the static parts (base, cameras, stand, effector at home)."""
        if self._server is not None:
            return
        import viser

        server = viser.ViserServer(host=self.host, port=self.requested_port, label="Mothership", verbose=False)
        self._server = server
        try:
            server.scene.set_up_direction("+z")
            self._draw_static(server.scene)
            self._draw_effector(server.scene)
            self._draw_teats(server.scene)
            server.initial_camera.position = (0.3, 1.6, 1.4)
            server.initial_camera.look_at = (1.4, 0.0, 0.5)
            x_L, theta = folded_joints(self.constants)
            self._pose_arms(x_L, theta)
            self._show_truth()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        self._later.close()
        server, self._server = self._server, None
        if server is not None:
            server.stop()

    def __enter__(self) -> Scene3D:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # --- updates --------------------------------------------------------------------------------

    def update(self, state: Mapping[str, Any] | None = None) -> None:
        """Redraw the moving parts from `state` (module docstring); None reads the lab's drivers."""
        if self._server is None:
            return
        if state is None:
            state = state_from_lab(self.lab)
        with self._lock:
            self._update_effector(state)
            self._update_cups(state)
            self._update_estimates(state)
            self._show_truth(_get(state, "true_tips_mm", "sim.true_tips_mm"))
            path = _get(state, "path_mm", "plan.path_mm", "plan.path")
            if path is not None:
                self.set_path(path)

    def set_path(self, points_mm: ArrayLike | None) -> None:
        """Draw the planned toolplate path (N, 3) mm as a polyline; None or fewer than 2 points hides it."""
        if self._server is None:
            return
        points = None
        if points_mm is not None:
            try:
                points = np.asarray(points_mm, dtype=float)
            except (TypeError, ValueError):
                points = None
        if points is None or points.ndim != 2 or points.shape[0] < 2 or points.shape[1] != 3 \
                or not np.all(np.isfinite(points)):
            if self._path is not None:
                self._path.visible = False
            self._path_key = None
            return
        key = tuple(np.round(points, 3).ravel())
        if key == self._path_key:
            return
        self._path_key = key
        segments = np.stack([points[:-1], points[1:]], axis=1) * MM
        if self._path is not None:
            self._path.remove()
        self._path = self._server.scene.add_line_segments("/robot/path", segments, _COLOURS["path"],
                                                          thickness=3.0, thickness_units="screen")

    def set_plan(self, plan: Any) -> None:
        """Draw a core.planning Plan's toolplate path (see `plan_path_mm`); None hides it."""
        self.set_path(None if plan is None else plan_path_mm(plan))

    def set_teat_estimates(self, robot_mm: ArrayLike | None, sigma_mm: Any = None) -> None:
        """Estimates (4, 3) mm with 1σ per teat (sequence of scalars, (3,) or (3, 3)); None hides them."""
        teats = None
        if robot_mm is not None:
            points = _finite("robot_mm", robot_mm, (4, 3))
            if points is not None:
                sigmas = list(sigma_mm) if isinstance(sigma_mm, (list, tuple, np.ndarray)) and len(sigma_mm) == 4 \
                    else [sigma_mm] * 4
                teats = [{"robot_mm": p, "sigma_mm": s} for p, s in zip(points, sigmas)]
        with self._lock:
            self._update_estimates({"teats": teats if teats is not None else []})

    def post_teat_estimates(self, robot_mm: ArrayLike | None, sigma_mm: Any = None) -> None:
        """`set_teat_estimates` on the scene's own thread, newest first: the caller (a selection request,
        the live tracker) does not wait for the viser messages, and a newer estimate replaces one not yet
        drawn."""
        if self._server is not None:
            self._later.submit(self.set_teat_estimates, robot_mm, sigma_mm)

    # --- drawing --------------------------------------------------------------------------------

    def _draw_static(self, scene: Any) -> None:
        scene.add_grid("/floor", width=4.0, height=3.0, cell_size=0.1, section_size=0.5,
                       position=(1.0, 0.0, 0.0))
        scene.add_frame("/robot", axes_length=0.25, axes_radius=0.008)
        scene.add_label("/robot/label", "robot base", position=(0.0, 0.0, 0.28))
        scene.add_cylinder("/robot/base", radius=0.15, height=0.3, color=_COLOURS["base"],
                           position=(0.0, 0.0, 0.15), opacity=0.6)
        rig = self.lab.rig
        T_left = getattr(rig, "T_robot_camera", None)
        if T_left is not None:
            T_left = np.asarray(T_left, dtype=float)
            T_right = T_left @ np.asarray(rig.T_left_right, dtype=float)
            for side, T, camera in (("left", T_left, rig.left), ("right", T_right, rig.right)):
                fov = 2.0 * math.atan(0.5 * camera.height_px / float(camera.fc[1]))
                scene.add_camera_frustum(f"/robot/camera_{side}", fov=fov, aspect=camera.width_px / camera.height_px,
                                         scale=0.12, thickness=2.0, thickness_units="screen",
                                         color=_COLOURS[f"camera_{side}"], wxyz=_wxyz(T[:3, :3]),
                                         position=T[:3, 3] * MM)
                scene.add_label(f"/robot/camera_{side}/label", f"camera {side}", position=(0.0, -0.03, 0.0))
        self._draw_stand(scene)

    def _stand_openings_mm(self) -> NDArray[np.float64] | None:
        world = getattr(self.lab, "world", None)
        cups = getattr(world, "cups", None) if world is not None else None
        if cups is not None:
            return np.asarray(cups.stand_openings_mm, dtype=float)
        stand = (getattr(self.lab, "motion_table", None) or {}).get("stand", {})
        xyz = _finite("contact_flange_xyz_mm", stand.get("contact_flange_xyz_mm"), (3,))
        if xyz is None:
            return None
        phi = math.radians(float(stand.get("phi_deg", 0.0)))
        x_L, theta = folded_joints(self.constants)
        cups = cup_positions_flange(self.constants, x_L, theta)
        c, s = math.cos(phi), math.sin(phi)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return cups @ R.T + xyz

    def _draw_stand(self, scene: Any) -> None:
        openings = self._stand_openings_mm()
        if openings is None:
            return
        # One holder block per cup, its top a little below the opening (the cup sits in it).
        size_mm = 2.6 * self.constants.cup_radius_mm
        for n, opening in enumerate(openings):
            top = opening[2] - 0.6 * self._cup_length_mm
            height = max(top, 20.0)
            scene.add_box(f"/robot/stand/holder{n + 1}", color=_COLOURS["stand"],
                          dimensions=(size_mm * MM, size_mm * MM, height * MM),
                          position=(opening[0] * MM, opening[1] * MM, (top - height / 2.0) * MM), opacity=0.7)
        centre = openings.mean(axis=0)
        scene.add_label("/robot/stand/label", "cup stand", position=(centre[0] * MM, centre[1] * MM, 0.05))

    def _draw_effector(self, scene: Any) -> None:
        c = self.constants
        rim = c.cup_rim_height_mm
        self._flange = scene.add_frame("/robot/flange", axes_length=0.12, axes_radius=0.005)
        scene.add_label("/robot/flange/label", "toolplate", position=(0.0, 0.0, -0.03))
        xs = [arm.x_O_mm + arm.s * v for arm in c.arms for v in (arm.linear_min_mm, arm.linear_max_mm)]
        length = max(xs) - min(xs) + 40.0
        scene.add_box("/robot/flange/chassis", color=_COLOURS["chassis"],
                      dimensions=(length * MM, 2 * c.chassis_half_width_mm * MM, 20.0 * MM),
                      position=(0.5 * (max(xs) + min(xs)) * MM, 0.0, (rim - 0.5 * self._cup_length_mm) * MM),
                      opacity=0.5)
        for n, arm in enumerate(c.arms):
            lo, hi = sorted((arm.x_O_mm + arm.s * arm.linear_min_mm, arm.x_O_mm + arm.s * arm.linear_max_mm))
            rail = np.array([[[lo, arm.y_O_mm, rim - 10.0], [hi, arm.y_O_mm, rim - 10.0]]]) * MM
            scene.add_line_segments(f"/robot/flange/rail{n + 1}", rail, _COLOURS["rail"],
                                    thickness=4.0, thickness_units="screen")
            axis = scene.add_frame(f"/robot/flange/arm{n + 1}", show_axes=False)
            scene.add_cylinder(f"/robot/flange/arm{n + 1}/axis", radius=8.0 * MM, height=30.0 * MM,
                               color=_COLOURS["rail"], position=(0.0, 0.0, -15.0 * MM))
            scene.add_box(f"/robot/flange/arm{n + 1}/link", color=_COLOURS["link"],
                          dimensions=(arm.h_mm * MM, 12.0 * MM, 8.0 * MM), position=(0.5 * arm.h_mm * MM, 0.0, -8.0 * MM))
            cup = scene.add_cylinder(f"/robot/flange/arm{n + 1}/cup", radius=c.cup_radius_mm * MM,
                                     height=self._cup_length_mm * MM, color=_COLOURS["cup_held"],
                                     position=(arm.h_mm * MM, 0.0, -0.5 * self._cup_length_mm * MM), opacity=0.85)
            scene.add_label(f"/robot/flange/arm{n + 1}/label", f"cup {n + 1}", position=(arm.h_mm * MM, 0.0, 0.02))
            self._arms.append(axis)
            self._cups_on_pads.append(cup)
        for n in range(4):
            loose = scene.add_cylinder(f"/robot/cup{n + 1}", radius=c.cup_radius_mm * MM,
                                       height=self._cup_length_mm * MM, color=_COLOURS["cup_attached"],
                                       opacity=0.85, visible=False)
            self._loose_cups.append(loose)

    def _draw_teats(self, scene: Any) -> None:
        for n in range(4):
            ellipsoid = scene.add_icosphere(f"/robot/teats/estimate{n + 1}", radius=MM, color=_COLOURS["estimate"],
                                            subdivisions=2, opacity=0.45, visible=False)
            centre = scene.add_icosphere(f"/robot/teats/estimate{n + 1}_centre", radius=2.0 * MM,
                                         color=_COLOURS["estimate"], subdivisions=1, visible=False)
            scene.add_label(f"/robot/teats/estimate{n + 1}_centre/label", f"teat {n + 1}",
                            position=(0.0, 0.0, 0.015))
            self._estimates.append((ellipsoid, centre))
        if getattr(self.lab, "world", None) is not None:
            for n in range(4):
                truth = scene.add_icosphere(f"/robot/teats/true{n + 1}", radius=2.5 * MM, color=_COLOURS["truth"],
                                            subdivisions=1, wireframe=True, visible=False)
                self._truth.append(truth)

    # --- moving parts ----------------------------------------------------------------------------

    def _pose_arms(self, x_L_mm: NDArray[np.float64], theta_rad: NDArray[np.float64]) -> None:
        rim = self.constants.cup_rim_height_mm
        for n, (arm, node) in enumerate(zip(self.constants.arms, self._arms)):
            node.position = np.array([arm.x_O_mm + arm.s * x_L_mm[n], arm.y_O_mm, rim]) * MM
            node.wxyz = _z_rotation_wxyz(float(theta_rad[n]))

    def _update_effector(self, state: Mapping[str, Any]) -> None:
        T = _finite("T_robot_flange", _get(state, "T_robot_flange", "robot.T_robot_flange", "robot.pose",
                                           "robot_pose"), (4, 4))
        if T is not None and self._flange is not None:
            self._flange.position = T[:3, 3] * MM
            self._flange.wxyz = _wxyz(T[:3, :3])
        linear = _finite("linear_mm", _get(state, "linear_mm", "effector.linear_mm", "linear.positions_mm"), (4,))
        servo = _finite("servo_rad", _get(state, "servo_rad", "effector.servo_rad", "servos.angles_rad"), (4,))
        if linear is not None and servo is not None:
            x_L, theta = joints_from_actuators(self.constants, linear, servo)
            self._pose_arms(x_L, theta)
            return
        x_L = _finite("x_L_mm", _get(state, "x_L_mm", "effector.x_L_mm"), (4,))
        theta = _finite("theta_rad", _get(state, "theta_rad", "effector.theta_rad"), (4,))
        if x_L is not None and theta is not None:
            self._pose_arms(x_L, theta)

    def _update_cups(self, state: Mapping[str, Any]) -> None:
        cups = _get(state, "cups")
        if not isinstance(cups, Sequence) or len(cups) != 4:
            return
        for n, report in enumerate(cups):
            if not isinstance(report, Mapping):
                continue
            status = str(report.get("state", "held"))
            on_pad = status == "held"
            opening = _finite("opening_mm", report.get("opening_mm"), (3,))
            self._cups_on_pads[n].visible = on_pad
            loose = self._loose_cups[n]
            if on_pad or opening is None:
                loose.visible = False
                continue
            loose.color = _COLOURS[_CUP_STATE_COLOUR.get(status, "cup_attached")]
            loose.position = (opening - np.array([0.0, 0.0, 0.5 * self._cup_length_mm])) * MM
            loose.visible = True

    def _update_estimates(self, state: Mapping[str, Any]) -> None:
        teats = _get(state, "teats")
        if teats is None:
            points = _finite("teats_robot_mm", _get(state, "teats_robot_mm"), (4, 3))
            if points is None:
                return
            sigma = _get(state, "teats_sigma_mm")
            sigmas = list(sigma) if isinstance(sigma, (list, tuple, np.ndarray)) and len(sigma) == 4 else [sigma] * 4
            teats = [{"robot_mm": p, "sigma_mm": s} for p, s in zip(points, sigmas)]
        if not isinstance(teats, Sequence):
            return
        by_index: dict[int, Mapping[str, Any]] = {}
        for position, teat in enumerate(teats):
            if isinstance(teat, Mapping):
                index = teat.get("id", teat.get("teat", position + 1))
                if isinstance(index, int) and 1 <= index <= 4:
                    by_index[index - 1] = teat
        for n, (ellipsoid, centre) in enumerate(self._estimates):
            teat = by_index.get(n)
            point = _finite("robot_mm", teat.get("robot_mm") if teat else None, (3,))
            if point is None:
                ellipsoid.visible = centre.visible = False
                continue
            centre.position = point * MM
            centre.visible = True
            shape = _sigma_ellipsoid(teat.get("sigma_mm", teat.get("cov_mm2")))
            if shape is None:
                ellipsoid.visible = False
                continue
            scale, wxyz = shape
            # The sphere has a 1 mm radius, so the scale is the 1σ semi-axis in mm (at least 0.5 mm to stay visible).
            ellipsoid.scale = tuple(float(v) for v in np.maximum(scale, 0.5))
            ellipsoid.wxyz = wxyz
            ellipsoid.position = point * MM
            ellipsoid.visible = True

    def _show_truth(self, tips_mm: Any = None) -> None:
        if not self._truth:
            return
        tips = _finite("true_tips_mm", tips_mm, (4, 3))
        if tips is None:
            try:
                tips = np.asarray(self.lab.world.true_tips_robot(), dtype=float)
            except Exception:  # noqa: BLE001 - the truth is a sim-only extra; never break the view for it
                return
        for node, tip in zip(self._truth, tips):
            node.position = tip * MM
            node.visible = True
