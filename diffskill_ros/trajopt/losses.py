"""The skill objective of the trajectory optimiser (reference section 3), batched over steps.

    L = sum_{t=1..T} S(x_t, goal)  +  sum_{t=1..T} contact_t  +  w_v * ||mean_p v_p(T)||^2

- Shape term S: debiased Sinkhorn divergence (p 1, blur 0.001 per the task's LossConfig) on a
  subsample of the particles (the same indices at every step) vs a subsample of the goal, both
  redrawn each iteration. All evaluated steps go through ONE batched ``sinkhorn_distance`` call
  ((B, n, 3) vs (n, 3)); with ``step_stride`` s only every s-th step (and always the last) is
  evaluated and the sum is rescaled by T / B.
- Contact term: ``losses.contact_loss`` of the skill's contact tools (LossConfig.contact_weight,
  squared, or a tool's own ``LossConfig.contact_terms`` weight and power), the minimum SDF over
  *all* particles at every step (cheap: one batched SDF call).
- Velocity term: LossConfig.velocity_weight times the squared norm of the mean particle velocity
  at the last step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from diffskill_ros.config import TaskConfig
from diffskill_ros.losses import TorchPose, contact_loss, contact_weights, loss_kwargs, min_sdf_per_tool, sinkhorn_distance
from diffskill_ros.losses.sinkhorn import subsample_indices


@dataclass
class LossParts:
    """The objective and its terms (scalars; ``total`` carries the graph)."""

    total: torch.Tensor
    shape: float
    contact: float
    velocity: float


def evaluated_steps(T: int, stride: int) -> list[int]:
    """Step indices 1..T whose shape term is evaluated: every ``stride``-th, ending at T."""
    steps = list(range(T, 0, -stride))[::-1]
    return steps


class SkillObjective:
    """Loss of one skill's rollout against a goal point cloud.

    Args:
        task: the task config (tools, LossConfig).
        goal: (M, 3) goal particles, metres.
        contact_tools: names of the tools with an active contact term (``task.skill(s).contact``).
        subsample: particles per cloud in the shape term.
        step_stride: evaluate the shape term every ``step_stride``-th step.
        dtype: torch dtype of the particle tensors.
    """

    def __init__(self, task: TaskConfig, goal: np.ndarray, contact_tools: tuple[str, ...] = (),
                 subsample: int = 500, step_stride: int = 1, dtype: torch.dtype = torch.float32):
        self.task, self.cfg = task, task.loss
        self.goal = torch.as_tensor(np.asarray(goal), dtype=dtype)
        self.subsample, self.step_stride, self.dtype = int(subsample), int(step_stride), dtype
        self.contact_specs = [task.tool(n) for n in contact_tools]
        self._sk = loss_kwargs(self.cfg)
        self._contact_wp = contact_weights(self.cfg, self.contact_specs)   # (K,) weights, (K,) powers

    def draw(self, n_particles: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Fresh subsample indices (particles, goal) for one iteration."""
        idx = subsample_indices(n_particles, self.subsample, rng)
        gidx = subsample_indices(len(self.goal), self.subsample, rng)
        return torch.from_numpy(idx), torch.from_numpy(gidx)

    def __call__(self, xs: list[torch.Tensor], v_last: torch.Tensor, tool_traj: list[dict],
                 idx: torch.Tensor, gidx: torch.Tensor) -> LossParts:
        """Evaluate the objective.

        Args:
            xs: T+1 particle positions (N, 3) (index 0 = start; only 1..T enter the loss).
            v_last: (N, 3) particle velocities at step T.
            tool_traj: T+1 dicts tool name -> (pos (3,), quat (4,), aux (1,)) tensors.
            idx: (n,) particle subsample; gidx: (n',) goal subsample.

        Returns:
            :class:`LossParts`.
        """
        T = len(xs) - 1
        steps = evaluated_steps(T, self.step_stride)
        xb = torch.stack([xs[t][idx] for t in steps])                       # (B, n, 3)
        shape = sinkhorn_distance(xb, self.goal[gidx].to(xb.dtype), **self._sk).sum() * (T / len(steps))
        total = shape
        contact_v = 0.0
        if self.contact_specs and self.cfg.contact_weight > 0:
            x_all = torch.stack(xs[1:])                                      # (T, N, 3)
            poses = {}
            for spec in self.contact_specs:
                pos = torch.stack([tool_traj[t][spec.name][0] for t in range(1, T + 1)]).to(x_all.dtype)
                quat = torch.stack([tool_traj[t][spec.name][1] for t in range(1, T + 1)]).to(x_all.dtype)
                gap = None
                if spec.shape == "gripper":
                    gap = torch.stack([tool_traj[t][spec.name][2][0] for t in range(1, T + 1)]).to(x_all.dtype)
                poses[spec.name] = TorchPose(pos, quat, gap)
            d = min_sdf_per_tool(x_all, self.contact_specs, poses)           # (T, K)
            c = contact_loss(d, torch.ones(len(self.contact_specs)), *self._contact_wp).sum()
            total = total + c
            contact_v = float(c.detach())
        vel = self.cfg.velocity_weight * (v_last.mean(0) ** 2).sum()
        total = total + vel
        return LossParts(total, float(shape.detach()), contact_v, float(vel.detach()))
