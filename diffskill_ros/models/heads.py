"""Latent heads: per-tool feasibility f_k(z_t, z_g) in [0, 1] and the reward r(z_t, z_g)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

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
