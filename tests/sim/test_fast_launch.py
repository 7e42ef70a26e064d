"""FastLaunch (sim/fast_launch.py) against Taichi's normal kernel call: same results, same fallbacks."""

import numpy as np
import pytest
import taichi as ti
import torch
from taichi.lang.exception import TaichiIndexError

from diffskill_ros.sim import fast_launch
from diffskill_ros.sim.backend import init_taichi
from diffskill_ros.sim.env import DoughEnv
from diffskill_ros.sim.fast_launch import FastLaunch
from diffskill_ros.tasks import load_task
from diffskill_ros.tasks.generators import make_configuration


@pytest.fixture
def fast_on():
    old = fast_launch.ENABLED
    fast_launch.ENABLED = True
    yield
    fast_launch.ENABLED = old


def _probe():
    init_taichi()

    @ti.data_oriented
    class Probe:
        def __init__(self):
            self.f = ti.field(ti.f64, shape=(4, 8))

        @ti.kernel
        def put(self, X: ti.template(), s: ti.i32, a: ti.types.ndarray(), w: ti.f64) -> ti.types.vector(2, ti.f64):
            ti.loop_config(serialize=True)
            for p in range(a.shape[0]):
                X[s, p] = a[p, 1] * w + s
            return ti.Vector([X[s, 0], X[s, 1]], ti.f64)

    return Probe()


def test_fast_path_matches_the_normal_call(fast_on):
    probe = _probe()
    launch = FastLaunch(probe.put, probe.f)
    a = np.arange(16, dtype=np.float64).reshape(8, 2)
    first = launch(1, a, 2.0)  # normal path (compiles), then prepares the fast one
    assert launch._fast
    second = launch(2, a, 3.0)  # fast path
    np.testing.assert_array_equal(np.array(first), [2.0 + 1, 6.0 + 1])
    np.testing.assert_array_equal(np.array(second), [3.0 + 2, 9.0 + 2])
    np.testing.assert_array_equal(probe.f.to_numpy()[2], a[:, 1] * 3.0 + 2)
    # An array of another dtype is another compiled specialisation: the normal call handles it.
    third = launch(3, a.astype(np.float32), 1.0)
    np.testing.assert_array_equal(np.array(third), [1.0 + 3, 3.0 + 3])
    np.testing.assert_array_equal(probe.f.to_numpy()[3], a[:, 1] + 3)
    # An array of another rank (same dtype) also goes to the normal call, which compiles it and
    # reports that this kernel cannot index it (the fast path would have read it as rank 2).
    with pytest.raises(TaichiIndexError):
        launch(1, np.ones((8, 2, 1)), 5.0)
    # A non-contiguous array too (Taichi's own call rejects it with its own error).
    with pytest.raises(ValueError, match="contiguous"):
        launch(0, np.ones((8, 4))[:, ::2], 1.0)


def test_disabled_means_the_normal_call():
    old = fast_launch.ENABLED
    try:
        fast_launch.ENABLED = False
        probe = _probe()
        launch = FastLaunch(probe.put, probe.f)
        launch(1, np.ones((8, 2)), 2.0)
        launch(1, np.ones((8, 2)), 2.0)
        assert not launch._prepared and not launch._fast
    finally:
        fast_launch.ENABLED = old


def test_rollout_gradients_are_bitwise_equal_on_both_paths(fast_on):
    """The solver's forward and backward through FastLaunch give exactly Taichi's normal call's numbers."""
    task = load_task("LiftSpread")
    env = DoughEnv(task, "tiny")
    cfg = make_configuration(task, "test", 0, profile="tiny")
    actions = torch.tensor(np.random.default_rng(0).uniform(-0.5, 0.5, (3, env.action_dim)), requires_grad=True)
    out = {}
    for flag in (False, True, True):  # the second True run is all on the fast path
        fast_launch.ENABLED = flag
        env.reset(cfg)
        actions.grad = None
        states, _ = env.rollout(actions)
        (states[-1].x[:, 1].mean() + states[-1].v.square().sum()).backward()
        out[flag] = (states[-1].x.detach().clone(), actions.grad.clone())
    assert env.solver._launch.particle_grad._fast and env.solver._launch.advance._fast
    assert torch.equal(out[True][0], out[False][0])
    assert torch.equal(out[True][1], out[False][1])
    assert out[True][1].abs().sum() > 0
