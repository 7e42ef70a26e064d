"""Adam over batches of latent subgoals: knows only a batch loss closure and a projection.

The reference's ``AdamPlanner.optimize`` (PASTA, core/diffskill/plan/optimizer.py) in a
vectorised form: B independent seeds are one (B, H, D) tensor, the loss closure returns one
loss per seed, and Adam minimises their sum. Because Adam is elementwise and the seeds do not
interact, this is exactly B separate optimisations run in parallel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch

LossFn = Callable[[torch.Tensor], torch.Tensor]
ProjectFn = Callable[[torch.Tensor], torch.Tensor]
ValueAndGradFn = Callable[[torch.Tensor], "tuple[torch.Tensor, torch.Tensor]"]


def project_ball(z: torch.Tensor, max_sq_norm: float) -> torch.Tensor:
    """Radially project each latent onto the ball ||z||^2 <= M.

    Args:
        z: (..., D) latents.
        max_sq_norm: M > 0.

    Returns:
        (..., D): z where ||z||^2 <= M, else z * sqrt(M) / ||z|| (a new tensor).
    """
    norm = z.norm(dim=-1, keepdim=True)
    scale = (max_sq_norm ** 0.5 / norm.clamp_min(1e-12)).clamp(max=1.0)
    return z * scale


@dataclass
class AdamResult:
    """Outcome of :func:`adam_optimize`.

    Args:
        z: (B, H, D) final (projected) latents.
        loss: (B,) final per-seed loss.
        loss_history: (iterations + 1,) mean loss over the seeds before each step and at the end.
        wall_s: seconds spent.
    """

    z: torch.Tensor
    loss: torch.Tensor
    loss_history: torch.Tensor
    wall_s: float


def adam_optimize(loss_fn: LossFn, z_init: torch.Tensor, project: ProjectFn, lr: float = 0.5,
                  iterations: int = 500, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                  value_and_grad: ValueAndGradFn | None = None) -> AdamResult:
    """Minimise sum_b loss_fn(z)[b] over z with Adam, projecting after every step.

    Args:
        loss_fn: z (B, H, D) -> per-seed loss (B,), differentiable in z.
        value_and_grad: optional z -> (loss_fn(z) (B,), d sum(loss) / dz (B, H, D)) computed
            without autograd (e.g. :class:`~diffskill_ros.planning.fused.FusedHeadsLoss`); used for
            the steps when given.
        z_init: (B, H, D) initial latents (projected before the first step).
        project: z -> z projected onto the feasible set (e.g. :func:`project_ball`).
        lr: Adam step size.
        iterations: Adam steps.
        betas, eps: Adam constants (torch defaults).

    Returns:
        :class:`AdamResult` with the final latents and losses.
    """
    t0 = time.perf_counter()
    with torch.no_grad():
        z = project(z_init.detach().float()).contiguous()
    z.requires_grad_(True)
    m = torch.zeros_like(z)
    v = torch.zeros_like(z)
    b1, b2 = betas
    history = torch.empty(iterations + 1)
    for it in range(1, iterations + 1):
        if value_and_grad is not None:
            loss, g = value_and_grad(z.detach())
        else:
            loss = loss_fn(z)
            (g,) = torch.autograd.grad(loss.sum(), z)
        history[it - 1] = loss.detach().mean()
        with torch.no_grad():  # Adam, as torch.optim.Adam (no weight decay, no amsgrad)
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            step = lr / (1 - b1**it)
            denom = (v / (1 - b2**it)).sqrt_().add_(eps)
            z.addcdiv_(m, denom, value=-step)
            z.copy_(project(z))
    with torch.no_grad():
        final = loss_fn(z).detach().float()
    history[iterations] = final.mean()
    return AdamResult(z.detach(), final, history, time.perf_counter() - t0)
