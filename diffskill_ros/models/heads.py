"""Latent heads: per-tool feasibility f_k(z_t, z_g) in [0, 1] and the reward r(z_t, z_g)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from diffskill_ros.models.mlp import check_positive, mlp, pair_features


@dataclass(frozen=True)
class HeadConfig:
    """MLP over [z_t, z_g, z_g - z_t].

    Args:
        latent_dim: dimz.
        hidden: hidden layer sizes. The reference uses 3 x 1024 (2.1 M parameters per head); the
            default 3 x 256 trains ~15x faster on CPU and keeps a task's checkpoints under 10 MB.
    """

    latent_dim: int = 8
    hidden: tuple[int, ...] = (256, 256, 256)

    def __post_init__(self) -> None:
        check_positive("latent_dim", self.latent_dim)
        check_positive("hidden", self.hidden)


class FeasibilityPredictor(nn.Module):
    """f_k(z_t (B, dimz), z_g (B, dimz)) -> probability (B,) that tool k can reach z_g from z_t."""

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        self.config = config
        self.net = mlp(3 * config.latent_dim, config.hidden, 1)

    def logits(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid scores (B,)."""
        return self.net(pair_features(z_t, z_g)).squeeze(-1)

    def forward(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """Probabilities (B,) in [0, 1]."""
        return torch.sigmoid(self.logits(z_t, z_g))


class RewardPredictor(nn.Module):
    """r(z_t (B, dimz), z_g (B, dimz)) -> standardised -Sinkhorn(s_t, s_g) (B,).

    Use :meth:`diffskill_ros.data.Normalization.reward_from_normalized` (or
    :meth:`SkillModels.reward`) for Sinkhorn units.
    """

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        self.config = config
        self.net = mlp(3 * config.latent_dim, config.hidden, 1)

    def forward(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """Standardised reward (B,)."""
        return self.net(pair_features(z_t, z_g)).squeeze(-1)


class FeasibilityEnsemble(nn.Module):
    """M independently initialised :class:`FeasibilityPredictor` members acting as one head.

    Which tool sequence the planner picks rests on the feasibility heads' calibration, and that is
    a draw over training seeds: two CutRearrange skills stages that differ only in the seed plan
    knife, gripper, gripper on 18 and on 8 of 20 test configurations (docs/RESULTS.md, session 39;
    the second seed's knife head gives its own demos 0.50 where the first gives 0.75). Members'
    probabilities are averaged (not their logits: a mean of calibrated probabilities stays one),
    at M times the planner's feasibility cost. Measured there, 3 members did not fix the second
    seed's choice (gripper x 3 on 10 of 20 instead of 11): its members share the bias, and an
    average removes only the spread between members.

    forward: (z_t (B, dimz), z_g (B, dimz)) -> mean member probability (B,) in [0, 1];
    :meth:`logits` is its logit, computed stably from the members' log-sigmoids.
    """

    def __init__(self, config: HeadConfig, n_members: int) -> None:
        super().__init__()
        check_positive("n_members", n_members)
        self.config = config
        self.members = nn.ModuleList(FeasibilityPredictor(config) for _ in range(n_members))

    def member_logits(self, z_t: torch.Tensor, z_g: torch.Tensor) -> list[torch.Tensor]:
        """Each member's pre-sigmoid scores (B,); training uses these."""
        return [m.logits(z_t, z_g) for m in self.members]

    def logits(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """logit of the mean probability (B,): log p - log(1 - p), with p = mean_m sigmoid(l_m)."""
        ls = torch.stack(self.member_logits(z_t, z_g))  # (M, B)
        return torch.logsumexp(F.logsigmoid(ls), 0) - torch.logsumexp(F.logsigmoid(-ls), 0)

    def forward(self, z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        """Mean member probability (B,) in [0, 1]."""
        return torch.stack([torch.sigmoid(l) for l in self.member_logits(z_t, z_g)]).mean(0)


def make_feasibility(config: HeadConfig, n_members: int = 1) -> nn.Module:
    """One :class:`FeasibilityPredictor` (n_members 1: the reference's; checkpoint names
    ``feasibility.k.net.*``) or a :class:`FeasibilityEnsemble` (``feasibility.k.members.m.net.*``)."""
    return FeasibilityPredictor(config) if n_members == 1 else FeasibilityEnsemble(config, n_members)


def feasibility_members(head: nn.Module) -> list[FeasibilityPredictor]:
    """The members of a head made by :func:`make_feasibility` ([head] for a single one)."""
    return list(head.members) if isinstance(head, FeasibilityEnsemble) else [head]
