"""Goal-conditioned image policies: one per tool (DiffSkill) and a joint BC baseline."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from diffskill_ros.models.mlp import check_positive, mlp, orthogonal_init


@dataclass(frozen=True)
class PolicyConfig:
    """A goal-conditioned policy (reference ``CNNActor``).

    Args:
        action_dim: output dims (the tool's own dims for a skill policy; the full A for BC).
        image_size: H = W, pixels.
        in_channels: 8 = current RGB-D + goal RGB-D.
        conv_channels: channels of the 3 x 3 convs (reference 4 x 32).
        conv_strides: their strides (reference 2, 1, 1, 1 -> 25 x 25 x 32 = 20000 features at 64 px;
            the default 2, 2, 2, 1 gives 5 x 5 x 32 = 800, ~6x cheaper on CPU).
        feature_dim: linear layer after the convs, followed by LayerNorm and tanh (reference 64).
        action_hidden: hidden sizes of the action head (reference 256-256-256); output tanh.
        done_hidden: hidden sizes of the done head (reference 256-256); output is a logit.
        image_noise: half-width of the uniform noise added to both images in training (0.005).
    """

    action_dim: int
    image_size: int = 64
    in_channels: int = 8
    conv_channels: tuple[int, ...] = (32, 32, 32, 32)
    conv_strides: tuple[int, ...] = (2, 2, 2, 1)
    feature_dim: int = 64
    action_hidden: tuple[int, ...] = (256, 256, 256)
    done_hidden: tuple[int, ...] = (256, 256)
    image_noise: float = 0.005

    def __post_init__(self) -> None:
        check_positive("action_dim", self.action_dim)
        check_positive("conv_channels", self.conv_channels)
        check_positive("conv_strides", self.conv_strides)
        check_positive("feature_dim", self.feature_dim)
        if len(self.conv_channels) != len(self.conv_strides):
            raise ValueError(f"conv_channels {self.conv_channels} and conv_strides {self.conv_strides} differ in length")
        if self.image_noise < 0:
            raise ValueError(f"image_noise must be >= 0, got {self.image_noise}")


class GoalConditionedPolicy(nn.Module):
    """(obs (B, 4, H, W), goal (B, 4, H, W)) -> (action (B, action_dim) in [-1, 1], done logit (B,))."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = c = config
        convs: list[nn.Module] = []
        ch, size = c.in_channels, c.image_size
        for out, s in zip(c.conv_channels, c.conv_strides):
            convs += [nn.Conv2d(ch, out, 3, s), nn.ReLU()]
            ch, size = out, (size - 3) // s + 1
        if size < 1:
            raise ValueError(f"conv stack {c.conv_strides} shrinks {c.image_size} px to nothing")
        self.encoder = nn.Sequential(*convs, nn.Flatten(), nn.Linear(ch * size * size, c.feature_dim),
                                     nn.LayerNorm(c.feature_dim), nn.Tanh())
        self.action_head = mlp(c.feature_dim, c.action_hidden, c.action_dim)
        self.done_head = mlp(c.feature_dim, c.done_hidden, 1)
        orthogonal_init(self)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """See the class docstring; in training mode adds U(-noise, noise) to both images."""
        if self.training and self.config.image_noise > 0:
            n = self.config.image_noise
            obs = obs + (torch.rand_like(obs) * 2 - 1) * n
            goal = goal + (torch.rand_like(goal) * 2 - 1) * n
        h = self.encoder(torch.cat([obs, goal], dim=1))
        return torch.tanh(self.action_head(h)), self.done_head(h).squeeze(-1)


class PolicyEnsemble(nn.Module):
    """M independently initialised :class:`GoalConditionedPolicy` members acting as one.

    A behaviour-cloned policy trained on a few dozen demos is a draw: the same data with another
    seed moves its closed-loop result as much as any data change did (docs/RESULTS.md, sessions
    17 and 25). Averaging members trained side by side on the same batches (each on its own loss)
    steadies a skill whose demos the policy can fit (LiftSpread's spatula: NI >= 0.5 after it on
    38 of 39 episodes of two 3-member runs, 33 of 40 of two single ones; session 26), at M times
    the inference cost. It does not cure a failure every member shares (that session's pin).

    forward: (obs (B, 4, H, W), goal (B, 4, H, W)) -> (mean action (B, action_dim) in [-1, 1],
    mean done logit (B,)), the same contract as one member.
    """

    def __init__(self, config: PolicyConfig, n_members: int) -> None:
        super().__init__()
        check_positive("n_members", n_members)
        self.config = config
        self.members = nn.ModuleList(GoalConditionedPolicy(config) for _ in range(n_members))

    def member_outputs(self, obs: torch.Tensor, goal: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each member's (action (B, action_dim), done logit (B,)); training uses these."""
        return [m(obs, goal) for m in self.members]

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """See the class docstring."""
        outs = self.member_outputs(obs, goal)
        return (torch.stack([a for a, _ in outs]).mean(0), torch.stack([d for _, d in outs]).mean(0))


def make_policy(config: PolicyConfig, n_members: int = 1) -> nn.Module:
    """One :class:`GoalConditionedPolicy` (n_members 1: the reference's; checkpoint names
    ``policies.k.*``) or a :class:`PolicyEnsemble` (``policies.k.members.m.*``)."""
    return GoalConditionedPolicy(config) if n_members == 1 else PolicyEnsemble(config, n_members)


def policy_members(policy: nn.Module) -> list[GoalConditionedPolicy]:
    """The members of a policy made by :func:`make_policy` ([policy] for a single one)."""
    return list(policy.members) if isinstance(policy, PolicyEnsemble) else [policy]
