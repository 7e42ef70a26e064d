"""Small building blocks shared by the networks."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """ReLU MLP: in_dim -> hidden... -> out_dim (no activation on the output)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module, gain: float = 2.0**0.5) -> None:
    """Orthogonal weights and zero biases for every Linear / Conv layer (as the reference actors)."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.orthogonal_(m.weight, gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def check_positive(name: str, values: Sequence[int] | int) -> None:
    """Raise ValueError unless every value is a positive int."""
    vals = (values,) if isinstance(values, int) else tuple(values)
    if not vals or any((not isinstance(v, int)) or v <= 0 for v in vals):
        raise ValueError(f"{name} must be positive integers, got {values!r}")


def pair_features(z_t: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
    """Input of the latent heads: [z_t, z_g, z_g - z_t], (B, 3 * dimz).

    The reference's ``t_relative`` split of the last 3 latent dims as a "translation" only makes
    sense for point-cloud latents; for RGB-D latents we use the full latents plus their difference.
    """
    return torch.cat([z_t, z_g, z_g - z_t], dim=-1)
