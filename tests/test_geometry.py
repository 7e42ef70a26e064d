"""One collider layout (sim/geometry.py) behind the simulator, the contact loss and the generators."""

import numpy as np
import pytest
import torch

from diffskill_ros.losses.contact import TorchPose, tool_colliders
from diffskill_ros.sim.geometry import BOX, KIND_IDS, collider_parts
from diffskill_ros.sim.kinematics import colliders_of
from diffskill_ros.tasks import load_task
from diffskill_ros.tasks.generators import tool_colliders_numpy


@pytest.mark.parametrize("task_name", ["GatherTransport", "CutRearrange", "LiftSpread"])
def test_numpy_torch_and_sim_layouts_agree(task_name):
    task = load_task(task_name)
    sim = colliders_of(task)
    assert [c.tool for c in sim] == [t.name for t in task.tools for _ in collider_parts(t)]
    for tool in task.tools:
        quat = np.array([np.cos(0.3), 0.0, np.sin(0.3), 0.0])  # turned about y: finger axis leaves z
        pos, gap = np.array([0.4, 0.1, 0.5]), 0.07
        np_parts = tool_colliders_numpy(tool, pos, quat, gap)
        pose = TorchPose(torch.tensor(pos), torch.tensor(quat), torch.tensor(gap) if tool.shape == "gripper" else None)
        torch_parts = tool_colliders(tool, pose)
        assert len(np_parts) == len(torch_parts) == len(collider_parts(tool))
        for (k1, s1, p1, _), (k2, s2, p2, _) in zip(np_parts, torch_parts):
            assert k1 == k2 and s1 == s2
            np.testing.assert_allclose(p1, p2.numpy(), atol=1e-12)
        if tool.shape == "gripper":
            a, b = (p for _, _, p, _ in np_parts)
            assert np.isclose(np.linalg.norm(a - b), gap) and np.allclose((a + b) / 2, pos)
            assert [c.finger for c in sim if c.tool == tool.name] == [-1, 1]
            assert all(c.kind == BOX for c in sim if c.tool == tool.name)
        else:
            assert np_parts[0][0] == KIND_IDS[tool.shape]


def test_unknown_shape_is_a_clear_error():
    from dataclasses import replace
    tool = load_task("Lift").tools[0]
    with pytest.raises(ValueError, match="unknown shape 'torus'"):
        replace(tool, shape="torus")  # the config refuses it ...
    object.__setattr__(tool := replace(tool), "shape", "torus")
    with pytest.raises(ValueError, match="unknown shape 'torus'"):
        collider_parts(tool)  # ... and so does the layout, for a spec built around the config
