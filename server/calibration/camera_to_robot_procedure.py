"""Guided camera → robot calibration: move the robot, measure a marked point, fit T_robot_camera.

Thesis §3.2.4 (eq. 3.19–3.28) and §6.3.2 (eq. 6.7–6.12). Three procedures, each driving a
`drivers.robot.RobotArm` (the Nachi over the line protocol; its twin in simulation) and asking a
`PointObserver` for the pixels of the marked point in both images. The measurement is
`SnapMarkerObserver`: it grabs an image pair from the lab's stereo cameras after the robot
reported stopped (`StereoImages` on lab.stereo; the console's camera hub, server.calibration_service.
LiveImages) and snaps to the marker's dark dot in each near the pixels predicted from the current
calibration (or an operator's click), rejecting the pose when a snap fails or the two snaps are off
each other's epipolar line. Simulation and hardware take the same path: in simulation the world
draws the marker on the twin's true flange in every camera frame (drivers/sim/world.py), with the
teat rig in place, so a pose where the rig hides the marker is dropped and named.
`SimPointObserver` (the true projection plus click noise) and sim_session.RenderedMarkerFeed are
test oracles only.

- `run_axis_method` (a): the thesis's method — the marker at a start pose, then moved `move_mm`
  (100 mm) along robot x, y, z in turn; T from the observed unit vectors, not orthogonalised, and
  its orthogonality errors reported as they are (core.camera_to_robot.axis_method).
- `run_point_cloud` (b): N ≥ 6 flange positions spread through the working volume; the marker's
  robot positions against its triangulated camera positions, fitted rigidly (Kabsch: orthogonal
  to machine precision) and, for comparison, by the thesis's unconstrained least squares;
  residuals per point. Where the marker's robot position comes from is `reference`:
  "robot" (automatic): the controller's reported pose ∘ marker offset;
  "microscribe" (a person probes the marker at every pose, §2.1.5): the probe's reading mapped
  into the robot frame with T_robot_microscribe (a pure translation: the probe's frame was set
  up parallel to the robot's axes). `register_microscribe_frame` finds that translation the way
  the thesis set the frame up — the marker probed at a few robot poses far apart.

Which reference to use. The robot frame is defined by its controller: a point's ground truth "in
the robot frame" is the command that puts the tool on it. The robot reference fits the cameras to
exactly that frame: the robot's mean pose error (Table 5.4: −0.44, −0.45, 0.02 mm) is a constant
offset between the simulated world's robot frame and the controller's, invisible to any
robot-referenced calibration (thesis §6.1 after Table 5.4), so triangulated teats come out ~0.65 mm
from their positions in the simulated WORLD frame but ~0.04 mm from the robot-realised truth — and
the cups land where the robot-realised figure says (the application moves carry the same offset;
benchmark `placement_*`). That is the acceptance figure. The
microscribe reference ties the cameras to the probe instead: it can only be closer to the truth
than the robot if the probe's frame is registered independently of the robot and the probe
itself is unbiased. Neither holds in the thesis's lab: §2.1.5 set the probe's frame up FROM
robot moves (so the registration inherits the robot's bias), and Tables 6.2–6.3 give the probe
a mean error growing to (−1.2, 0.04, −1.25) mm 500 mm from its base. Measured by the calibration
benchmark (`mothership bench --only calibration --seed 0`, 48 positions × 2 visits, marker snapped
in pairs from the lab's cameras with the teat rig in place — 4 of the 48 positions dropped, the rig
hiding the marker in one view — tip medians over the volume, robot-realised / world frame): robot
reference 0.05 / 0.66 mm; microscribe with its frame registered from robot poses 0.12 / 0.70 mm;
microscribe with the true frame 2.0 / 1.66 mm (its own bias); only a probe with Table 6.2's error
at every reach AND its true frame reaches 0.13 mm in the world frame (0.61 mm robot-realised: the
offset then hits the cups). Repeatability (ten recalibrations from 15 of 20 views, each re-fitted,
the largest tip distance over the volume): 0.36 mm (median run 0.15) with the robot reference,
0.17 mm with the microscribe; with the old 24 × 1 cloud 0.42 mm. Both parts matter: the stereo
subsets alone (error-free robot) 0.18 mm, the re-fit's own robot noise (same stereo calibration
re-fitted) 0.23 mm; the marker snap costs < 0.01 mm (0.007 mm against the true projections).
Cost: the robot reference is automatic; the microscribe reference needs a person to put the
probe tip on the marker and press the footswitch at every pose (and the registration poses).
- `run_camera_on_effector` (c): cameras on the effector (eq. 3.26–3.28): a fixed point observed
  before and after moves of −100 mm along the axes gives T_flange_camera.

Each takes `on_progress(done, total, message)` so a web page can show it. The result goes into
the calibration with `save_T_robot_camera` (a new stereo calibration makes it stale: re-fit).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.camera_to_robot import (
    CameraToRobotResult,
    FlangeCameraResult,
    axis_method,
    flange_camera_from_measurements,
    point_cloud_least_squares,
    rigid_fit_method,
)
from core.frames import invert_transform, transform_points
from core.stereo_rig import StereoRig
from core.triangulation import triangulate
from core.validation import as_array, as_transform
from drivers.calibration_files import save_stereo_rig
from drivers.robot import RobotArm, RobotWorkspaceError

ProgressCallback = Callable[[int, int, str], None]
MIN_CLOUD_POINTS = 6
# The default cloud: 48 positions spread through the working volume, each visited twice. The
# recalibration spread on the Table 5.4 robot is dominated by the robot's per-move error in the
# fit, not by the stereo subset (calibration benchmark: 24 × 1 → ~0.5 mm, 48 × 2 → ~0.25 mm; the
# stereo subsets alone, error-free robot, ~0.18 mm; the marker snap adds ~0.01 mm).
DEFAULT_CLOUD_POINTS = 48
DEFAULT_CLOUD_VISITS = 2


class PointObserver(Protocol):
    def observe(self, expected_robot_mm: NDArray[np.float64] | None = None
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(pixel_left (2,), pixel_right (2,)) of the marked point now. expected_robot_mm: where the
        controller says the marker is (the procedure's prediction; an observer may use it to
        know where to look). MarkerNotFound if the marker cannot be measured at this pose."""


class MarkerNotFound(ValueError):
    """The marker was not measured at this pose (snap failed, epipolar check failed): skip the pose."""


ImagePair = tuple[NDArray[np.uint8], NDArray[np.uint8]]


def epipolar_error_px(rig: StereoRig, left_px: ArrayLike, right_px: ArrayLike) -> float:
    """Distance (right-image px) of `right_px` from the epipolar line of `left_px` under `rig`
    (both undistorted first): how far the two measurements are from being one 3D point."""
    xl = np.append(rig.left.undistort_pixels(np.asarray(left_px, dtype=np.float64)[None, :])[0], 1.0)
    xr = np.append(rig.right.undistort_pixels(np.asarray(right_px, dtype=np.float64)[None, :])[0], 1.0)
    t = rig.T
    E = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ rig.R_right_left
    line = E @ xl
    return float(abs(xr @ line) / np.hypot(line[0], line[1]) * float(np.mean(rig.right.fc)))


class StereoImages:
    """The lab's stereo cameras as the procedure's image source: each call reads one pair
    (`stereo.read_pair()` -> (Frame, Frame), e.g. drivers.lab.Lab.stereo) and returns the two
    images. The procedure calls it only after the robot reported its move finished, so the pair
    shows the marker at rest. A triggered pair (the simulated one) must deliver one instant."""

    def __init__(self, stereo) -> None:
        if not callable(getattr(stereo, "read_pair", None)):
            raise ValueError("stereo: expected the lab's stereo cameras (an object with read_pair())")
        self.stereo = stereo
        self.pairs = 0

    def __call__(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        left, right = self.stereo.read_pair()
        self.pairs += 1
        return left.image, right.image


class SnapMarkerObserver:
    """The marker measured from the IMAGES: grab a pair, snap to the marker's dark dot near a
    predicted pixel in each (core.vision.snap_to_tip.snap_to_hole), check the two agree.

    images(): the current (left, right) images — a pair read from the lab's cameras (StereoImages,
    or the console hub's LiveImages), in simulation as on hardware; nothing here knows the true
    marker position.
    The predicted pixels come from `rig` (the believed calibration) and `T_robot_camera_guess`
    (the current, possibly stale, camera→robot transform or the configured mount: it only has to
    be good to the search radius) applied to the controller's marker position; or, with no guess,
    from `click()` (the operator clicks the marker in both images). A pose is rejected
    (MarkerNotFound) when a snap finds nothing, lands farther than `search_radius_px` from the
    prediction, the pair's epipolar error exceeds `max_epipolar_px`, or (with a prediction) the
    triangulated point lies farther than `max_offset_mm` from the predicted one — both snaps on
    another dot, e.g. a teat's hole in line with a hidden marker. `repeats` > 1 grabs that
    many pairs at the pose and averages the snapped pixels (the marker measurement's own noise
    goes down by √repeats; the robot's pose error at the pose does not).
    Counters: `accepted`, `rejected` [(reason)], `last_epipolar_px`.
    """

    def __init__(self, images: Callable[[], ImagePair], rig: StereoRig, *,
                 T_robot_camera_guess: ArrayLike | None = None,
                 click: Callable[[ImagePair], tuple[ArrayLike, ArrayLike]] | None = None,
                 search_radius_px: float = 40.0, max_epipolar_px: float = 1.5, repeats: int = 1,
                 dot_diameter_mm: float = 3.0, max_offset_mm: float = 25.0) -> None:
        from core.vision.snap_to_tip import snap_to_hole  # noqa: PLC0415 - cv2 only when used

        if T_robot_camera_guess is None and click is None:
            raise ValueError("T_robot_camera_guess, click: give a camera→robot guess to predict the marker's "
                             "pixels, or a click callback (the operator clicks the marker)")
        if repeats < 1:
            raise ValueError(f"repeats: must be ≥ 1, got {repeats}")
        self._snap = snap_to_hole
        self.images = images
        self.rig = rig
        self.T_camera_robot = None if T_robot_camera_guess is None else invert_transform(
            as_transform("T_robot_camera_guess", T_robot_camera_guess))
        self.click = click
        self.search_radius_px = float(search_radius_px)
        self.max_epipolar_px = float(max_epipolar_px)
        self.repeats = int(repeats)
        self.dot_diameter_mm = float(dot_diameter_mm)
        self.max_offset_mm = float(max_offset_mm)
        self._predicted_camera: NDArray[np.float64] | None = None
        self._area_px: tuple[int, int] = (3, 800)
        self.accepted = 0
        self.rejected: list[str] = []
        self.last_epipolar_px = float("nan")

    def predict(self, expected_robot_mm: ArrayLike | None, pair: ImagePair) -> tuple[NDArray, NDArray]:
        if self.T_camera_robot is not None and expected_robot_mm is not None:
            point = transform_points(self.T_camera_robot, np.asarray(expected_robot_mm, dtype=np.float64)[None, :])
            self._predicted_camera = point[0]
            # The dot's expected size at that depth: blobs far smaller (noise, edges) or larger are not it.
            radius_px = 0.5 * self.dot_diameter_mm * float(np.mean(self.rig.left.fc)) / max(float(point[0, 2]), 1.0)
            area = np.pi * radius_px ** 2
            self._area_px = (max(3, int(0.3 * area)), max(20, int(3.0 * area)))
            left = self.rig.left.project(point)[0]
            right = self.rig.right.project(point @ self.rig.R_right_left.T + self.rig.T)[0]
            return left, right
        if self.click is None:
            raise MarkerNotFound("no prediction of the marker's pixels (no pose, no camera→robot guess, no click)")
        left, right = self.click(pair)
        self._area_px = (3, 800)
        self._predicted_camera = None
        return np.asarray(left, dtype=np.float64), np.asarray(right, dtype=np.float64)

    def _reject(self, reason: str) -> MarkerNotFound:
        self.rejected.append(reason)
        return MarkerNotFound(reason)

    def _snap_one(self, image, guess, side: str) -> NDArray[np.float64]:
        height, width = np.shape(image)[:2]
        if not (0 <= guess[0] <= width - 1 and 0 <= guess[1] <= height - 1):
            raise self._reject(f"the marker is predicted outside the {side} image at ({guess[0]:.0f}, {guess[1]:.0f})")
        low, high = self._area_px
        first = self._snap(image, guess, search_radius_px=self.search_radius_px, min_area_px=low, max_area_px=high,
                           exclude_border=True, min_fill=0.55, max_aspect=2.5)
        if not first.found:
            raise self._reject(f"{side}: no marker near the predicted pixel ({first.reason})")
        # again centred on what was found: the window then lies on the marker's face
        again = self._snap(image, first.pixel, search_radius_px=8.0, min_area_px=low, max_area_px=high,
                           exclude_border=True, min_fill=0.55, max_aspect=2.5)
        if not again.found or np.hypot(*(again.pixel - guess)) > self.search_radius_px:
            # To the operator this is the same fault as finding nothing: no marker where it was
            # predicted (or clicked); the wording says so first, then why.
            raise self._reject(f"{side}: no marker near the predicted pixel (the snap did not settle "
                               f"within {self.search_radius_px:g} px of the prediction)")
        return again.pixel

    def observe(self, expected_robot_mm: NDArray[np.float64] | None = None
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lefts, rights = [], []
        guess = None
        for _ in range(self.repeats):
            pair = self.images()
            if guess is None:
                guess = self.predict(expected_robot_mm, pair)
            lefts.append(self._snap_one(pair[0], guess[0], "left"))
            rights.append(self._snap_one(pair[1], guess[1], "right"))
        left, right = np.mean(lefts, axis=0), np.mean(rights, axis=0)
        error = epipolar_error_px(self.rig, left, right)
        self.last_epipolar_px = error
        if error > self.max_epipolar_px:
            raise self._reject(f"the left and right snaps are {error:.2f} px off the epipolar line "
                               f"(> {self.max_epipolar_px:g} px): not the same point")
        if self._predicted_camera is not None:
            # Both snaps on one OTHER dark dot (a teat's hole in line with a hidden marker) pass the
            # epipolar check; its depth gives it away.
            found = triangulate(self.rig, left[None, :], right[None, :], method="optimal").points_mm[0]
            offset = float(np.linalg.norm(found - self._predicted_camera))
            if offset > self.max_offset_mm:
                raise self._reject(f"the snapped point is {offset:.0f} mm from where the marker should be "
                                   f"(> {self.max_offset_mm:g} mm): another dark dot (a teat's hole?), not the marker")
        self.accepted += 1
        return left, right


class PointProbe(Protocol):
    def measure(self) -> NDArray[np.float64]:
        """(3,) the marked point now, in the probe's own (microscribe) frame, mm."""


REFERENCES = ("robot", "microscribe")


class SimPointObserver:
    """A TEST ORACLE, not a measurement: the true projection of a point through the world's TRUE
    cameras, plus N(0, sigma_px²) clicks. The procedures measure with SnapMarkerObserver on images.

    point_robot(): the point's true robot position now (a marker on the true flange, or a fixed point);
    T_robot_camera(): the true left camera pose now (fixed on the floor, or carried by the true flange).
    """

    def __init__(self, true_rig: StereoRig, point_robot: Callable[[], NDArray[np.float64]],
                 T_robot_camera: Callable[[], NDArray[np.float64]], *, sigma_px: float = 0.0, seed: int = 0) -> None:
        self.true_rig = true_rig
        self.point_robot = point_robot
        self.T_robot_camera = T_robot_camera
        self.sigma_px = float(sigma_px)
        self.rng = np.random.default_rng(seed)

    def observe(self, expected_robot_mm: NDArray[np.float64] | None = None
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        point = transform_points(invert_transform(self.T_robot_camera()), self.point_robot()[None, :])
        if point[0, 2] <= 0.0 or (point @ self.true_rig.R_right_left.T + self.true_rig.T)[0, 2] <= 0.0:
            raise ValueError("the marked point is behind the cameras (outside the images); choose poses the cameras see")
        left = self.true_rig.left.project(point)[0]
        right = self.true_rig.right.project(point @ self.true_rig.R_right_left.T + self.true_rig.T)[0]
        for name, camera, pixel in (("left", self.true_rig.left, left), ("right", self.true_rig.right, right)):
            if not camera.contains_pixels(pixel[None, :])[0]:
                raise ValueError(f"the marked point is outside the {name} image at ({pixel[0]:.0f}, {pixel[1]:.0f}); "
                                 "choose poses the cameras see")
        if self.sigma_px > 0:
            left = left + self.rng.normal(0.0, self.sigma_px, 2)
            right = right + self.rng.normal(0.0, self.sigma_px, 2)
        return left, right


def measure_point_camera(rig: StereoRig, observer: PointObserver, *, method: str = "optimal",
                         expected_robot_mm: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(3,) the marked point in the (believed) left camera frame: observe, then triangulate with `rig`."""
    left, right = observer.observe(expected_robot_mm)
    return triangulate(rig, np.asarray(left)[None, :], np.asarray(right)[None, :], method=method).points_mm[0]


def _move(robot: RobotArm, T: NDArray[np.float64], speed) -> NDArray[np.float64]:
    robot.move_linear(T, speed=speed, wait=True)
    return robot.pose()


def _translated(T: NDArray[np.float64], offset: ArrayLike) -> NDArray[np.float64]:
    moved = np.array(T, dtype=np.float64)
    moved[:3, 3] += np.asarray(offset, dtype=np.float64)
    return moved


@dataclass(frozen=True, eq=False)
class PointCloudCalibration:
    """rigid: the rigid fit (the one to use); affine: the thesis's unconstrained least squares on the
    same points (for comparison); points_camera, points_robot (N, 3) the fitted pairs (points_robot
    from `reference`); points_commanded (N, 3) the controller's marker positions at the same poses."""

    rigid: CameraToRobotResult
    affine: CameraToRobotResult
    points_camera: NDArray[np.float64]
    points_robot: NDArray[np.float64]
    reference: str = "robot"
    points_commanded: NDArray[np.float64] | None = None
    visits: int = 1
    rejected: tuple[tuple[int, str], ...] = ()

    def as_dict(self) -> dict:
        def one(r: CameraToRobotResult) -> dict:
            return {"method": r.method, "T_robot_camera": np.asarray(r.T_robot_camera).tolist(),
                    "orthogonality_errors": np.asarray(r.orthogonality_errors).tolist(),
                    "residuals_mm": np.asarray(r.residuals_mm).tolist(),
                    "rms_mm": float(np.sqrt(np.mean(np.asarray(r.residuals_mm) ** 2)))}
        return {"points": len(self.points_camera), "reference": self.reference, "visits": self.visits,
                "rejected": [{"pose": k, "reason": reason} for k, reason in self.rejected],
                "rigid": one(self.rigid), "affine": one(self.affine)}


def run_axis_method(robot: RobotArm, observer: PointObserver, rig: StereoRig, *, start_pose: ArrayLike,
                    marker_flange_mm: ArrayLike, move_mm: float = 100.0, speed="slow",
                    on_progress: ProgressCallback | None = None) -> CameraToRobotResult:
    """(a) Thesis §3.2.4: observe the marker at `start_pose`, then after moving `move_mm` along robot
    x, y and z (returning to the start between moves); eq. 3.19–3.25 as the thesis computed them."""
    start = as_transform("start_pose", start_pose)
    marker = as_array("marker_flange_mm", marker_flange_mm, (3,))
    progress = on_progress or (lambda done, total, message: None)
    reported = _move(robot, start, speed)
    point_robot = transform_points(reported, marker[None, :])[0]
    p = measure_point_camera(rig, observer, expected_robot_mm=point_robot)
    progress(1, 4, "start point measured")
    moved = []
    for k, axis in enumerate("xyz"):
        there = _move(robot, _translated(start, move_mm * np.eye(3)[k]), speed)
        moved.append(measure_point_camera(rig, observer, expected_robot_mm=transform_points(there, marker[None, :])[0]))
        progress(k + 2, 4, f"moved {move_mm:g} mm along {axis}")
        _move(robot, start, speed)
    return axis_method(p, moved[0], moved[1], moved[2], point_robot, move_mm=move_mm)


def point_cloud_poses(center_pose: ArrayLike, count: int, *, half_extent_mm: ArrayLike = (80.0, 80.0, 60.0),
                      seed: int = 0) -> list[NDArray[np.float64]]:
    """`count` ≥ 6 flange poses (orientation of center_pose) spread through a box around it: the
    eight corners first (so the cloud spans the volume in 3D), the centre, then random points."""
    centre = as_transform("center_pose", center_pose)
    if count < MIN_CLOUD_POINTS:
        raise ValueError(f"count: a point cloud needs at least {MIN_CLOUD_POINTS} positions, got {count}")
    half = as_array("half_extent_mm", half_extent_mm, (3,))
    rng = np.random.default_rng(seed)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    # Alternate corners of the two faces so any 6 of them are not coplanar.
    order = [0, 7, 3, 4, 5, 2, 6, 1]
    offsets = [corners[i] * half for i in order] + [np.zeros(3)]
    while len(offsets) < count:
        offsets.append(rng.uniform(-1.0, 1.0, 3) * half)
    return [_translated(centre, offset) for offset in offsets[:count]]


def cloud_targets_camera(rig: StereoRig, count: int = DEFAULT_CLOUD_POINTS, seed: int = 0) -> NDArray[np.float64]:
    """`count` marker targets (left camera frame of `rig`, mm) drawn without repetition from a
    6×4×3 lattice of the working volume (image margin 10 %, depths 650–900 mm): spread through
    what both cameras see. Map them to the robot with the current camera→robot guess."""
    from core.calibration.volume import working_volume_grid  # noqa: PLC0415

    if count < MIN_CLOUD_POINTS:
        raise ValueError(f"count: a point cloud needs at least {MIN_CLOUD_POINTS} positions, got {count}")
    grid = working_volume_grid(rig, counts=(6, 4, 3) if count > 36 else (4, 3, 3), margin=0.1 if count > 36 else 0.2)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(grid), size=min(count, len(grid)), replace=False)
    return grid[np.sort(picks)]


def poses_for_marker_targets(targets_robot: ArrayLike, marker_flange_mm: ArrayLike, *,
                             orientation: ArrayLike | None = None) -> list[NDArray[np.float64]]:
    """Flange poses (orientation fixed, default the robot's axes) that put the marker on each of
    `targets_robot` (N, 3): e.g. points of the working volume the cameras see."""
    targets = np.asarray(targets_robot, dtype=np.float64)
    marker = as_array("marker_flange_mm", marker_flange_mm, (3,))
    R = np.eye(3) if orientation is None else as_array("orientation", orientation, (3, 3))
    poses = []
    for target in targets:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = target - R @ marker
        poses.append(T)
    return poses


def run_point_cloud(robot: RobotArm, observer: PointObserver, rig: StereoRig, *, poses: Sequence[ArrayLike],
                    marker_flange_mm: ArrayLike, speed="slow", reference: str = "robot",
                    probe: PointProbe | None = None, T_robot_microscribe: ArrayLike | None = None,
                    visits: int = 1, on_progress: ProgressCallback | None = None) -> PointCloudCalibration:
    """(b) Move the flange through `poses` (N ≥ 6), measure the marker at each, fit rigidly.

    reference "robot": the marker's robot position is the reported pose ∘ marker offset;
    "microscribe": `probe` measures the marker at each pose (in its frame) and T_robot_microscribe
    (e.g. from `register_microscribe_frame`) maps the reading into the robot frame.
    visits: passes through the whole cloud; each pose is reached `visits` times from another pose,
    so each visit carries a fresh draw of the robot's per-move error, and the pose's camera and
    robot positions are the means over its visits (the per-move noise in the fit goes down by
    √visits). A visit whose marker is not measured (MarkerNotFound: snap or epipolar check
    failed) is skipped; a pose with no measured visit is dropped (`rejected`); fewer than six
    poses left is an error."""
    if reference not in REFERENCES:
        raise ValueError(f"reference: expected one of {REFERENCES}, got {reference!r}")
    if len(poses) < MIN_CLOUD_POINTS:
        raise ValueError(f"poses: a point cloud needs at least {MIN_CLOUD_POINTS} robot positions, got {len(poses)}")
    T_rm = None
    if reference == "microscribe":
        if probe is None or T_robot_microscribe is None:
            raise ValueError("probe, T_robot_microscribe: the microscribe reference needs the probe and its "
                             "registration to the robot frame (register_microscribe_frame)")
        T_rm = as_transform("T_robot_microscribe", T_robot_microscribe)
    if int(visits) < 1:
        raise ValueError(f"visits: must be ≥ 1, got {visits}")
    visits = int(visits)
    marker = as_array("marker_flange_mm", marker_flange_mm, (3,))
    targets = [as_transform(f"poses[{k}]", pose) for k, pose in enumerate(poses)]
    progress = on_progress or (lambda done, total, message: None)
    camera: list[list] = [[] for _ in targets]
    commanded: list[list] = [[] for _ in targets]
    probed: list[list] = [[] for _ in targets]
    reasons: dict[int, str] = {}
    total = visits * len(targets)
    for visit in range(visits):
        for k, pose in enumerate(targets):
            try:
                reported = _move(robot, pose, speed)
            except RobotWorkspaceError as error:  # refused before anything moved: skip the position
                reasons[k] = str(error)
                progress(visit * len(targets) + k + 1, total, f"position {k + 1}: outside the workspace")
                continue
            expected = transform_points(reported, marker[None, :])[0]
            try:
                measured = measure_point_camera(rig, observer, expected_robot_mm=expected)
            except MarkerNotFound as error:
                reasons[k] = str(error)
                progress(visit * len(targets) + k + 1, total, f"position {k + 1}: marker not measured")
                continue
            camera[k].append(measured)
            commanded[k].append(expected)
            if T_rm is not None:
                reading = as_array(f"probe reading at poses[{k}]", probe.measure(), (3,))
                probed[k].append(transform_points(T_rm, reading[None, :])[0])
            progress(visit * len(targets) + k + 1, total, f"position {k + 1} of {len(targets)} measured"
                     + (f" (pass {visit + 1} of {visits})" if visits > 1 else ""))
    kept = [k for k in range(len(targets)) if camera[k]]
    rejected = tuple((k, reasons[k]) for k in range(len(targets)) if not camera[k])
    if len(kept) < MIN_CLOUD_POINTS:
        detail = "; ".join(f"pose {k}: {reason}" for k, reason in rejected[:3])
        raise ValueError(f"poses: the marker was measured at only {len(kept)} of {len(targets)} positions "
                         f"(at least {MIN_CLOUD_POINTS} needed): {detail}")
    cam = np.array([np.mean(camera[k], axis=0) for k in kept])
    cmd = np.array([np.mean(commanded[k], axis=0) for k in kept])
    rob = cmd if T_rm is None else np.array([np.mean(probed[k], axis=0) for k in kept])
    return PointCloudCalibration(rigid_fit_method(cam, rob), point_cloud_least_squares(cam, rob), cam, rob,
                                 reference, cmd, visits, rejected)


def check_click(click, image_size_px: tuple[int, int], where: str = "click") -> tuple[NDArray, NDArray]:
    """An operator's click on the marker in BOTH images: {"left": (u, v), "right": (u, v)} (or a
    (left, right) pair), finite, inside a width × height image. ValueError naming the field."""
    if isinstance(click, dict):
        missing = [side for side in ("left", "right") if click.get(side) is None]
        if missing:
            raise ValueError(f"{where}.{missing[0]}: click the marker in both images (left and right)")
        pair = (click["left"], click["right"])
    else:
        try:
            pair = tuple(click)
        except TypeError:
            raise ValueError(f"{where}: expected {{'left': [u, v], 'right': [u, v]}}, got {click!r:.60}") from None
        if len(pair) != 2:
            raise ValueError(f"{where}: click the marker in both images (left and right)")
    width, height = int(image_size_px[0]), int(image_size_px[1])
    out = []
    for side, value in zip(("left", "right"), pair):
        try:
            pixel = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.{side}: expected two numbers [u, v] (pixels), got {value!r:.60}") from None
        if pixel.shape != (2,):
            raise ValueError(f"{where}.{side}: expected two numbers [u, v] (pixels), got shape {pixel.shape}")
        if not np.all(np.isfinite(pixel)):
            raise ValueError(f"{where}.{side}: the pixel must be finite, got {value!r}")
        if not (0.0 <= pixel[0] <= width - 1 and 0.0 <= pixel[1] <= height - 1):
            raise ValueError(f"{where}.{side}: ({pixel[0]:g}, {pixel[1]:g}) is outside the {width}×{height} image; "
                             "click on the marker's dot inside the picture")
        out.append(pixel)
    return out[0], out[1]


@dataclass(frozen=True, eq=False)
class ClickBootstrap:
    """What the click start found: T_robot_camera (the rough transform the cloud is predicted
    from), the points it was fitted to per stage, and the poses skipped."""

    T_robot_camera: NDArray[np.float64]
    stages: tuple[dict, ...]

    def as_dict(self) -> dict:
        return {"T_robot_camera": np.asarray(self.T_robot_camera).tolist(), "stages": list(self.stages)}


def bootstrap_from_click(robot: RobotArm, images: Callable[[], ImagePair], rig: StereoRig, *,
                         marker_flange_mm: ArrayLike, click, step_mm: float = 8.0, box_mm: float = 60.0,
                         speed="slow", on_progress: ProgressCallback | None = None,
                         observer_options: dict | None = None) -> ClickBootstrap:
    """Hardware bring-up with no camera→robot transform: the operator clicked the marker in both
    images at the robot's current pose. (1) Snap there (the click is only the start of the search);
    (2) small moves of ±step_mm along each robot axis, each snapped near the start's pixels (the
    marker moves ≤ 32 px in the image at 650 mm, inside the snap's search radius), fitted rigidly
    → a rough transform; (3) the nine poses of a ±box_mm/2.5 box, then of a ±box_mm box, around
    the start, each predicted from the rigid fit of every point measured so far. The result predicts
    the cloud's marker pixels to a few pixels; poses whose snap fails are skipped."""
    marker = as_array("marker_flange_mm", marker_flange_mm, (3,))
    options = dict(observer_options or {})
    progress = on_progress or (lambda done, total, message: None)
    left0, right0 = check_click(click, (rig.left.width_px, rig.left.height_px))
    start = robot.pose()
    first = SnapMarkerObserver(images, rig, click=lambda pair: (left0, right0), **options)
    start_l, start_r = first.observe()
    camera = [triangulate(rig, start_l[None, :], start_r[None, :], method="optimal").points_mm[0]]
    robot_points = [transform_points(start, marker[None, :])[0]]
    progress(1, 3, "marker found at the clicked position")
    # (2) small moves: predicted by the start's pixels (no transform yet)
    near = SnapMarkerObserver(images, rig, click=lambda pair: (start_l, start_r), **options)
    skipped = []
    for k in range(3):
        for sign in (1.0, -1.0):
            try:
                reported = _move(robot, _translated(start, sign * step_mm * np.eye(3)[k]), speed)
                camera.append(measure_point_camera(rig, near))
                robot_points.append(transform_points(reported, marker[None, :])[0])
            except (MarkerNotFound, RobotWorkspaceError) as error:
                skipped.append(f"{'+' if sign > 0 else '-'}{step_mm:g} mm along {'xyz'[k]}: {error}")
    _move(robot, start, speed)
    if len(camera) < 4:
        raise ValueError(f"click: the marker was followed at only {len(camera)} of 7 small moves around the clicked "
                         f"position (need 4): {'; '.join(skipped[:2])}; click the dot's centre in both images")
    rough = rigid_fit_method(np.array(camera), np.array(robot_points))
    stages = [{"step_mm": step_mm, "points": len(camera), "skipped": skipped,
               "rms_mm": float(np.sqrt(np.mean(np.asarray(rough.residuals_mm) ** 2)))}]
    progress(2, 3, f"rough transform from {len(camera)} small moves")
    # (3) boxes of growing size around the start, each pose predicted from the fit of every point
    # so far (the rotation's error shrinks as the points spread: ~1° from the small moves)
    T_guess = rough.T_robot_camera
    for half in (box_mm / 2.5, box_mm):
        measured, box_skipped = 0, []
        for k, pose in enumerate(point_cloud_poses(start, 9, half_extent_mm=(half, half, half))):
            observer = SnapMarkerObserver(images, rig, T_robot_camera_guess=T_guess, **options)
            try:
                reported = _move(robot, pose, speed)
                expected = transform_points(reported, marker[None, :])[0]
                camera.append(measure_point_camera(rig, observer, expected_robot_mm=expected))
                robot_points.append(expected)
                measured += 1
            except (MarkerNotFound, RobotWorkspaceError) as error:
                box_skipped.append(f"±{half:g} mm box pose {k}: {error}")
                continue
            T_guess = rigid_fit_method(np.array(camera), np.array(robot_points)).T_robot_camera
        fitted = rigid_fit_method(np.array(camera), np.array(robot_points))
        stages.append({"box_mm": half, "points": measured, "skipped": box_skipped,
                       "rms_mm": float(np.sqrt(np.mean(np.asarray(fitted.residuals_mm) ** 2)))})
    _move(robot, start, speed)
    if stages[-1]["points"] < MIN_CLOUD_POINTS:
        raise ValueError(f"click: the marker was measured at only {stages[-1]['points']} of 9 poses of the "
                         f"±{box_mm:g} mm box around the clicked position (need {MIN_CLOUD_POINTS}): "
                         f"{'; '.join(stages[-1]['skipped'][:2])}")
    progress(3, 3, f"transform from boxes up to ±{box_mm:g} mm ({len(camera)} points)")
    return ClickBootstrap(np.asarray(fitted.T_robot_camera), tuple(stages))


@dataclass(frozen=True, eq=False)
class MicroscribeRegistration:
    """T_robot_microscribe (a pure translation, §2.1.5) and, per registration pose, the residual
    (commanded − registered probe reading) in mm, (N, 3)."""

    T_robot_microscribe: NDArray[np.float64]
    residuals_mm: NDArray[np.float64]


def register_microscribe_frame(robot: RobotArm, probe: PointProbe, *, poses: Sequence[ArrayLike],
                               marker_flange_mm: ArrayLike, speed="slow") -> MicroscribeRegistration:
    """Thesis §2.1.5: the marked point on the effector moved to a few robot poses (far apart) and
    probed at each; the probe's frame is parallel to the robot's, so only the translation is fitted
    (least squares: the mean of commanded − reading). The robot's mean pose error and the probe's
    own bias at these poses go into the translation: this frame is the robot's frame as its
    controller believes it, not the true one."""
    if len(poses) < 1:
        raise ValueError("poses: the registration needs at least one robot pose")
    marker = as_array("marker_flange_mm", marker_flange_mm, (3,))
    commanded, readings = [], []
    for k, pose in enumerate(poses):
        reported = _move(robot, as_transform(f"poses[{k}]", pose), speed)
        commanded.append(transform_points(reported, marker[None, :])[0])
        readings.append(as_array(f"probe reading at poses[{k}]", probe.measure(), (3,)))
    difference = np.array(commanded) - np.array(readings)
    T = np.eye(4)
    T[:3, 3] = difference.mean(axis=0)
    return MicroscribeRegistration(T, difference - T[:3, 3])


def run_camera_on_effector(robot: RobotArm, observer: PointObserver, rig: StereoRig, *, start_pose: ArrayLike,
                           point_robot: ArrayLike, move_mm: float = -100.0, speed="slow",
                           on_progress: ProgressCallback | None = None) -> FlangeCameraResult:
    """(c) Cameras on the effector (eq. 3.26–3.28): observe a fixed point (robot position known, e.g.
    from the Microscribe) at `start_pose` and after moves of `move_mm` along robot x, y, z."""
    start = as_transform("start_pose", start_pose)
    p_robot = as_array("point_robot", point_robot, (3,))
    progress = on_progress or (lambda done, total, message: None)
    reported = _move(robot, start, speed)
    p = measure_point_camera(rig, observer)
    progress(1, 4, "fixed point measured")
    back = []
    for k, axis in enumerate("xyz"):
        _move(robot, _translated(start, move_mm * np.eye(3)[k]), speed)
        back.append(measure_point_camera(rig, observer))
        progress(k + 2, 4, f"moved {move_mm:g} mm along {axis}")
        _move(robot, start, speed)
    return flange_camera_from_measurements(p, back[0], back[1], back[2], p_robot, reported, move_mm=move_mm)


def save_T_robot_camera(rig: StereoRig, T_robot_camera: ArrayLike, path: str | os.PathLike[str], *,
                        comment: str | None = None) -> StereoRig:
    """Write `rig` with T_robot_camera set to `path` (OpenCV YAML, atomically); return the new rig."""
    updated = rig.with_T_robot_camera(as_transform("T_robot_camera", T_robot_camera))
    save_stereo_rig(updated, path, comment=comment)
    return updated
