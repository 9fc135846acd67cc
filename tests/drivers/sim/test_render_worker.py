"""The renderer in a child process (drivers/sim/render/worker.py) draws exactly the in-process images.

`mothership serve` renders the simulated cameras in a child process so the console's own process
carries what it will on hardware. The child runs the same renderer on the same scene values with the
noise seeded from the same (seed, frame id, side): its images must be identical, bit for bit, frame
after frame (its caches follow the scene as the in-process ones do).
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.cameras.sim_camera import SimCameraConfig, SimStereoPair
from drivers.sim.render.worker import RenderWorker, RenderWorkerError
from drivers.sim.world_config import load_world_table, render_effects
from tests.drivers.sim.world_fixtures import default_world


def test_frames_rendered_in_the_child_are_the_in_process_ones():
    world = default_world()
    world.new_cow(3)
    effects = render_effects(load_world_table())
    here = SimStereoPair(world, effects=effects, seed=5)
    there = SimStereoPair(world, effects=effects, seed=5, render_process=True)
    with here.left, here.right, there.left, there.right:
        assert there._worker is not None and here._worker is None
        for frame_id in range(1, 6):  # the udder sways: patches redrawn, the background kept
            world.clock.advance_s(0.2)
            t_s = world.clock.now_s()
            for side in ("left", "right"):
                a = here.render(side, frame_id, t_s).image
                b = there.render(side, frame_id, t_s).image
                assert a.dtype == b.dtype and a.shape == b.shape
                assert np.array_equal(a, b), f"{side} frame {frame_id}: {np.count_nonzero(a != b)} pixels differ"
        left, right = there.read_pair()  # both in one request
        assert left.frame_id == right.frame_id and left.image.shape == right.image.shape
    assert there._worker is None  # both cameras closed: the child is gone


def test_the_config_asks_for_it_and_a_dead_child_is_an_error_not_a_hang():
    world = default_world()
    pair = SimCameraConfig(render_process=True).build(world=world)
    assert pair.render_process
    assert not SimCameraConfig().build(world=world).render_process  # in process unless asked
    with pair.left, pair.right:
        worker = pair._worker
        worker._process.kill()
        worker._process.join(10.0)
        with pytest.raises(RenderWorkerError, match="gone|closed|failed"):
            pair.read_pair()


def test_a_render_that_fails_in_the_child_is_raised_in_the_parent():
    world = default_world()
    worker = RenderWorker({"left": world.camera_model("left")})
    try:
        with pytest.raises(RenderWorkerError, match="failed"):
            worker.render([("left", np.eye(4), "not a scene", None, (0, 1, 0))])
        scene = world.scene(0.0, 1)  # the child keeps serving after a failed request
        image = worker.render([("left", np.eye(4), scene, render_effects(load_world_table()), (0, 1, 0))])[0]
        assert image.shape[:2] == (1024, 1360)
    finally:
        worker.close()


def test_ctrl_c_to_the_process_group_leaves_the_child_to_its_parent():
    """SIGINT (a terminal's Ctrl-C reaches the child too) does not kill the child mid-frame with a
    traceback: it keeps rendering until its parent closes it."""
    import os  # noqa: PLC0415
    import signal  # noqa: PLC0415

    world = default_world()
    worker = RenderWorker({"left": world.camera_model("left")})
    try:
        os.kill(worker._process.pid, signal.SIGINT)
        image = worker.render([("left", np.eye(4), world.scene(0.0, 1), render_effects(load_world_table()), (0, 1, 0))])[0]
        assert image.shape[:2] == (1024, 1360) and worker._process.is_alive()
    finally:
        worker.close()
    assert worker._process.exitcode == 0
