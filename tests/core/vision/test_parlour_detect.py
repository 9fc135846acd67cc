"""Teat detection in the parlour scene (core/vision/parlour_candidates.py and teat_detect.py's
scene="parlour"): real-looking rounded teats with no hole, whose tip (the lowest point of the end)
lies inside the end's outline. On pairs rendered by the simulated lab's cameras with cows drawn in
the parlour scene; the world's truth sets the scene and checks, never the detector."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.frames import transform_points
from core.vision.teat_candidates import CANDIDATE_FINDERS, find_candidates
from core.vision.teat_detect import detect_teats
from drivers.sim.parlour_cow import stall_pose
from drivers.sim.teat_rig import TeatGeometry
from tests.core.vision.test_teat_detect import Lab, _marker_in_view_pose

FOUND_PX = 10.0       # the bench's: a parlour tip is found within 10 px (~3 mm) of its true projection
TIP_MM = 6.0          # ... and placed within 6 mm (the bench's p95 target is 4 mm: one teat in 20 is beyond)
SIDES = ("left", "right")


@pytest.fixture(scope="module")
def lab():
    return Lab()


def _parlour(lab: Lab, cow: int, t_s: float, frame_id: int = 1):
    lab.effector_away()
    lab.world.new_cow(cow, scene="parlour")
    left, right, t = lab.render(frame_id=frame_id, t_s=t_s)
    return left, right, t


def _check_four(detection, truth_mm, truth_px):
    assert detection.scene == "parlour"
    assert [t.id for t in detection.teats] == [1, 2, 3, 4]
    assert [t.source for t in detection.teats] == ["stereo"] * 4, detection.notes
    errors = []
    for k, teat in enumerate(detection.teats):
        for side in SIDES:
            pixel = teat.left if side == "left" else teat.right
            # its own true tip (the label is right), not just any
            assert np.hypot(*(pixel - truth_px[side][k])) < FOUND_PX, (teat.id, side, pixel, truth_px[side][k])
        errors.append(float(np.linalg.norm(teat.robot_mm - truth_mm[k])))
        assert 0.0 < teat.score <= 1.0
    assert max(errors) < TIP_MM, errors
    assert float(np.median(errors)) < 2.0, errors
    return errors


@pytest.mark.parametrize("cow,t_s", [(3, 15.8), (10, 41.7), (21, 82.4), (25, 97.2)])
def test_four_teats_found_and_labelled_on_seeded_parlour_cows(lab, cow, t_s):
    left, right, t = _parlour(lab, cow, t_s)
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    _check_four(detection, lab.world.true_tips_robot(t), lab.world.true_pixels(t))


def test_the_tip_is_below_the_end_circle_not_on_the_outline(lab):
    """The finder's candidate is the end's outline circle; the tip the detector reports is inside
    it (the floor cameras look up at ~45°), several pixels above the outline's bottom."""
    left, right, t = _parlour(lab, 21, 82.4)
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    for match in detection.matches:
        circle = detection.candidates["left"][match.left]
        teat = next(t for t in detection.teats if t.left is not None
                    and np.hypot(*(t.left - circle.pixel)) < circle.size_px)
        below_centre = teat.left[1] - circle.pixel[1]
        above_bottom = circle.pixel[1] + circle.size_px - teat.left[1]
        assert 0.3 * circle.size_px < below_centre < circle.size_px, (below_centre, circle.size_px)
        assert above_bottom > 4.0, above_bottom


@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(teat=st.integers(0, 3), d=st.tuples(*[st.floats(-5.0, 5.0)] * 3))
def test_a_teat_moved_by_d_moves_its_estimate_by_d(lab, teat, d):
    """Cow 3: one teat moved d mm (its end and its root with it, the udder where it was); same
    frame (noise, lighting, sway instant). Its estimate moves by d within the detector's own
    scatter (a few tenths of a mm mostly, up to ~2.5 mm: its p95); the others do not move."""
    d = np.array(d)
    left, right, t = _parlour(lab, 3, 50.0, frame_id=10_000)
    before = detect_teats(left, right, lab.rig, scene="parlour")
    udder = lab.world.cow.udder
    tips = udder.tips_mm.copy()
    tips[teat] += d
    lab.world.cow.udder = TeatGeometry(tips, udder.axes, udder.lengths_mm, udder.diameters_mm, udder.hole_diameter_mm)
    try:
        after_l, after_r, _ = lab.render(frame_id=10_000, t_s=50.0)
    finally:
        lab.world.cow.udder = udder
    after = detect_teats(after_l, after_r, lab.rig, scene="parlour")
    for k in range(4):
        assert before.teats[k].robot_mm is not None and after.teats[k].robot_mm is not None, k
        shift = after.teats[k].robot_mm - before.teats[k].robot_mm
        expected = d if k == teat else np.zeros(3)
        assert np.linalg.norm(shift - expected) < (3.0 if k == teat else 0.5), (k, shift, expected)


def _switch_pixels(lab: Lab, t: float) -> dict[str, np.ndarray]:
    """The tail switch's centre and bottom as seen by each camera ((2, 2) per side)."""
    look = lab.world.parlour_cow
    switch = next(shape for shape in look.shapes if shape.name == "tail switch")
    T_robot_stall = stall_pose(lab.world.cow, t)
    centre = transform_points(T_robot_stall, np.asarray(switch.centre, float)[None, :])[0]
    bottom = centre - np.array([0.0, 0.0, float(switch.semi_mm[2])])
    return lab.projections(np.vstack([centre, bottom]), t)


@pytest.mark.parametrize("cow,t_s", [(10, 20.0), (15, 20.0), (25, 20.0), (34, 20.0)])
def test_the_tail_never_becomes_a_teat(lab, cow, t_s):
    """Cows whose tail switch hangs forward into both images (a dark tuft, a rounded end hanging
    down, 70 mm across, behind her rear teats): no teat is reported on it, the four are found."""
    left, right, t = _parlour(lab, cow, t_s)
    assert lab.world.parlour_cow.tail_in_view
    switch = _switch_pixels(lab, t)
    for side in SIDES:   # its lower end, at least
        assert lab.world.camera_model(side).contains_pixels(switch[side][1:]).all(), f"no switch in the {side} image"
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    truth_px = lab.world.true_pixels(t)
    for teat in detection.teats:
        for side in SIDES:
            pixel = teat.left if side == "left" else teat.right
            if pixel is not None:
                assert np.hypot(*(pixel - truth_px[side][teat.id - 1])) < FOUND_PX, (teat.id, side)
    assert sum(teat.source == "stereo" for teat in detection.teats) == 4


@pytest.mark.parametrize("cow,t_s", [(2, 30.0), (13, 30.0), (21, 30.0), (29, 30.0)])
def test_the_calibration_marker_never_becomes_a_teat(lab, cow, t_s):
    """The marker (a white post, 12 mm in radius like a teat's end, a flat end with a dark dot)
    beside her teats at their depth in both images: its dot is a hole (mostly not a candidate, and
    where it is, it fits no udder), no teat is put on it and the teats keep their labels."""
    world = lab.world
    world.new_cow(cow, scene="parlour")
    marker_px = _marker_in_view_pose(lab, t_s)
    try:
        left, right, _ = lab.render(t_s=t_s)
    finally:
        lab.effector_away()
    detection = detect_teats(left, right, lab.rig, scene="parlour")
    truth_px = world.true_pixels(t_s)
    for teat in detection.teats:
        for side in SIDES:
            pixel = teat.left if side == "left" else teat.right
            if pixel is None:
                continue
            assert np.hypot(*(pixel - marker_px[side][0])) > 30.0, (teat.id, side)
            assert np.hypot(*(pixel - truth_px[side][teat.id - 1])) < FOUND_PX, (teat.id, side)
    assert sum(teat.source == "stereo" for teat in detection.teats) >= 3, detection.notes


def _marker_outline_is_a_candidate_without_the_hole_check(lab) -> bool:
    """(For the test above to mean something: the marker's end IS round enough to be an end candidate
    but for its dot.)"""
    from core.vision.parlour_candidates import ParlourCandidateSettings, find_parlour_candidates  # noqa: PLC0415

    lab.world.new_cow(21, scene="parlour")
    marker_px = _marker_in_view_pose(lab, 30.0)
    try:
        left, right, _ = lab.render(t_s=30.0)
    finally:
        lab.effector_away()
    no_hole_check = ParlourCandidateSettings(hole_contrast=1e9)
    return all(any(np.hypot(*(c.pixel - marker_px[side][0])) < 40.0 for c in find_parlour_candidates(image, no_hole_check))
               for side, image in (("left", left), ("right", right)))


def test_the_marker_would_be_a_candidate_but_for_its_dot(lab):
    assert _marker_outline_is_a_candidate_without_the_hole_check(lab)


def test_the_hose_nozzle_is_no_teat(lab):
    """The lab's teat-like hose nozzle (a rounded-looking 24 mm end with a dark 5 mm bore) in both
    images once she has stepped aside: its bore refuses it as a teat's end."""
    world = lab.world
    nozzle = np.asarray(world.layout.distractor_tip_mm, dtype=np.float64)[None, :]
    world.new_cow(30, scene="parlour")
    lab.t_s += 3.7
    world.move_cow("step", (0.0, 240.0, 0.0), 0.3, lab.t_s - 1.0)
    left, right, t = lab.render(t_s=lab.t_s)
    where = lab.projections(nozzle, t)
    for side, image in (("left", left), ("right", right)):
        assert world.camera_model(side).contains_pixels(where[side])[0], "the nozzle is not in view"
        for candidate in find_candidates(image, scene="parlour"):
            assert np.hypot(*(candidate.pixel - where[side][0])) > 40.0, (side, candidate.pixel)


def test_the_parlour_finder_is_registered_and_auto_picks_the_scene(lab):
    assert {"lab", "parlour"} <= set(CANDIDATE_FINDERS)
    left, right, t = _parlour(lab, 21, 82.4)
    assert detect_teats(left, right, lab.rig, scene="auto").scene == "parlour"
    lab.world.new_cow(21, scene="lab")
    left, right, _ = lab.render(frame_id=2, t_s=82.4)
    assert detect_teats(left, right, lab.rig, scene="auto").scene == "lab"
    with pytest.raises(ValueError, match="scene"):
        detect_teats(left, right, lab.rig, scene="barn")


def test_an_empty_pair_gives_four_missing_teats_in_the_parlour_too(lab):
    blank = np.full((lab.rig.left.height_px, lab.rig.left.width_px), 120, np.uint8)
    detection = detect_teats(blank, blank, lab.rig, scene="parlour")
    assert [t.source for t in detection.teats] == ["missing"] * 4
    assert find_candidates(blank, scene="parlour") == []
