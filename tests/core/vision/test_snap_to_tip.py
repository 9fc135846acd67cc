import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.vision.snap_to_tip import snap_to_hole


def _image_with_hole(centre, radius_px=3.5, size=(120, 160), background=180, hole=25, glint=False):
    """A shaded tip with a dark hole drawn at sub-pixel precision (8× supersampled, then averaged)."""
    scale = 8
    big = np.full((size[0] * scale, size[1] * scale), background, np.uint8)
    # Pixel u covers supersampled columns 8u .. 8u+7, whose centre is 8u + 3.5; draw with 4
    # fractional bits (shift=4) so the centre is placed to 1/16 of a supersampled pixel.
    fx, fy = ((centre[0] * scale + 3.5) * 16, (centre[1] * scale + 3.5) * 16)
    c = (int(round(fx)), int(round(fy)))
    cv2.circle(big, c, int(radius_px * scale * 16), hole, -1, lineType=cv2.LINE_AA, shift=4)
    if glint:
        # a glint on the rim beside the hole (Fig. 5.2b), not covering it
        cv2.circle(big, (c[0] + int((radius_px + 2.5) * scale * 16), c[1]), 2 * scale * 16, 255, -1, shift=4)
    return cv2.resize(big, (size[1], size[0]), interpolation=cv2.INTER_AREA)


@given(u=st.floats(30, 130), v=st.floats(30, 90), du=st.floats(-3, 3), dv=st.floats(-3, 3))
def test_snap_finds_the_hole_centre_to_a_tenth_of_a_pixel(u, v, du, dv):
    image = _image_with_hole((u, v))
    result = snap_to_hole(image, (u + du, v + dv))
    assert result.found
    assert np.hypot(*(result.pixel - (u, v))) < 0.1


def test_glint_on_the_rim_does_not_pull_the_centre():
    image = _image_with_hole((80.3, 60.7), glint=True)
    result = snap_to_hole(image, (82, 59))
    assert result.found and np.hypot(*(result.pixel - (80.3, 60.7))) < 0.2


def test_flat_region_returns_the_click_unchanged_with_a_reason():
    image = np.full((100, 100), 128, np.uint8)
    result = snap_to_hole(image, (50.2, 40.7))
    assert not result.found and "contrast" in result.reason
    np.testing.assert_array_equal(result.pixel, [50.2, 40.7])


def test_bad_input_names_the_argument():
    image = np.zeros((10, 10), np.uint8)
    with pytest.raises(ValueError, match="pixel: .* outside"):
        snap_to_hole(image, (50, 5))
    with pytest.raises(ValueError, match="pixel: contains NaN"):
        snap_to_hole(image, (np.nan, 5))
    with pytest.raises(ValueError, match="image"):
        snap_to_hole(np.zeros(5), (1, 1))


def test_shape_and_border_filters_pick_the_dot_over_a_nearer_edge_band():
    """The calibration marker's wide search: a dark diagonal band (an edge, a shadow) nearer the
    click than the dot wins by distance alone; the fill/aspect and border filters reject it."""
    import cv2
    import numpy as np

    from core.vision.snap_to_tip import snap_to_hole

    image = np.full((120, 120), 200, np.uint8)
    cv2.circle(image, (80, 40), 4, 10, -1)                 # the dot, centre (80, 40)
    cv2.line(image, (30, 70), (60, 90), 10, 3)             # a band inside the window, nearer the click
    cv2.rectangle(image, (0, 110), (119, 119), 10, -1)      # a dark region cut by the window's edge
    click = (55, 70)
    plain = snap_to_hole(image, click, search_radius_px=45, max_area_px=800)
    assert plain.found and np.hypot(*(plain.pixel - (80, 40))) > 10
    filtered = snap_to_hole(image, click, search_radius_px=45, max_area_px=800, exclude_border=True,
                            min_fill=0.55, max_aspect=2.5)
    assert filtered.found and np.hypot(*(filtered.pixel - (80, 40))) < 0.3
