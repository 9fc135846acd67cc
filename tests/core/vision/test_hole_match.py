"""match_hole: the hole of the expected size near a prediction, to a few hundredths of a pixel;
refused when absent, of the wrong size, ambiguous or too far."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.vision.hole_match import match_hole
from tests.core.vision.synthetic_tips import BACKGROUND_DN, FACE_DN, HOLE_DN, _disc


def _image(holes: list[tuple[float, float, float]], size: tuple[int, int] = (120, 160)) -> np.ndarray:
    image = np.full(size, BACKGROUND_DN)
    for u, v, r in holes:
        _disc(image, np.array([u, v]), 4.0 * r, FACE_DN)
    for u, v, r in holes:
        _disc(image, np.array([u, v]), r, HOLE_DN)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


@settings(max_examples=40, deadline=None)
@given(st.floats(60.0, 100.0), st.floats(45.0, 75.0), st.floats(2.5, 5.0), st.floats(-7.0, 7.0), st.floats(-7.0, 7.0))
def test_the_hole_is_found_to_a_twentieth_of_a_pixel_from_anywhere_in_the_search_radius(u, v, r, du, dv):
    image = _image([(u, v, r)])
    match = match_hole(image, (u + du, v + dv), expected_radius_px=r, search_radius_px=10.0)
    assert match.found, match.reason
    assert np.hypot(*(match.pixel - (u, v))) < 0.05
    assert 0.35 <= match.score <= 1.0
    assert match.moved_px == pytest.approx(np.hypot(*(match.pixel - (u + du, v + dv))))


def test_no_hole_a_hole_of_the_wrong_size_or_out_of_reach_is_not_taken():
    blank = np.full((120, 160), 150, np.uint8)
    assert not match_hole(blank, (80, 60), expected_radius_px=3.5, search_radius_px=10).found
    big = _image([(80.0, 60.0, 10.0)])  # a dark disc three times the hole's radius: not this tip's hole
    far = _image([(80.0, 60.0, 3.5)])
    for image, guess in ((big, (80, 60)), (far, (80 + 16, 60))):
        match = match_hole(image, guess, expected_radius_px=3.5, search_radius_px=10)
        assert not match.found and match.score == 0.0 and match.reason
        np.testing.assert_array_equal(match.pixel, guess)  # the prediction is given back, never a guess


def test_two_like_holes_within_reach_are_ambiguous_and_refused():
    image = _image([(70.0, 60.0, 3.5), (86.0, 60.0, 3.5)])
    match = match_hole(image, (78.0, 60.0), expected_radius_px=3.5, search_radius_px=10)
    assert not match.found and "ambiguous" in match.reason
    # seen from nearer one of them, with the other beyond the search radius, it is taken
    near = match_hole(image, (72.0, 61.0), expected_radius_px=3.5, search_radius_px=6)
    assert near.found and np.hypot(*(near.pixel - (70.0, 60.0))) < 0.05


def test_a_glint_on_the_rim_does_not_pull_the_centroid():
    image = _image([(80.0, 60.0, 3.5)]).astype(float)
    image[56:58, 83:85] = 255  # saturated, on the rim
    match = match_hole(image.astype(np.uint8), (79, 61), expected_radius_px=3.5, search_radius_px=10)
    assert match.found and np.hypot(*(match.pixel - (80.0, 60.0))) < 0.1


def test_bad_arguments_are_refused_naming_them():
    image = _image([(80.0, 60.0, 3.5)])
    with pytest.raises(ValueError, match="expected_radius_px"):
        match_hole(image, (80, 60), expected_radius_px=0.0, search_radius_px=10)
    with pytest.raises(ValueError, match="predicted_px"):
        match_hole(image, (np.nan, 60), expected_radius_px=3.0, search_radius_px=10)
    with pytest.raises(ValueError, match="image"):
        match_hole(np.zeros((0,)), (1, 1), expected_radius_px=3.0, search_radius_px=10)
    outside = match_hole(image, (500, 60), expected_radius_px=3.0, search_radius_px=10)
    assert not outside.found and "outside" in outside.reason


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4000), st.integers(0, 2**31 - 1), st.sampled_from([np.uint8, np.float32]))
def test_the_fast_percentiles_are_numpys(size, seed, dtype):
    """hole_match's percentiles (one partition) give np.percentile's numbers, ties and tiny windows included."""
    from core.vision.hole_match import _percentiles  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    values = rng.integers(0, 256, size).astype(dtype)
    if dtype is np.float32:
        values = values + rng.random(size).astype(np.float32)
    for q in ((0.2, 60.0), (50.0,), (0.0, 100.0)):
        np.testing.assert_allclose(_percentiles(values, *q), np.percentile(values, q), rtol=1e-6, atol=1e-4)
