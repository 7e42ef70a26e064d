"""LiftSpread's scene is symmetric in z (spatula, board, pin and goals on z = 0.5): a dough sphere
sampled 'mirrored' stays on that plane when the spatula slides it off, a jittered one of the same
count rolls sideways (the session-46 failure: no tool here can move the dough back along z)."""

import numpy as np
import pytest

from diffskill_ros.tasks import load_task
from diffskill_ros.tasks.generators import make_configuration


@pytest.mark.parametrize("sampling", ["mirrored", "jittered"])
def test_a_mirrored_sphere_does_not_roll_sideways(sampling):
    from diffskill_ros.sim.env import DoughEnv
    task = load_task("LiftSpread", {"generator": {"sampling": sampling}})
    env = DoughEnv(task, "tiny")
    env.reset(make_configuration(task, "test", 14, 0, profile="tiny"))
    c0 = env.particles().mean(0)
    up_and_tilt = np.zeros(env.action_dim)
    spatula = task.action_slices()["spatula"]  # x, y, z, rx, ry, rz
    up_and_tilt[spatula.start + 1], up_and_tilt[spatula.start + 5] = 0.6, 0.8  # lift (y), then tip about z
    for _ in range(30):
        env.step(up_and_tilt)
    for _ in range(20):
        env.step(np.zeros(env.action_dim))
    c = env.particles().mean(0)
    assert c[0] - c0[0] < -0.05  # it did slide off along -x
    if sampling == "mirrored":
        assert abs(c[2] - c0[2]) < 1e-4
    else:
        assert abs(c[2] - c0[2]) > 2e-3  # what mirrored sampling fixes (seeded: the same draw every run)
