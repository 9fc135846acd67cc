"""With the udder swaying, the arms follow the teats during the rise and the cups go on (virtual clock:
the following loop's serial exchanges take their wire time, whatever the host)."""

import pytest

from server.executor import JobExecutor, return_cups_to_stand
from server.executor.teat_watch import sim_teat_watch

from .conftest import virtual_lab

COW = 5  # at 10x without following, every cup of this cow dropped (the outcome depends on the sway phase)


@pytest.fixture
def slow_rig():
    with virtual_lab() as lab:
        executor = JobExecutor(lab)
        yield lab, executor
        executor.close()


def _job(lab, executor):
    world = lab.world
    world.new_cow(COW)
    return_cups_to_stand(lab)
    watch = sim_teat_watch(world, lab.clock, sigma_mm=0.5, latency_s=0.08, seed=COW)
    job_id = executor.start_job(teats_robot_mm=world.true_tips_robot(lab.clock.now_s()), schedule="overlapped",
                                teat_watch=watch)
    job = executor.wait(job_id, 60.0)
    assert job["state"] == "done", job["reason"]
    return job, sum(c["state"] == "attached" for c in job["cups"])


def test_with_sway_on_the_arms_follow_and_the_cups_attach(slow_rig):
    lab, executor = slow_rig
    job, attached = _job(lab, executor)
    assert job["planned"].get("arm_follow_updates", 0) >= 3  # the loop ran from the last look to the top
    assert attached == 4, (job["cups"], job["placement_error_mm"])

