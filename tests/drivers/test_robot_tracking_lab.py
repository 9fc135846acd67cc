"""The simulated lab wires the robot controller's platform encoder to the world's current cow's carousel,
so tracking about the carousel's centre keeps a point fixed in frame C fixed to the cow."""

import math

import numpy as np
import pytest

from drivers.lab import build_lab
from drivers.sim.clock import ManualClock
from drivers.sim.herd import Carousel, Herd

OMEGA = 100.0 / 6000.0  # 0.1 m/s at a 6 m platform radius


def rotate_about(centre, angle, vector):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1], vector[2]])


def test_the_lab_encoder_reads_the_current_cows_carousel():
    clock = ManualClock(100.0)
    lab = build_lab(clock=clock)
    physics, world = lab.twins["robot"].physics, lab.world
    assert physics.has_platform_encoder
    assert physics.encoder_angle_rad(clock.now_s()) == 0.0  # no cow: the rig stands still
    world.herd = Herd(0, stall_origin_robot_mm=world.herd.stall_origin_robot_mm,
                      carousel=Carousel(6000.0, OMEGA, reference_time_s=90.0))
    world.new_cow(3)
    assert physics.encoder_angle_rad(105.0) == pytest.approx(world.cow.carousel.angle_rad(105.0)) \
        == pytest.approx(OMEGA * 15.0)
    world.herd = Herd(0, carousel=Carousel(6000.0, OMEGA, reference_time_s=200.0))
    world.new_cow(4)  # the next cow (her own carousel timing): read afresh
    assert physics.encoder_angle_rad(105.0) == pytest.approx(OMEGA * -95.0)
    np.testing.assert_allclose(world.platform_centre_robot_mm(), world.cow.stall_origin_robot_mm + [6000.0, 0, 0])
    lab.close()


def test_tracking_the_carousel_keeps_the_flange_fixed_to_the_cow():
    clock = ManualClock(100.0)
    lab = build_lab(clock=clock)
    physics, world = lab.twins["robot"].physics, lab.world
    world.herd = Herd(0, stall_origin_robot_mm=world.herd.stall_origin_robot_mm, sway_scale=0.0,
                      carousel=Carousel(6000.0, OMEGA, reference_time_s=100.0))
    cow = world.new_cow(5)
    assert not cow.movements
    with lab:
        centre = world.platform_centre_robot_mm()
        lab.robot.start_tracking(centre[:2], wait_synced=False)
        clock.advance_s(1.0)  # sync takes (1 + √2)·v/A ≈ 0.28 s at the flange's ~114 mm/s
        assert lab.robot.tracking_state()[0] == "ON"
        t1 = clock.now_s()
        flange1 = physics.robot_frame_pose(t1)[:3, 3]
        tips1 = world.true_tips_robot(t1)
        clock.advance_s(3.0)
        t2 = clock.now_s()
        flange2 = physics.robot_frame_pose(t2)[:3, 3]
        tips2 = world.true_tips_robot(t2)
        turned = cow.carousel.angle_rad(t2) - cow.carousel.angle_rad(t1)
        assert np.linalg.norm(flange2 - flange1) > 300.0  # the platform carried the arm ~0.3 m
        for tip1, tip2 in zip(tips1, tips2):
            np.testing.assert_allclose(flange2 - tip2, rotate_about(centre, turned, flange1 - tip1), atol=1e-6)
        np.testing.assert_allclose(lab.robot.pose()[:3, 3], [800.0, 0.0, 600.0], atol=1e-3)  # frame C
        lab.robot.stop_tracking(wait=False)
        clock.advance_s(0.5)
        assert lab.robot.tracking_state()[0] == "OFF" and lab.robot.refresh_status() == "IDLE"
