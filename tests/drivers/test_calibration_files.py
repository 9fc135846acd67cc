"""Calibration files on disk: load by extension, atomic save, clear errors, the shipped thesis rig."""

import os
import re
import runpy
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from core.rigid_fit import orthogonality_errors
from drivers.calibration_files import load_stereo_rig, save_stereo_rig
from drivers.config_files import config_dir
from drivers.errors import ConfigError
from tests.core.thesis_rig import LEFT, OM, RIGHT, T_MM, thesis_rig

SHIPPED = "calibration/thesis_table_3_1.yaml"


def test_save_then_load_round_trips(tmp_path):
    rig = thesis_rig().with_T_robot_camera(np.eye(4))
    path = save_stereo_rig(rig, tmp_path / "rig.yaml", comment="test")
    assert load_stereo_rig(path) == rig
    assert load_stereo_rig(str(path)) == rig
    assert [p.name for p in tmp_path.iterdir()] == ["rig.yaml"]  # no temp file left behind


def test_save_replaces_atomically_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "rig.yml"
    save_stereo_rig(thesis_rig(), target)
    before = target.read_text()

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", explode)
    with pytest.raises(OSError):
        save_stereo_rig(thesis_rig().with_T_robot_camera(np.eye(4)), target)
    assert target.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["rig.yml"]


def test_load_bouguet_mat_file(tmp_path):
    path = tmp_path / "Calib_Results_stereo.mat"
    scipy.io.savemat(path, {"fc_left": LEFT.fc, "cc_left": LEFT.cc, "alpha_c_left": 0.0, "kc_left": LEFT.kc,
                            "fc_right": RIGHT.fc, "cc_right": RIGHT.cc, "alpha_c_right": 0.0,
                            "kc_right": RIGHT.kc, "om": OM, "T": T_MM, "nx": 1360, "ny": 1024})
    assert load_stereo_rig(path) == thesis_rig()


@pytest.mark.parametrize("name, content, message", [
    ("missing.yaml", None, "not found"),
    ("rig.json", b"{}", "unknown calibration format"),
    ("rig.yaml", b"garbage: [", "rig.yaml"),
    ("rig.yaml", b"\xff\xfe\x00", "UTF-8"),
    ("rig.mat", b"nope", "rig.mat"),
])
def test_load_errors_name_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as error:
        load_stereo_rig(path)
    assert name in str(error.value)
    assert isinstance(error.value, ValueError)


def test_save_refuses_other_extensions_and_missing_folders(tmp_path):
    with pytest.raises(ConfigError, match="yaml"):
        save_stereo_rig(thesis_rig(), tmp_path / "rig.mat")
    with pytest.raises(ConfigError, match="does not exist"):
        save_stereo_rig(thesis_rig(), tmp_path / "nope" / "rig.yaml")


def test_shipped_thesis_rig_matches_table_3_1_and_eq_6_5():
    rig = load_stereo_rig(SHIPPED)  # found under config/ from any working directory
    expected = thesis_rig()
    for got, want in ((rig.left, expected.left), (rig.right, expected.right)):
        np.testing.assert_array_equal(got.fc, want.fc)
        np.testing.assert_array_equal(got.cc, want.cc)
        np.testing.assert_array_equal(got.kc, want.kc)
        assert got.image_size == (1360, 1024) and got.alpha_c == 0.0
    np.testing.assert_allclose(rig.left.std.fc, np.array([1.188, 1.264]) / 3)
    np.testing.assert_array_equal(rig.om, OM)
    np.testing.assert_array_equal(rig.T, T_MM)
    # T_robot_camera: a proper rotation, close to the printed eq. 6.5 matrix, translation as printed.
    T = rig.T_robot_camera
    printed = np.array([[-0.063, 0.766, 0.644], [-0.984, 0.007, -0.202], [-0.092, -0.671, 0.739]])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(orthogonality_errors(T)).max() < 1e-12
    assert np.abs(T[:3, :3] - printed).max() < 0.05
    np.testing.assert_array_equal(T[:3, 3], [1765.7, 176.6, 108.6])
    # nearest: no other rotation we try is closer in the Frobenius norm
    from scipy.spatial.transform import Rotation
    best = np.linalg.norm(T[:3, :3] - printed)
    for delta in Rotation.from_rotvec(np.random.default_rng(0).normal(0, 0.02, (200, 3))).as_matrix():
        assert np.linalg.norm(delta @ T[:3, :3] - printed) >= best


# Numbers the generator computes (T_robot_camera's rotation is an SVD, R is Rodrigues(om)) come out
# a few ulps apart with another numpy/LAPACK/OpenCV build (seen: 2.2e-16 in T_robot_camera), and
# OpenCV's YAML writes them to 17 digits, so the file may then differ in the last digit. Floats are
# compared to 1e-12 relative (about 4500 ulps) plus 1e-12 absolute for entries that are zero or
# nearly so: far above rounding, far below anything physical (the entries are rotation entries,
# pixels and millimetres). Everything else in the file (comments, keys and their order, matrix
# rows/cols/dt, integers) must be the same text.
_FLOAT_RTOL = 1e-12
_FLOAT_ATOL = 1e-12


def _yaml_skeleton_and_floats(text: str) -> tuple[list[str], np.ndarray]:
    """The file as tokens with each float replaced by "<float>" (whitespace and line wrapping, which
    follow the digits' widths, dropped), and the floats in order. A float token has a "." or an
    exponent, as OpenCV writes every double ("0.", "1.", "-9.0000000000000002e-06")."""
    skeleton, floats = [], []
    for line in text.splitlines():
        if line.lstrip().startswith(("#", "%")):
            skeleton.append(line)  # comments and the %YAML directive: exactly
            continue
        for token in re.findall(r"[^\s,\[\]]+|[,\[\]]", line):
            if re.fullmatch(r"[-+]?(\d+\.\d*|\.\d+|\d+(\.\d*)?[eE][-+]?\d+)", token):
                skeleton.append("<float>")
                floats.append(float(token))
            else:
                skeleton.append(token)
    return skeleton, np.array(floats)


def test_shipped_file_is_what_the_generator_writes(tmp_path, capsys):
    # Run the shipped generator as `python make_thesis_table_3_1.py` would, from a copy in tmp_path
    # (it writes beside itself), so its comment text is checked too and the shipped file is not touched.
    script = tmp_path / "make_thesis_table_3_1.py"
    shutil.copy(config_dir() / "calibration" / script.name, script)
    runpy.run_path(str(script), run_name="__main__")
    capsys.readouterr()
    written = (tmp_path / "thesis_table_3_1.yaml").read_text(encoding="utf-8")
    shipped = (config_dir() / SHIPPED).read_text(encoding="utf-8")
    written_skeleton, written_floats = _yaml_skeleton_and_floats(written)
    shipped_skeleton, shipped_floats = _yaml_skeleton_and_floats(shipped)
    assert shipped_skeleton == written_skeleton
    assert len(shipped_floats) > 50  # every matrix of the rig (81 numbers), not an empty parse
    np.testing.assert_allclose(shipped_floats, written_floats, rtol=_FLOAT_RTOL, atol=_FLOAT_ATOL)
    # and loaded, the two are the same rig: T_robot_camera to that tolerance; the rest are the thesis's
    # printed decimals (and their thirds), which the 17-digit text carries to the last bit, so exactly
    shipped_rig, written_rig = load_stereo_rig(config_dir() / SHIPPED), load_stereo_rig(tmp_path / "thesis_table_3_1.yaml")
    np.testing.assert_allclose(shipped_rig.T_robot_camera, written_rig.T_robot_camera,
                               rtol=_FLOAT_RTOL, atol=_FLOAT_ATOL)
    assert shipped_rig.with_T_robot_camera(None) == written_rig.with_T_robot_camera(None)
