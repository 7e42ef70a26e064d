"""All learned parts of one task in one module: VAE, per-tool policies and heads, BC baseline.

Tool numbering: tool k is ``config.action_tools[k]`` (the task's actuated tools in action-vector
order, as in the trajectory files); policies[k], feasibility[k] and action slice k all refer to it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from diffskill_ros.data.normalize import Normalization
from diffskill_ros.models.heads import HeadConfig, RewardPredictor, make_feasibility
from diffskill_ros.models.mlp import check_positive
from diffskill_ros.models.policy import GoalConditionedPolicy, PolicyConfig, make_policy
from diffskill_ros.models.vae import RGBDVAE, VAEConfig

#: Parameter-name prefixes of the checkpoint parts.
PARTS: dict[str, tuple[str, ...]] = {"vae": ("vae.",), "skills": ("policies.", "feasibility.", "reward."),
                                     "bc": ("bc.",)}


@dataclass(frozen=True)
class SkillModelsConfig:
    """Architecture of a task's models.

    Args:
        task: task name.
        action_tools: actuated tools in action-vector order (index = tool id).
        action_slices: (start, stop) of each tool's dims in the full action vector, same order.
        vae: VAE config.
        head: feasibility / reward MLP config.
        policy: template for the per-tool policies and BC (its action_dim is replaced per tool).
        policy_ensemble: members per skill policy (1: one policy, the reference's; M > 1: a
            :class:`~diffskill_ros.models.policy.PolicyEnsemble` of M, actions averaged). The BC
            baseline stays a single policy.
        feasibility_ensemble: members per feasibility head (1: the reference's; M > 1: a
            :class:`~diffskill_ros.models.heads.FeasibilityEnsemble` of M, probabilities averaged).
            The reward head stays single.
    """

    task: str
    action_tools: tuple[str, ...]
    action_slices: tuple[tuple[int, int], ...]
    vae: VAEConfig = field(default_factory=VAEConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    policy: PolicyConfig = field(default_factory=lambda: PolicyConfig(action_dim=1))
    policy_ensemble: int = 1
    feasibility_ensemble: int = 1

    def __post_init__(self) -> None:
        check_positive("policy_ensemble", self.policy_ensemble)
        check_positive("feasibility_ensemble", self.feasibility_ensemble)
        if not self.action_tools or len(self.action_tools) != len(self.action_slices):
            raise ValueError(f"need one action slice per tool, got {self.action_tools} / {self.action_slices}")
        for name, (a, b) in zip(self.action_tools, self.action_slices):
            if not 0 <= a < b:
                raise ValueError(f"tool {name}: bad action slice ({a}, {b})")
        if self.head.latent_dim != self.vae.latent_dim:
            raise ValueError(f"head latent_dim {self.head.latent_dim} != vae latent_dim {self.vae.latent_dim}")
        if self.policy.image_size != self.vae.image_size:
            raise ValueError("policy and VAE image sizes differ")

    @property
    def action_dim(self) -> int:
        """Full action length A."""
        return max(b for _, b in self.action_slices)

    @property
    def n_tools(self) -> int:
        """Number of actuated tools."""
        return len(self.action_tools)


class SkillModels(nn.Module):
    """VAE + policies[k] + feasibility[k] + reward + bc, with the normalisation they were trained with."""

    def __init__(self, config: SkillModelsConfig, normalization: Normalization | None = None) -> None:
        super().__init__()
        self.config = c = config
        self.normalization = normalization or Normalization()
        self.vae = RGBDVAE(c.vae)
        self.policies = nn.ModuleList(make_policy(dataclasses.replace(c.policy, action_dim=b - a), c.policy_ensemble)
                                      for a, b in c.action_slices)
        self.feasibility = nn.ModuleList(make_feasibility(c.head, c.feasibility_ensemble) for _ in c.action_tools)
        self.reward = RewardPredictor(c.head)
        self.bc = GoalConditionedPolicy(dataclasses.replace(c.policy, action_dim=c.action_dim))
        # the training images' latent distribution (models.latent_prior), set by load_skill_models
        # from latent_prior.json; when absent or stale, latent_prior_error says why
        self.latent_prior = None
        self.latent_prior_error: str | None = "no latent prior fitted for these models"

    def part_state(self, part: str) -> dict[str, torch.Tensor]:
        """state_dict entries of one checkpoint part ('vae', 'skills', 'bc')."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(PARTS[part])}

    def tool_id(self, name: str) -> int:
        """Index of tool ``name``."""
        if name not in self.config.action_tools:
            raise KeyError(f"unknown tool {name!r}; tools: {self.config.action_tools}")
        return self.config.action_tools.index(name)

    # ------------------------------------------------------------------ inference helpers
    def observation(self, rgb: np.ndarray, depth: np.ndarray) -> torch.Tensor:
        """uint8 rgb (..., H, W, 3) + metric depth (..., H, W, NaN ok) -> normalised (..., 4, H, W)."""
        return self.normalization.rgbd_to_tensor(rgb, depth).to(next(self.parameters()).device)

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, 4, H, W) -> latent mean (B, dimz)."""
        return self.vae.encode(obs)[0]

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, dimz) -> decoded observation (B, 4, H, W)."""
        return self.vae.decode(z)

    def feasibility_prob(self, tool: int, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """f_tool(z_t, z_g) (B,) in [0, 1]; differentiable (the planner optimises through it)."""
        return self.feasibility[tool](z_t, z_g)

    def reward_value(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """Predicted -Sinkhorn(s_t, s_g) (B,), in Sinkhorn units; differentiable."""
        return self.normalization.reward_from_normalized(self.reward(z_t, z_g))

    @torch.no_grad()
    def act(self, tool: int, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Skill policy step.

        Args:
            tool: tool id.
            obs: current observation (B, 4, H, W).
            goal: goal observation (B, 4, H, W), e.g. a decoded subgoal.

        Returns:
            (full action vector (B, A) with zeros outside the tool's dims, done probability (B,)).
        """
        a, done = self.policies[tool](obs, goal)
        lo, hi = self.config.action_slices[tool]
        full = torch.zeros(obs.shape[0], self.config.action_dim, device=obs.device)
        full[:, lo:hi] = a
        return full, torch.sigmoid(done)

    @torch.no_grad()
    def act_bc(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """BC baseline step: (full action (B, A), done probability (B,))."""
        a, done = self.bc(obs, goal)
        return a, torch.sigmoid(done)
