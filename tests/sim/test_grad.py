"""Autodiff gradients of differentiable rollouts vs central finite differences (float64, tiny scene).

Configurations are smooth on purpose (elastic dough in the air, no floor contact, tool contact
without friction switching): with plasticity or Coulomb switching, finite differences are
meaningless (reference: perf_anchors.md).
"""

import numpy as np
import pytest
import torch

from diffskill_ros.sim.backend import current_backend, init_taichi
from diffskill_ros.sim.differentiable import ParticleState
from diffskill_ros.sim.env import DoughEnv
from diffskill_ros.tasks import load_task

pytestmark = pytest.mark.skipif(init_taichi().precision != "f64", reason="gradient checks need float64")


def ball(center, radius, n, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, size=(8 * n, 3))
    return u[np.linalg.norm(u, axis=1) <= 1][:n] * radius + np.asarray(center)


@pytest.fixture(scope="module")
def env():
    return DoughEnv(load_task("LiftSpread", {"physics": {"material": {"yield_stress": 1e9}}}), "tiny")


def check(ad, fd):
    """Normwise relative error of the sampled gradient entries must be < 1e-3."""
    ad, fd = np.asarray(ad), np.asarray(fd)
    err = np.linalg.norm(ad - fd) / np.linalg.norm(fd)
    assert err < 1e-3, f"relative error {err:.2e}: autodiff {ad} vs finite differences {fd}"


def test_gradient_wrt_initial_velocity_through_elasticity(env):
    assert current_backend().precision == "f64"
    env.reset_particles(ball((0.65, 0.12, 0.5), 0.04, 300))
    rng = np.random.default_rng(0)
    st0 = env.particle_state()
    v0 = torch.tensor(rng.normal(size=(env.n_particles, 3)) * 0.3)
    w = torch.tensor(rng.normal(size=(env.n_particles, 3)))
    actions = torch.zeros(3, env.action_dim, dtype=torch.float64)

    def loss(v):
        states, _ = env.rollout(actions, state=ParticleState(st0.x, v, st0.C, st0.F))
        return (states[-1].x * w).sum() + 0.1 * states[-1].F.sum()  # F exercises SVD + stress adjoints

    vr = v0.clone().requires_grad_()
    loss(vr).backward()
    eps, ad, fds = 1e-6, [], []
    for i, j in [(0, 0), (5, 1), (17, 2), (100, 1), (200, 0)]:
        vp, vm = v0.clone(), v0.clone()
        vp[i, j] += eps
        vm[i, j] -= eps
        fds.append((loss(vp) - loss(vm)).item() / (2 * eps))
        ad.append(vr.grad[i, j].item())
    check(ad, fds)


def test_gradient_wrt_actions_through_tool_contact(env):
    env.reset_particles(ball((0.5, 0.15, 0.5), 0.04, 300), tool_overrides={"spatula": np.array([0.64, 0.15, 0.5])})
    w = torch.tensor(np.random.default_rng(1).normal(size=(env.n_particles, 3)))
    sl = env.task.action_slices()["spatula"]
    actions = torch.zeros(4, env.action_dim, dtype=torch.float64)
    actions[:, sl.start] = -0.8      # push the dough sideways
    actions[:, sl.start + 5] = 0.3   # while rotating about z

    def loss(a):
        states, _ = env.rollout(a)
        return (states[-1].x * w).sum() + 100 * states[-1].x[:, 0].mean()

    ar = actions.clone().requires_grad_()
    loss(ar).backward()
    assert ar.grad[:, sl].abs().max() > 1e-3  # the tool really touches the dough
    eps, ad, fds = 1e-5, [], []
    for t, j in [(0, sl.start), (1, sl.start), (2, sl.start + 1), (0, sl.start + 5), (1, sl.start + 5)]:
        ap, am = actions.clone(), actions.clone()
        ap[t, j] += eps
        am[t, j] -= eps
        fds.append((loss(ap) - loss(am)).item() / (2 * eps))
        ad.append(ar.grad[t, j].item())
    check(ad, fds)


def test_gradient_wrt_initial_tool_pose(env):
    env.reset_particles(ball((0.5, 0.15, 0.5), 0.04, 300), tool_overrides={"spatula": np.array([0.64, 0.15, 0.5])})
    sl = env.task.action_slices()["spatula"]
    actions = torch.zeros(3, env.action_dim, dtype=torch.float64)
    actions[:, sl.start] = -0.8

    def loss(pos):
        tools = dict(env.rig.initial_states({"spatula": np.array([0.64, 0.15, 0.5])}))
        _, q, aux = tools["spatula"]
        tools["spatula"] = (pos, q, aux)
        states, _ = env.rollout(actions, tools=tools)
        return states[-1].x[:, 0].mean() * 100

    p0 = torch.tensor([0.64, 0.15, 0.5], dtype=torch.float64)
    pr = p0.clone().requires_grad_()
    loss(pr).backward()
    eps, fds = 1e-6, []  # contact active sets change within +-1e-5 here: stay inside one smooth piece
    for j in range(3):
        pp, pm = p0.clone(), p0.clone()
        pp[j] += eps
        pm[j] -= eps
        fds.append((loss(pp) - loss(pm)).item() / (2 * eps))
    check(pr.grad.numpy(), fds)
