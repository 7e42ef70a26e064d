"""Sinkhorn distance, contact term (torch SDFs vs the numpy twins), normalized improvement (small sizes)."""

import numpy as np
import pytest
import torch

from diffskill_ros.config import LossConfig
from diffskill_ros.losses import (ShapeMetric, TorchPose, collider_sdf, contact_loss, contact_mask, min_sdf_per_tool,
                                  normalized_improvement, sinkhorn_distance, start_pose, subsample_indices, success)
from diffskill_ros.sim.sdf import BOX, CAPSULE, KNIFE, sdf_numpy
from diffskill_ros.tasks import load_task


def _cloud(n=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 0.08 + 0.3


def test_sinkhorn_identity_and_translation():
    x = _cloud()
    assert abs(sinkhorn_distance(x, x).item()) < 1e-4
    ds = [sinkhorn_distance(x, x + torch.tensor([t, 0.0, 0.0])).item() for t in (0.01, 0.03, 0.06)]
    assert 0 < ds[0] < ds[1] < ds[2]
    assert ds[2] == pytest.approx(0.06, rel=0.25)  # ~ W1 of a translation


def test_sinkhorn_gradient_and_batch():
    x = _cloud(64).requires_grad_(True)
    y = _cloud(80, seed=1) + torch.tensor([0.05, 0.0, 0.0])
    sinkhorn_distance(x, y).backward()
    assert torch.isfinite(x.grad).all() and x.grad[:, 0].sum() < 0  # moving +x reduces the distance
    xb = torch.stack([_cloud(64, 2), _cloud(64, 3)])
    yb = torch.stack([_cloud(50, 4), _cloud(50, 5) + 0.02])
    batched = sinkhorn_distance(xb, yb, diameter=1.0)
    assert batched.shape == (2,)
    single = torch.stack([sinkhorn_distance(xb[i], yb[i], diameter=1.0) for i in range(2)])
    assert torch.allclose(batched, single, rtol=1e-5, atol=1e-7)
    shared = sinkhorn_distance(xb, yb[0], diameter=1.0)
    assert torch.allclose(shared[0], single[0], rtol=1e-5, atol=1e-7)
    auto = torch.stack([sinkhorn_distance(xb[i], yb[i]) for i in range(2)])  # data-estimated schedule
    assert torch.allclose(sinkhorn_distance(xb, yb), auto, rtol=5e-3)


def test_subsample_indices():
    rng = np.random.default_rng(0)
    idx = subsample_indices(1000, 500, rng)
    assert len(idx) == 500 and len(set(idx.tolist())) == 500 and idx.max() < 1000
    assert np.array_equal(subsample_indices(30, 500, rng), np.arange(30))
    assert np.array_equal(subsample_indices(1000, 50, np.random.default_rng(3)),
                          subsample_indices(1000, 50, np.random.default_rng(3)))


@pytest.mark.parametrize("kind,size", [(BOX, (0.1, 0.02, 0.1, 0.0)), (CAPSULE, (0.15, 0.03, 0.0, 0.0)),
                                       (KNIFE, (0.025, 0.1125, 0.06, 0.5236))])
def test_torch_sdf_matches_numpy(kind, size):
    rng = np.random.default_rng(0)
    x = rng.uniform(0.2, 0.8, (200, 3))
    pos = np.array([0.5, 0.45, 0.52])
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    ref = sdf_numpy(kind, size, pos, q, x)
    got = collider_sdf(kind, size, torch.tensor(pos), torch.tensor(q), torch.tensor(x)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_contact_loss_touching_away_and_gradient():
    task = load_task("LiftSpread")
    spatula = task.tool("spatula")
    top = spatula.init_pos[1] + spatula.size[1]
    touching = torch.tensor([[0.65, top, 0.5], [0.65, top + 0.05, 0.5]])
    pose = start_pose(spatula)
    d = min_sdf_per_tool(touching, [spatula], {"spatula": pose})
    assert contact_loss(d, [1.0], 1e-3).item() == pytest.approx(0.0, abs=1e-12)
    away = touching + torch.tensor([0.0, 0.03, 0.0])
    pos = pose.pos.clone().requires_grad_(True)
    d = min_sdf_per_tool(away, [spatula], {"spatula": TorchPose(pos, pose.quat)})
    loss = contact_loss(d, [1.0], 1e-3)
    assert loss.item() == pytest.approx(1e-3 * 0.03**2, rel=1e-3)
    loss.backward()
    assert pos.grad[1] < 0 and abs(pos.grad[0]) < 1e-9  # moving the spatula up (towards the dough) lowers it
    assert contact_loss(d.detach(), [0.0], 1e-3).item() == 0.0


def test_per_tool_contact_terms():
    """A tool in LossConfig.contact_terms gets its own weight and power; the others keep the default."""
    from diffskill_ros.config import ContactTerm
    from diffskill_ros.losses import contact_weights
    import dataclasses
    loss = LossConfig(contact_weight=1e-3, contact_terms=(ContactTerm("knife", 1.0, 1.0),))
    assert loss.contact_term("knife") == (1.0, 1.0) and loss.contact_term("gripper") == (1e-3, 2.0)
    task = load_task("CutRearrange")
    w, p = contact_weights(loss, task.actuated_tools)   # knife, gripper
    d = torch.tensor([0.05, 0.03], requires_grad=True)
    c = contact_loss(d, torch.ones(2), w, p)
    assert c.item() == pytest.approx(1.0 * 0.05 + 1e-3 * 0.03**2, rel=1e-6)
    c.backward()
    assert d.grad.tolist() == pytest.approx([1.0, 2e-3 * 0.03], rel=1e-6)   # unsquared: constant pull
    inside = contact_loss(torch.tensor([-0.01, -0.02]), torch.ones(2), w, p)
    assert inside.item() == 0.0
    with pytest.raises(ValueError, match="unknown tool"):
        dataclasses.replace(task, loss=dataclasses.replace(task.loss, contact_terms=(ContactTerm("pin", 1.0, 1.0),)))
    with pytest.raises(ValueError, match="power"):
        ContactTerm("knife", 1.0, 0.0)


def test_gripper_contact_needs_both_fingers():
    task = load_task("CutRearrange")
    grip = task.tool("gripper")
    pose = start_pose(grip)
    zf = grip.init_pos[2] + grip.gap[0] / 2 - grip.size[2]  # inner face of the +z finger
    one = torch.tensor([[0.5, 0.1, zf - 1e-4]])
    d = min_sdf_per_tool(one, [grip], {"gripper": pose})
    assert d.item() == pytest.approx(grip.gap[0] - 2 * grip.size[2], abs=1e-3)
    both = torch.tensor([[0.5, 0.1, zf - 1e-4], [0.5, 0.1, 1.0 - zf + 1e-4]])
    assert min_sdf_per_tool(both, [grip], {"gripper": pose}).item() < 1e-3
    mask = contact_mask(task, "knife")
    assert mask.tolist() == [1.0, 0.0]


def test_normalized_improvement_and_success():
    assert normalized_improvement(2.0, 0.5) == pytest.approx(0.75)
    assert normalized_improvement(1.0, 1.0) == 0.0
    assert normalized_improvement(1.0, 1.5) == pytest.approx(-0.5)
    np.testing.assert_allclose(normalized_improvement(np.array([1.0, 4.0]), np.array([0.1, 1.0])), [0.9, 0.75])
    with pytest.raises(ValueError):
        normalized_improvement(0.0, 0.1)
    task = load_task("LiftSpread")
    assert success(task, 0.9) and not success(task, 0.87)


def test_shape_metric_consistent():
    rng = np.random.default_rng(0)
    goal = rng.uniform(0.3, 0.35, (120, 3)).astype(np.float32)
    init = goal + np.float32(0.06)
    m = ShapeMetric(LossConfig(subsample=50))
    d0 = m.reset(init, goal, rng=1)
    assert d0 > 0 and m.distance(init) == pytest.approx(d0)
    assert m.normalized_improvement(init) == pytest.approx(0.0, abs=1e-6)
    assert m.normalized_improvement(goal) > 0.9
    half = goal + np.float32(0.03)
    assert 0.2 < m.normalized_improvement(half) < 0.8
