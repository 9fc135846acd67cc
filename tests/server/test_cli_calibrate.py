"""`mothership calibrate`: the real XIMEA images, and every bad input as one line with exit code 2."""

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.calibration_files import load_stereo_rig, save_stereo_rig
from server.cli import main

REAL = Path("/work/shared/data/stereo_ximea_9x6")
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="real XIMEA images not present")


def copy_pairs(target: Path, numbers) -> Path:
    target.mkdir(exist_ok=True)
    for n in numbers:
        for side in ("left", "right"):
            shutil.copy(REAL / f"{side}{n:02d}.jpg", target / f"{side}{n:02d}.jpg")
    return target


def run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.slow
@needs_real
def test_real_ximea_images_all_25_pairs_rms_below_quarter_pixel(tmp_path, capsys):
    out = tmp_path / "ximea.yaml"
    started = time.perf_counter()
    code, stdout, err = run(["calibrate", "stereo", "--images", str(REAL), "--pattern", "9x6", "--square-mm", "25",
                             "--out", str(out), "--json"], capsys)
    elapsed = time.perf_counter() - started
    assert code == 0, err
    report = json.loads(stdout)
    print(f"real-data calibration took {elapsed:.1f} s, RMS {report['rms_px']:.4f} px")
    assert report["pairs_found"] == 25 and report["pairs_used"] == 25 and report["pairs_total"] == 25
    assert report["rms_px"] <= 0.25
    assert len(report["per_view_rms_px"]) == 25
    # 25 mm squares: the README's baseline of ~3.83 squares is ~96 mm.
    assert 90.0 < report["parameters"]["baseline_mm"] < 100.0
    rig = load_stereo_rig(out)
    assert rig.left.image_size == (640, 512)
    assert rig.left.std is not None and rig.T_std is not None
    assert np.allclose(rig.T, report["parameters"]["T_mm"])
    assert "detect" in err and "#" * 30 in err  # the progress bar reached its end


@needs_real
def test_unmatched_files(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 2])
    (folder / "right02.jpg").unlink()
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(tmp_path / "c.yaml")], capsys)
    assert code == 2
    assert "left02.jpg has no matching right02" in error_line(err)
    assert not (tmp_path / "c.yaml").exists()


@needs_real
def test_unreadable_image(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 2])
    (folder / "right01.jpg").write_bytes(b"not a jpeg at all")
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(tmp_path / "c.yaml")], capsys)
    assert code == 2
    assert "right01.jpg cannot be read as an image" in error_line(err)
    assert not (tmp_path / "c.yaml").exists()


@needs_real
def test_wrong_pattern_size_suggests_the_right_one(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 3])
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "7x7", "--square-mm", "25",
                        "--out", str(tmp_path / "c.yaml"), "--fast"], capsys)
    assert code == 2
    line = error_line(err)
    assert "no 7x7 board found" in line and "--pattern 9x6" in line
    assert not (tmp_path / "c.yaml").exists()


@needs_real
def test_too_few_views(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 2, 3])
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(tmp_path / "c.yaml"), "--fast"], capsys)
    assert code == 2
    assert "only 3 of 3 pairs (need 4)" in error_line(err)
    assert not (tmp_path / "c.yaml").exists()


@needs_real
def test_mixed_resolutions(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 2])
    image = cv2.imread(str(folder / "right02.jpg"))
    cv2.imwrite(str(folder / "right02.jpg"), cv2.resize(image, (320, 256)))
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(tmp_path / "c.yaml"), "--fast"], capsys)
    assert code == 2
    assert "02 right image is 320×256 but the first is 640×512" in error_line(err)


def test_existing_output_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "c.yaml"
    out.write_text("precious")
    (tmp_path / "imgs").mkdir()
    code, _, err = run(["calibrate", "stereo", "--images", str(tmp_path / "imgs"), "--pattern", "9x6",
                        "--square-mm", "25", "--out", str(out)], capsys)
    assert code == 2
    assert "exists" in error_line(err) and "--force" in error_line(err)
    assert out.read_text() == "precious"


@pytest.mark.parametrize("argv, message", [
    (["--pattern", "9by6"], "--pattern: expected COLSxROWS"),
    (["--square-mm", "-3"], "--square-mm: expected a positive size"),
    (["--out", "{tmp}/c.txt"], "must end in .yaml"),
    (["--images", "{tmp}/nowhere"], "is not a folder"),
    (["--images", "{tmp}/empty"], "no left*/right* images"),
])
def test_bad_arguments(tmp_path, capsys, argv, message):
    (tmp_path / "empty").mkdir()
    base = {"--images": str(tmp_path / "empty"), "--pattern": "9x6", "--square-mm": "25",
            "--out": str(tmp_path / "c.yaml")}
    base.update({argv[0]: argv[1].format(tmp=tmp_path)})
    code, _, err = run(["calibrate", "stereo", *[x for kv in base.items() for x in kv]], capsys)
    assert code == 2
    assert message in error_line(err)


def test_compare_refuses_calibrations_of_another_resolution(tmp_path, capsys):
    import dataclasses
    rig = load_stereo_rig("calibration/thesis_table_3_1.yaml")
    small = dataclasses.replace(rig, left=dataclasses.replace(rig.left, width_px=640, height_px=512),
                                right=dataclasses.replace(rig.right, width_px=640, height_px=512))
    save_stereo_rig(small, tmp_path / "small.yaml")
    code, _, err = run(["calibrate", "compare", "calibration/thesis_table_3_1.yaml", str(tmp_path / "small.yaml")],
                       capsys)
    assert code == 2
    assert "different resolutions" in error_line(err)


def test_compare_of_a_calibration_with_itself_is_zero(capsys):
    code, out, err = run(["calibrate", "compare", "calibration/thesis_table_3_1.yaml",
                          "calibration/thesis_table_3_1.yaml", "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    assert report["raw_mm"]["max"] < 1e-6 and report["aligned_mm"]["max"] < 1e-6
    assert report["points"] > 50


@needs_real
def test_compare_with_a_calibration_of_another_resolution_writes_nothing(tmp_path, capsys):
    folder = copy_pairs(tmp_path / "imgs", [1, 2, 3, 4, 5])
    out = tmp_path / "c.yaml"
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(out), "--fast", "--compare-with", "calibration/thesis_table_3_1.yaml"], capsys)
    assert code == 2
    assert "is a calibration for 1360×1024 images but these images are 640×512" in error_line(err)
    assert not out.exists()
    first = tmp_path / "first.yaml"
    code, _, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                        "--out", str(first), "--fast"], capsys)
    assert code == 0, err
    code, stdout, err = run(["calibrate", "stereo", "--images", str(folder), "--pattern", "9x6", "--square-mm", "25",
                             "--out", str(out), "--json", "--compare-with", str(first)], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["comparison"]["previous"] == str(first)
    assert report["comparison"]["aligned_mm"]["max"] <= report["comparison"]["raw_mm"]["max"] + 1e-9


def test_camera_robot_sim_reports_both_ground_truths_and_writes_the_transform(tmp_path, capsys):
    out = tmp_path / "refit.yaml"
    code, text, err = run(["calibrate", "camera-robot", "--sim", "--calibration", "calibration/sim_lab.yaml",
                           "--points", "8", "--visits", "1", "--out", str(out), "--json"], capsys)
    assert code == 0, err
    body = json.loads(text)
    assert body["measured"] >= 6 and max(abs(e) for e in body["rigid"]["orthogonality_errors"]) < 1e-9
    robot, world = body["tips_vs_robot_truth_mm"], body["tips_vs_world_truth_mm"]
    # the world-frame figure carries the robot's Table 5.4 mean error (0.63 mm); the robot-realised one does not
    assert robot["median"] < 0.5 and world["median"] > robot["median"] + 0.3
    assert body["robot_mean_error_mm"] == [-0.44, -0.45, 0.02]
    assert np.allclose(load_stereo_rig(out).T_robot_camera, body["rigid"]["T_robot_camera"])
    before = out.read_bytes()
    code, _, err = run(["calibrate", "camera-robot", "--sim", "--calibration", "calibration/sim_lab.yaml",
                        "--points", "8", "--out", str(out)], capsys)
    assert code == 2 and "exists" in error_line(err) and out.read_bytes() == before


def test_camera_robot_bad_input(tmp_path, capsys):
    code, _, err = run(["calibrate", "camera-robot", "--calibration", "calibration/sim_lab.yaml"], capsys)
    assert code == 2 and "--sim" in error_line(err)
    rig = load_stereo_rig("calibration/sim_lab.yaml")
    text = (Path(__file__).parents[2] / "config" / "calibration" / "sim_lab.yaml").read_text()
    other = tmp_path / "other.yaml"
    other.write_text(text.replace(f"image_width: {rig.left.width_px}", "image_width: 640"))
    code, _, err = run(["calibrate", "camera-robot", "--sim", "--calibration", str(other)], capsys)
    assert code == 2 and "another camera or resolution" in error_line(err)
    code, _, err = run(["calibrate", "camera-robot", "--sim", "--calibration", "calibration/sim_lab.yaml",
                        "--points", "4"], capsys)
    assert code == 2 and "at least 6" in error_line(err)
