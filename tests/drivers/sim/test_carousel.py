"""The simulated carousel turns continuously: a stall comes in from upstream, passes its origin at the
reference time and goes on downstream; each cow's record carries her hock width (Table 2.1)."""

import numpy as np
import pytest

from drivers.sim.herd import Carousel, Herd, TABLE_2_1_HOCK_WIDTH_MM

R_MM, SPEED_MM_S = 8000.0, 100.0


def _still_cow(carousel, index=3):
    cow = Herd(0, carousel=carousel).cow(index)
    cow.sway_amplitude_mm = np.zeros(3)
    return cow


def test_the_stall_comes_in_from_upstream_before_the_reference_time():
    carousel = Carousel(R_MM, SPEED_MM_S / R_MM, reference_time_s=10.0)
    assert carousel.angle_rad(4.0) == pytest.approx(-6.0 * SPEED_MM_S / R_MM)   # negative before: upstream
    cow = _still_cow(carousel)
    y = [cow.geometry_at(t).tips_mm[:, 1].mean() for t in (0.0, 5.0, 10.0, 15.0)]
    at_origin = _still_cow(Carousel()).geometry_at(0.0).tips_mm[:, 1].mean()
    assert y[2] == pytest.approx(at_origin)                       # at its origin at the reference time
    assert y[0] > y[1] > y[2] > y[3]                              # moving towards −y all along, never waiting
    assert y[0] - y[2] == pytest.approx(10.0 * SPEED_MM_S, rel=0.01)


def test_arriving_places_the_stall_upstream_at_a_given_time():
    base = Carousel(R_MM, SPEED_MM_S / R_MM)
    carousel = base.arriving(1200.0, at_s=3.0)
    assert carousel.reference_time_s == pytest.approx(3.0 + 1200.0 / SPEED_MM_S)
    assert -carousel.angle_rad(3.0) * R_MM == pytest.approx(1200.0)
    with pytest.raises(ValueError, match="stands still"):
        Carousel().arriving(100.0, 0.0)
    with pytest.raises(ValueError, match="radius_mm"):
        Carousel(-1.0, 0.1)


def test_each_cow_has_her_own_hock_width_and_it_does_not_change_her_udder():
    herd = Herd(0)
    widths = np.array([herd.cow(i).hock_width_mm for i in range(400)])
    mean, sigma, low, high = TABLE_2_1_HOCK_WIDTH_MM
    assert widths.min() >= low and widths.max() <= high
    assert abs(widths.mean() - mean) < 8.0 and abs(widths.std() - sigma) < 8.0
    assert herd.cow(7).hock_width_mm == Herd(0).cow(7).hock_width_mm          # seeded
    np.testing.assert_allclose(herd.cow(7).udder.tips_mm, Herd(0, carousel=Carousel(R_MM, 0.01)).cow(7).udder.tips_mm)
