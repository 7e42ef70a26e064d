"""The simulated GatherTransport backend: a scripted gripper really gathers the scatter."""

import numpy as np

from diffskill_ros.tasks import load_task
from diffskill_ros.tasks.generators import make_configuration


def test_scripted_gripper_gathers_the_scatter():
    task = load_task("GatherTransport", {"generator": {"gathered": "simulated"}})
    for i in range(10):
        cfg = make_configuration(task, "train", i, profile="tiny")
        if cfg.stage == "scatter->gathered":
            break
    else:
        raise AssertionError("no scatter->gathered configuration in the first 10")
    init, goal = cfg.init_particles, cfg.goal_particles
    assert len(goal) == len(init)  # same mass
    spread = lambda p: np.ptp(p[:, [0, 2]], axis=0)  # noqa: E731  (x, z extents)
    assert (spread(goal) < 0.7 * spread(init)).all(), (spread(init), spread(goal))
    assert np.isfinite(goal).all()
