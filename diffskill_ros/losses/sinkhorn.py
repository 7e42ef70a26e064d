"""Debiased Sinkhorn divergence between particle sets (geomloss, tensorized backend, no KeOps).

The original's shape term is ``geomloss.SamplesLoss('sinkhorn', p=1, blur=0.001)`` on 500
particles drawn without replacement. Here the subsample is one explicit index draw
(:func:`subsample_indices`) that the caller fixes and reuses for the initial and the current
distance (the original used all particles for EMD_0 and 500 for EMD_t).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from geomloss import SamplesLoss


@lru_cache(maxsize=16)
def _samples_loss(p: int, blur: float, scaling: float, diameter: float | None) -> SamplesLoss:
    return SamplesLoss("sinkhorn", p=p, blur=blur, scaling=scaling, diameter=diameter, debias=True,
                       backend="tensorized")


def sinkhorn_distance(x: torch.Tensor, y: torch.Tensor, p: int = 1, blur: float = 0.001,
                      scaling: float = 0.5, diameter: float | None = None) -> torch.Tensor:
    """Debiased Sinkhorn divergence S(x, y) with uniform weights, differentiable in x and y.

    Args:
        x: (N, 3) or (B, N, 3) particle positions, metres.
        y: (M, 3) or (B, M, 3); a single (M, 3) set is shared by every batch item.
        p: exponent of the ground cost |x - y|^p (original 1).
        blur: geomloss blur, metres (entropic epsilon = blur^p; original 0.001).
        scaling: epsilon-scaling factor (geomloss default 0.5).
        diameter: start of the epsilon-scaling schedule, metres. None (the original's): geomloss
            estimates it from the data, over the whole batch, so a batched call can differ from
            per-item calls by ~1e-3 relative. Pass a fixed value (e.g. the scene diagonal) for a
            schedule independent of the data and of batching.

    Returns:
        Scalar for unbatched inputs, else (B,). For p = 1 the value is in metres (an
        approximation of the earth mover's distance).
    """
    if x.dim() not in (2, 3) or x.shape[-1] != y.shape[-1] or y.dim() not in (2, 3):
        raise ValueError(f"expected (N, D) / (B, N, D) inputs, got {tuple(x.shape)} and {tuple(y.shape)}")
    loss = _samples_loss(int(p), float(blur), float(scaling), None if diameter is None else float(diameter))
    if x.dim() == 2 and y.dim() == 2:
        return loss(x, y)
    if x.dim() == 2:
        x = x.unsqueeze(0).expand(y.shape[0], -1, -1)
    if y.dim() == 2:
        y = y.unsqueeze(0).expand(x.shape[0], -1, -1)
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"batch sizes differ: {x.shape[0]} vs {y.shape[0]}")
    return loss(x.contiguous(), y.contiguous())


def subsample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``min(n, k)`` distinct indices into a set of ``n`` particles, drawn without replacement.

    Args:
        n: set size.
        k: wanted subsample size (the original's 500).
        rng: the random generator.

    Returns:
        (min(n, k),) int64, sorted (a subset, its order irrelevant to the distance).
    """
    if n < 1 or k < 1:
        raise ValueError(f"need n >= 1 and k >= 1, got n={n}, k={k}")
    if k >= n:
        return np.arange(n, dtype=np.int64)
    return np.sort(rng.choice(n, size=k, replace=False)).astype(np.int64)


def loss_kwargs(loss_cfg) -> dict:
    """``sinkhorn_distance`` keyword arguments from a :class:`~diffskill_ros.config.LossConfig`."""
    return {"p": loss_cfg.sinkhorn_p, "blur": loss_cfg.sinkhorn_blur, "scaling": loss_cfg.sinkhorn_scaling}
