"""`mothership calibrate`: stereo calibration from checkerboard image pairs, and comparing two.

    mothership calibrate stereo --images DIR --pattern COLSxROWS --square-mm S --out FILE
                                [--json] [--drop-outliers] [--mode joint|fixed_intrinsics] [--force]
                                [--fast] [--compare-with OLD.yaml]
    mothership calibrate compare A.yaml B.yaml [--json]
    mothership calibrate camera-robot --sim --calibration FILE [--points 48] [--visits 2] [--seed S]
                                      [--out FILE [--force]] [--json]

`stereo` pairs the files `left<suffix>` and `right<suffix>` of DIR (any image extension; e.g.
left01.jpg ↔ right01.jpg), detects the board (inner corners COLSxROWS, squares S mm), calibrates
(core.calibration.stereo_calibration) and writes an OpenCV YAML calibration. A progress bar goes
to stderr. The new file carries no T_robot_camera: the camera→robot transform must be re-fitted
for every new stereo calibration (server/calibration/camera_to_robot_procedure.py). The output file is never overwritten unless --force, and nothing is written on error.
`compare` triangulates a grid over the working volume with both calibrations and reports how far
apart the points are, raw and after fitting the rigid transform between the camera frames.
`camera-robot --sim` runs the point-cloud camera→robot procedure in the simulated lab: the robot
twin (Table 5.4 pose errors) moves the effector's marker through the working volume, the marker is
snapped in both rendered images near the pixels FILE (and its T_robot_camera, if any, else the
configured mount) predicts, and T_robot_camera is fitted rigidly; then — simulation only — the teat
tips over the volume are checked against the ground truth as the robot realises it (the acceptance
figure: the command that puts the tool on each tip) and against the simulated world's frame (which
also carries the robot's Table 5.4 mean error, invisible to any robot-referenced calibration).
--out writes FILE's calibration with the new T_robot_camera.
Bad input (unmatched or unreadable files, a board not found, too few views, mixed resolutions,
calibrations of different resolutions) is one line and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from core.calibration.board import Board, parse_pattern
from core.calibration.detect import guess_pattern_size
from core.calibration.stereo_calibration import MIN_VIEWS, StereoCalibration, calibrate_stereo, detect_stereo_views
from drivers.calibration_files import load_stereo_rig, save_stereo_rig
from server.cli_errors import CliError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_BAR_WIDTH = 30


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("calibrate", help="stereo calibration from checkerboard images; compare two",
                                   description="Stereo calibration (thesis §3.2.2) and cross-checks.")
    sub = parser.add_subparsers(dest="calibrate_command", metavar="{stereo,compare,actuators}")
    sub.required = True
    stereo = sub.add_parser("stereo", help="calibrate a stereo pair from left*/right* checkerboard images")
    stereo.add_argument("--images", required=True, metavar="DIR", help="folder with left<NN>.* and right<NN>.* images")
    stereo.add_argument("--pattern", required=True, metavar="COLSxROWS", help="inner corners of the board, e.g. 9x6")
    stereo.add_argument("--square-mm", required=True, type=float, metavar="S", help="side of one square in mm")
    stereo.add_argument("--out", required=True, metavar="FILE", help="calibration to write (.yaml)")
    stereo.add_argument("--json", action="store_true", help="print one JSON object")
    stereo.add_argument("--drop-outliers", action="store_true", help="drop views with outlying reprojection error")
    stereo.add_argument("--mode", choices=("joint", "fixed_intrinsics"), default="joint",
                        help="refine intrinsics with the extrinsics (default) or keep the per-camera intrinsics")
    stereo.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    stereo.add_argument("--compare-with", metavar="OLD.yaml",
                        help="also compare the new calibration with this one over the working volume")
    stereo.add_argument("--fast", action="store_true", help="faster corner detection (no sub-pixel refinement)")
    stereo.set_defaults(handler=run_stereo)
    compare = sub.add_parser("compare", help="compare two calibrations over the working volume")
    compare.add_argument("a", metavar="A.yaml")
    compare.add_argument("b", metavar="B.yaml")
    compare.add_argument("--json", action="store_true", help="print one JSON object")
    compare.set_defaults(handler=run_compare)
    refit = sub.add_parser("camera-robot", help="camera→robot point-cloud re-fit (simulated lab: --sim)")
    refit.add_argument("--sim", action="store_true", help="run against the simulated lab (robot twin, rendered "
                       "marker); on hardware the procedure runs from the console")
    refit.add_argument("--calibration", required=True, metavar="FILE", help="the stereo calibration to re-fit (.yaml/.mat)")
    refit.add_argument("--points", type=int, default=None, metavar="N", help="robot positions (default 48)")
    refit.add_argument("--visits", type=int, default=None, metavar="V", help="passes through the cloud (default 2)")
    refit.add_argument("--seed", type=int, default=0)
    refit.add_argument("--out", metavar="FILE", help="write the calibration with the re-fitted T_robot_camera (.yaml)")
    refit.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    refit.add_argument("--json", action="store_true", help="print one JSON object")
    refit.set_defaults(handler=run_camera_robot)
    from server.commands.calibrate_actuators import add_subcommand as add_actuators  # `calibrate actuators`
    add_actuators(sub)


# --- image pairs ------------------------------------------------------------------------------

def find_image_pairs(folder: Path) -> list[tuple[str, Path, Path]]:
    """[(suffix, left path, right path)] sorted by suffix; CliError for unmatched files."""
    if not folder.is_dir():
        raise CliError(f"--images: {folder} is not a folder")
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        stem = path.stem
        for side in sides:
            if stem.lower().startswith(side):
                suffix = stem[len(side):]
                if suffix in sides[side]:
                    raise CliError(f"--images: {path.name} and {sides[side][suffix].name} are both {side}{suffix}; "
                                   "keep one image per name")
                sides[side][suffix] = path
    if not sides["left"] and not sides["right"]:
        raise CliError(f"--images: no left*/right* images in {folder} (expected e.g. left01.png and right01.png)")
    unmatched = sorted(set(sides["left"]) ^ set(sides["right"]))
    if unmatched:
        suffix = unmatched[0]
        have, missing = ("left", "right") if suffix in sides["left"] else ("right", "left")
        more = f" (and {len(unmatched) - 1} more unmatched)" if len(unmatched) > 1 else ""
        raise CliError(f"--images: {sides[have][suffix].name} has no matching {missing}{suffix}.* in {folder}{more}")
    return [(suffix, sides["left"][suffix], sides["right"][suffix]) for suffix in sorted(sides["left"])]


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CliError(f"--images: {path.name} cannot be read as an image (corrupt or not an image)")
    return image


class ProgressBar:
    """A one-line progress bar on a stream (stderr): on_progress(done, total, message)."""

    def __init__(self, label: str, stream=None) -> None:
        self.label = label
        self._stream = stream

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr  # looked up late: tests swap stderr

    def __call__(self, done: int, total: int, message: str) -> None:
        filled = int(_BAR_WIDTH * done / max(total, 1))
        bar = "#" * filled + "." * (_BAR_WIDTH - filled)
        end = "\n" if done >= total else ""
        self.stream.write(f"\r{self.label} [{bar}] {done}/{total} {message[:40]:<40}{end}")
        self.stream.flush()


# --- stereo -----------------------------------------------------------------------------------

def _check_out(out: Path, force: bool) -> None:
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise CliError(f"--out: {out} must end in .yaml or .yml (OpenCV FileStorage YAML)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"--out: the folder {parent} does not exist")
    if out.exists() and not force:
        raise CliError(f"--out: {out} exists; choose another name or pass --force to overwrite it")


def run_stereo(args: argparse.Namespace) -> int:
    try:
        board = Board(*parse_pattern(args.pattern), square_mm=args.square_mm)
    except ValueError as error:
        option = "--pattern" if str(error).startswith("pattern") else "--square-mm"
        raise CliError(f"{option}: {str(error).split(': ', 1)[-1]}") from error
    out = Path(args.out)
    _check_out(out, args.force)
    previous = _load_for_comparison(args.compare_with) if args.compare_with else None
    files = find_image_pairs(Path(args.images))
    pairs = [(suffix, read_image(left), read_image(right)) for suffix, left, right in files]

    quiet = bool(args.json)
    try:
        views, failures, size = detect_stereo_views(pairs, board, refine="none" if args.fast else "subpix",
                                                    on_progress=ProgressBar("detect   "))
    except ValueError as error:
        raise CliError(f"--images: {str(error).split(': ', 1)[-1]}") from error
    if not views:
        guess = next((g for g in (guess_pattern_size(pairs[0][1]), guess_pattern_size(pairs[0][2])) if g), None)
        hint = (f"; the images show a {guess[0]}x{guess[1]} board: try --pattern {guess[0]}x{guess[1]}"
                if guess and guess != board.pattern_size else "")
        raise CliError(f"--pattern: no {board.pattern_text} board found in both images of any of the "
                       f"{len(pairs)} pairs{hint}")
    if len(views) < MIN_VIEWS:
        names = ", ".join(name for name, _ in failures[:3])
        raise CliError(f"--images: the board was found in both images of only {len(views)} of {len(pairs)} pairs "
                       f"(need {MIN_VIEWS}); not found in {names}")
    if not quiet:
        for name, reason in failures:
            print(f"pair {name}: skipped, {reason}", file=sys.stderr)
    try:
        result = calibrate_stereo(views, board, size, mode=args.mode, drop_outliers=args.drop_outliers,
                                  on_progress=ProgressBar("calibrate"))
    except (ValueError, cv2.error) as error:
        raise CliError(f"calibration failed: {str(error).strip().splitlines()[-1]}") from error
    comparison = None
    if previous is not None:
        comparison = _compare_new_with(previous, result.rig, args.compare_with)
    comment = (f"mothership calibrate stereo: {len(result.view_names)} of {len(pairs)} pairs from {args.images}, "
               f"board {board.pattern_text} x {board.square_mm:g} mm, RMS {result.rms_px:.4f} px, mode {result.mode}")
    # Re-check just before writing: another process may have created the file meanwhile.
    _check_out(out, args.force)
    save_stereo_rig(result.rig, out, comment=comment)
    summary = calibration_summary(result, pairs_found=len(views), pairs_total=len(pairs), failures=failures)
    summary["out"] = str(out)
    if comparison is not None:
        summary["comparison"] = comparison
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0


def calibration_summary(result: StereoCalibration, *, pairs_found: int, pairs_total: int,
                        failures: list[tuple[str, str]]) -> dict:
    """The JSON-ready report: rms, pairs found/used, per-view errors and the Table 3.1 parameters."""
    return {
        "rms_px": result.rms_px,
        "pairs_total": pairs_total,
        "pairs_found": pairs_found,
        "pairs_used": len(result.view_names),
        "pairs_not_found": [{"name": name, "reason": reason} for name, reason in failures],
        "dropped_views": list(result.dropped_views),
        "per_view_rms_px": [{"name": name, "left": float(e[0]), "right": float(e[1])}
                            for name, e in zip(result.view_names, result.per_view_rms_px)],
        "parameters": result.table_3_1(),
    }


def format_summary(summary: dict) -> str:
    p = summary["parameters"]
    lines = [f"stereo RMS {summary['rms_px']:.4f} px; pairs: {summary['pairs_found']} of {summary['pairs_total']} "
             f"found, {summary['pairs_used']} used" + (f", dropped {', '.join(summary['dropped_views'])}"
                                                      if summary["dropped_views"] else ""),
             f"{'parameter':<20}{'left (±1σ)':<45}  right (±1σ)"]

    def row(label: str, key: str, std_key: str, fmt: str) -> str:
        cells = []
        for side in ("left", "right"):
            values, stds = p[side][key], p[side][std_key]
            cells.append(" ".join(f"{v:{fmt}}±{s:.2g}" for v, s in zip(values, stds)))
        return f"{label:<20}{cells[0]:<45}  {cells[1]}"

    lines += [row("fc [px]", "fc_px", "fc_std_px", ".2f"), row("cc [px]", "cc_px", "cc_std_px", ".2f"),
              row("kc", "kc", "kc_std", ".4f")]
    lines.append("om [rad]            " + " ".join(f"{v:.5f}±{s:.2g}" for v, s in zip(p["om_rad"], p["om_std_rad"])))
    lines.append("T [mm]              " + " ".join(f"{v:.3f}±{s:.2g}" for v, s in zip(p["T_mm"], p["T_std_mm"]))
                 + f"  (|T| = {p['baseline_mm']:.3f})")
    worst = sorted(summary["per_view_rms_px"], key=lambda v: -max(v["left"], v["right"]))[:3]
    lines.append("worst views: " + ", ".join(f"{v['name']} {max(v['left'], v['right']):.3f} px" for v in worst))
    if "comparison" in summary:
        c = summary["comparison"]
        lines.append(f"against {c['previous']}: median {c['raw_mm']['median']:.3f} mm raw, "
                     f"{c['aligned_mm']['median']:.3f} mm after the rigid fit (max {c['aligned_mm']['max']:.3f} mm); "
                     "re-fit the camera→robot transform before applying cups")
    lines.append(f"written to {summary['out']}")
    return "\n".join(lines)


# --- compare ----------------------------------------------------------------------------------

def _load_for_comparison(path: str):
    try:
        return load_stereo_rig(path)
    except ValueError as error:
        raise CliError(f"--compare-with: {error}") from error


def _compare_new_with(previous, new, path: str) -> dict:
    from core.calibration.compare import compare_calibrations

    if previous.left.image_size != new.left.image_size or previous.right.image_size != new.right.image_size:
        raise CliError(f"--compare-with: {path} is a calibration for {previous.left.width_px}×{previous.left.height_px} "
                       f"images but these images are {new.left.width_px}×{new.left.height_px}; nothing was written")
    report = compare_calibrations(previous, new).as_dict()
    report["previous"] = str(path)
    return report


def run_compare(args: argparse.Namespace) -> int:
    from core.calibration.compare import compare_calibrations

    rigs = []
    for option, path in (("A", args.a), ("B", args.b)):
        try:
            rigs.append(load_stereo_rig(path))
        except ValueError as error:
            raise CliError(f"{option}: {error}") from error
    a, b = rigs
    if a.left.image_size != b.left.image_size or a.right.image_size != b.right.image_size:
        raise CliError(f"B: {args.b} is a calibration for {b.left.width_px}×{b.left.height_px} images but {args.a} is "
                       f"for {a.left.width_px}×{a.left.height_px}; calibrations of different resolutions cannot be "
                       "compared")
    comparison = compare_calibrations(a, b)
    report = comparison.as_dict()
    report.update({"a": str(args.a), "b": str(args.b)})
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"working volume: {report['points']} points, depth {report['depth_range_mm'][0]:.0f}–"
          f"{report['depth_range_mm'][1]:.0f} mm in front of A's left camera")
    for key, label in (("raw_mm", "in the camera frame (raw)"), ("aligned_mm", "after the rigid fit B→A")):
        s = report[key]
        print(f"{label:<28} median {s['median']:.3f} mm, p95 {s['p95']:.3f} mm, max {s['max']:.3f} mm")
    print(f"rigid fit B→A: rotation {report['fit_rotation_deg']:.4f}°, translation {report['fit_translation_mm']:.3f} mm")
    print(f"baseline |T|: A {a.baseline_mm:.3f} mm, B {b.baseline_mm:.3f} mm")
    if not math.isfinite(report["aligned_mm"]["max"]):
        return 1
    return 0


def run_camera_robot(args: argparse.Namespace) -> int:
    """`calibrate camera-robot --sim`: the point-cloud re-fit with the snapped marker, and the sim's
    ground-truth check reported both ways (robot-realised: acceptance; world frame: + Table 5.4)."""
    from drivers.errors import ConfigError  # noqa: PLC0415
    from drivers.sim.world_config import load_world_table  # noqa: PLC0415
    from core.frames import transform_points  # noqa: PLC0415
    from server.calibration.camera_to_robot_procedure import (  # noqa: PLC0415
        DEFAULT_CLOUD_POINTS,
        DEFAULT_CLOUD_VISITS,
        cloud_targets_camera,
        poses_for_marker_targets,
        run_point_cloud,
        save_T_robot_camera,
    )
    from server.calibration.sim_session import (  # noqa: PLC0415
        sim_calibration_lab,
        sim_ground_truth_check,
        snap_marker_observer,
    )

    if not args.sim:
        raise CliError("--sim: only the simulated lab is supported from the command line; on hardware run the "
                       "re-fit from the console's calibration page (it needs the live cameras and the arm)")
    points = DEFAULT_CLOUD_POINTS if args.points is None else args.points
    visits = DEFAULT_CLOUD_VISITS if args.visits is None else args.visits
    if points < 6:
        raise CliError(f"--points: a point cloud needs at least 6 robot positions, got {points}")
    if not 1 <= visits <= 10:
        raise CliError(f"--visits: expected 1..10, got {visits}")
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_out(out, args.force)
    try:
        rig = load_stereo_rig(args.calibration)
    except ConfigError as error:
        raise CliError(f"--calibration: {error}") from error
    table = load_world_table()
    table = {**table, "seed": args.seed, "render": {**table.get("render", {}), "glint_probability": 0.0}}
    # The simulated lab as the procedure meets it: the robot twin carrying the world's effector and
    # marker, the teat rig in place, the pairs read from the world's stereo cameras after each stop.
    with sim_calibration_lab(table, seed=args.seed) as lab:
        world = lab.world
        truth = world.true_rig
        if rig.left.image_size != truth.left.image_size or rig.right.image_size != truth.right.image_size:
            raise CliError(f"--calibration: it is for {rig.left.width_px}×{rig.left.height_px} images but the "
                           f"simulated cameras are {truth.left.width_px}×{truth.left.height_px}; it is from another "
                           "camera or resolution")
        if not world.draws_marker:
            raise CliError("world.marker.enabled: the simulated effector carries no calibration marker; enable it "
                           "in config/world.toml")
        marker = lab.marker_flange_mm
        guess = rig.T_robot_camera if rig.T_robot_camera is not None else world.mount.T
        guess_source = "the calibration's T_robot_camera" if rig.T_robot_camera is not None else "the configured mount"
        poses = poses_for_marker_targets(transform_points(guess, cloud_targets_camera(rig, points, args.seed)), marker)
        observer = snap_marker_observer(lab, rig, guess)
        try:
            cloud = run_point_cloud(lab.robot, observer, rig, poses=poses, marker_flange_mm=marker,
                                    visits=visits, speed="fast",
                                    on_progress=None if args.json else ProgressBar("re-fit   "))
        except ValueError as error:
            raise CliError(f"camera-robot: {error}") from error
        check = sim_ground_truth_check(world, lab.twin, rig, cloud.rigid.T_robot_camera)
    if out is not None:
        _check_out(out, args.force)
        save_T_robot_camera(rig, cloud.rigid.T_robot_camera, out,
                            comment=f"mothership calibrate camera-robot --sim: {len(cloud.points_camera)} positions x "
                                    f"{visits} visits, marker snapped in both images of the lab's cameras")
    body = cloud.as_dict()
    summary = {"calibration": args.calibration, "guess": guess_source, "positions": len(poses), "visits": visits,
               "measured": len(cloud.points_camera), "rejected": body["rejected"],
               "rigid": {k: body["rigid"][k] for k in ("T_robot_camera", "orthogonality_errors", "rms_mm")},
               "affine_orthogonality_errors": body["affine"]["orthogonality_errors"],
               "tips_vs_robot_truth_mm": check["robot_mm"], "tips_vs_world_truth_mm": check["world_mm"],
               "robot_mean_error_mm": check["robot_mean_error_mm"], "what": check["what"],
               "out": None if out is None else str(out)}
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    r, w = check["robot_mm"], check["world_mm"]
    lines = [f"camera→robot point cloud (simulated lab): {len(cloud.points_camera)} of {len(poses)} positions measured "
             f"× {visits} visits (marker snapped in both images, predicted from {guess_source})",
             f"  rigid fit: residual RMS {body['rigid']['rms_mm']:.3f} mm, orthogonality "
             f"{max(abs(e) for e in body['rigid']['orthogonality_errors']):.1e} (thesis least squares: "
             f"{max(abs(e) for e in body['affine']['orthogonality_errors']):.1e})",
             f"  teat tips over the working volume ({check['points']} points, exact pixels):",
             f"    vs the ground truth as the robot realises it (ACCEPTANCE: < 0.5 / 1.0 mm): median "
             f"{r['median']:.3f} mm, p95 {r['p95']:.3f} mm",
             f"    vs the simulated world frame: median {w['median']:.3f} mm, p95 {w['p95']:.3f} mm — includes the robot's "
             f"mean pose error {check['robot_mean_error_mm']} mm (thesis Table 5.4), which no robot-referenced "
             "calibration can see; placing cups sees the first figure"]
    for rejected in body["rejected"]:
        lines.append(f"  position {rejected['pose']} dropped: {rejected['reason']}")
    if out is not None:
        lines.append(f"  written: {out}")
    print("\n".join(lines))
    return 0
