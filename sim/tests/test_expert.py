"""The scripted experts: a few seeded episodes per task, in-process and through the driver over
Zenoh (the full 50-episode figures are in sim/README.md; `python -m flowactor_sim.expert`)."""

import pytest

from flowactor_sim.expert import run_in_scene, run_over_zenoh, wilson
from flowactor_sim.scene import Scene


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_succeeds_in_process(task):
    scene = Scene(task)
    for seed in (100, 101):
        ok, reward, ik_failures = run_in_scene(scene, seed)
        assert ok and reward == 4 and ik_failures == 0, (task, seed, reward, ik_failures)


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_succeeds_through_the_driver(sim_factory, task):
    _, c = sim_factory("--task", task, "--lockstep", "--camera-every", "1000000")
    ok, reward, ik_failures = run_over_zenoh(c, task, 7)
    assert ok and reward == 4 and ik_failures == 0, (task, reward, ik_failures)


def test_wilson_interval():
    lo, hi = wilson(50, 50)
    assert hi == 1.0 and 0.92 < lo < 0.93
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and 0.27 < hi < 0.28
