"""Planner-mined feasibility negatives: latent pairs where a feasibility head is wrongly confident.

The planner maximises the feasibility heads over latents with Adam (``planning.planner``) and
finds, far from any demo, latents that decode to blends of scenes but score ~0.95 (GatherTransport,
session 18: the spatula "reaching" a blurred mixture of the scatter and the goal). Uniform N(0, I)
negatives rarely land there. Running the same optimiser against the head during training and
labelling what it finds 0 teaches the head where the planner will look; the demos' positives,
weighted as much as all negatives together, hold the real transitions up.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from diffskill_ros.models.latent_prior import LatentPrior
from diffskill_ros.planning.planner import adam_optimize, project_ball


def mine_feasible_pairs(head: nn.Module, z_start: torch.Tensor, n: int, steps: int, lr: float,
                        max_sq_norm: float, gen: torch.Generator, prior: LatentPrior | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent pairs (z_t, z_g) that maximise ``head`` after ``steps`` Adam steps from N(0, I).

    Half the pairs keep z_t at real start latents and move only z_g (the plan's first skill,
    which starts at the observation); the other half move both (its later skills, which start at
    an optimised subgoal). Both are projected onto the planner's ball ||z||^2 <= M after every step.
    With a ``prior`` the search runs where a ``latent_prior='data'`` planner's does: on
    u = (z - m) / s, seeds u ~ N(0, I) and the ball on u.

    Args:
        head: feasibility head with ``logits(z_t (B, D), z_g (B, D)) -> (B,)``; not modified.
        z_start: (S, D) real start latents; the first n // 2 pairs cycle through them.
        n: pairs to mine.
        steps: Adam steps (the planner takes 500; a few tens reach its high-score regions).
        lr: Adam step size (the planner's 0.5).
        max_sq_norm: the planner's M.
        gen: generator of the initial latents.
        prior: the run's latent prior (m, s of (D,) each), or None for z itself (the reference).

    Returns:
        (z_t (n, D), z_g (n, D)), detached.
    """
    d = z_start.shape[1]
    if n <= 0:
        return torch.zeros(0, d), torch.zeros(0, d)
    n_fixed = n // 2
    project = lambda z: project_ball(z, max_sq_norm)  # noqa: E731
    to_z = (lambda u: u) if prior is None else prior.to_latent

    def neg_log_f(zt: torch.Tensor, zg: torch.Tensor) -> torch.Tensor:
        return -F.logsigmoid(head.logits(zt, zg))  # log f: gradients also where f ~ 0

    was_training = head.training
    head.eval()
    try:
        with torch.enable_grad():
            zt_fixed = z_start[torch.arange(n_fixed) % z_start.shape[0]].detach()
            r1 = adam_optimize(lambda u: neg_log_f(zt_fixed, to_z(u[:, 0])), torch.randn((n_fixed, 1, d), generator=gen),
                               project, lr=lr, iterations=steps)
            r2 = adam_optimize(lambda u: neg_log_f(to_z(u[:, 0]), to_z(u[:, 1])),
                               torch.randn((n - n_fixed, 2, d), generator=gen), project, lr=lr, iterations=steps)
    finally:
        head.train(was_training)
    z1, z2 = to_z(r1.z).detach(), to_z(r2.z).detach()
    return torch.cat([zt_fixed, z2[:, 0]]), torch.cat([z1[:, 0], z2[:, 1]])
