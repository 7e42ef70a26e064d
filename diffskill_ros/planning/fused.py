"""The planner's loss and its gradient in z without autograd, in cache-sized chunks of seeds.

Planning spends nearly all its time in the latent heads: per Adam step and seed, H feasibility
MLPs and one reward MLP forward, then their input gradients. With autograd over the whole
batch (K^H x 1000 rows) every (rows, 256) activation is a 4 MB tensor that each ReLU, its
backward and addmm's bias copy stream through memory; on a 2-core AMD EPYC (AVX2, float32)
those passes were ~28% of the time, the GEMMs (already at ~60 GFLOP/s, this core's sgemm
rate) the rest (torch.profiler). Here each chunk of <= ``chunk`` seeds runs its heads forward,
its loss and its backward while the chunk's activations are still in cache; the backward does
only the input-gradient GEMMs (the heads are frozen). The GEMMs themselves are a floor: ~13.7 s
per tool sequence (1000 seeds x 500 steps, H = 2, 3 x 256 heads) on one such core.

Rows must be sorted by sequence with ``n_seeds`` rows each (what
:func:`~diffskill_ros.planning.search.search_plans` builds), so that every chunk uses one
tool per step. The per-row loss is still :func:`~diffskill_ros.planning.search.score_terms`
(autograd on the chunk's (c, H + 1) head outputs only), so both paths optimise the same
function; ``tests/test_planning.py`` checks the loss and gradient against autograd.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import nn

from diffskill_ros.models.heads import feasibility_members
from diffskill_ros.models.mlp import pair_features

LossTerms = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class FrozenMLP:
    """A ReLU MLP's weights, for a forward pass and the gradient with respect to its input.

    Args:
        weights_t: per layer, W^T (in, out), contiguous.
        biases: per layer, b (out,).
    """

    weights_t: tuple[torch.Tensor, ...]
    biases: tuple[torch.Tensor, ...]

    @classmethod
    def from_sequential(cls, net: nn.Sequential) -> "FrozenMLP":
        """From ``Linear, ReLU, ..., Linear`` (what :func:`~diffskill_ros.models.mlp.mlp` builds)."""
        layers = list(net)
        linear = layers[0::2]
        if not layers or len(layers) % 2 == 0 or not all(isinstance(m, nn.Linear) for m in linear) \
                or not all(isinstance(m, nn.ReLU) for m in layers[1::2]):
            raise ValueError(f"need Linear, ReLU, ..., Linear; got {[type(m).__name__ for m in layers]}")
        return cls(tuple(m.weight.detach().float().t().contiguous() for m in linear),
                   tuple(m.bias.detach().float().contiguous() for m in linear))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x (c, in) -> (output (c, out), the post-ReLU activations of every hidden layer)."""
        acts = []
        for w, b in zip(self.weights_t[:-1], self.biases[:-1]):
            x = torch.addmm(b, x, w).clamp_min_(0.0)
            acts.append(x)
        return torch.addmm(self.biases[-1], x, self.weights_t[-1]), acts

    def input_grad(self, g_out: torch.Tensor, acts: Sequence[torch.Tensor]) -> torch.Tensor:
        """d(sum g_out * output)/dx (c, in), given the upstream gradient g_out (c, out)."""
        g = g_out
        for w, h in zip(reversed(self.weights_t[1:]), reversed(acts)):
            # ReLU's backward (autograd's own op: one vectorised pass; masked_fill_ was ~5x slower)
            g = _relu_backward(torch.mm(g, w.t()), h, 0.0)
        return torch.mm(g, self.weights_t[0].t())


_relu_backward = torch.ops.aten.threshold_backward  # (grad, relu output, 0) -> grad where output > 0, else 0


def _unpair(g: torch.Tensor, D: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient w.r.t. :func:`~diffskill_ros.models.mlp.pair_features` (c, 3D) -> gradients w.r.t.
    (z_t, z_g), each (c, D)."""
    d = g[:, 2 * D:]
    return g[:, :D] - d, g[:, D:2 * D] + d


class FusedHeadsLoss:
    """Per-seed planner loss and its gradient in z for sorted blocks of seeds (module docstring).

    Args:
        feasibility: per tool k, the MLP of f_k's logit (F = sigmoid(logit)), or the MLPs of an
            ensemble head's M members (F = mean_m sigmoid(logit_m)); every tool has the same M.
        reward: the reward MLP (standardised output).
        reward_scale, reward_shift: R = reward_scale * output + reward_shift (Sinkhorn units).
        loss_terms: (F (c, H), R (c,)) -> per-seed loss (c,), differentiable (the planner's cost).
        chunk: seeds per chunk; 0 (default) = 512 x torch.get_num_threads() at call time. On the
            2-core EPYC (loss + gradient of 4 x 1000 seeds, best of 12, against autograd's 187 ms
            on 1 thread and 109 ms on 2): 1 thread 133 ms at 512, 142 ms at 1000; 2 threads 85 ms
            at 512, 70 ms at 1000 (each op's fixed cost is not shared by the threads, so fewer,
            larger chunks pay there). Stacking the H + 1 heads into batched GEMMs was slower
            (157 / 87 ms). A (512, 256) activation is 0.5 MB.
    """

    def __init__(self, feasibility: Sequence[FrozenMLP | Sequence[FrozenMLP]], reward: FrozenMLP,
                 reward_scale: float, reward_shift: float, loss_terms: LossTerms, chunk: int = 0) -> None:
        if chunk < 0:
            raise ValueError(f"chunk must be >= 0 (0 = auto), got {chunk}")
        self.feasibility = [(f,) if isinstance(f, FrozenMLP) else tuple(f) for f in feasibility]
        if len({len(f) for f in self.feasibility}) > 1 or not all(self.feasibility):
            raise ValueError(f"every tool needs the same number (>= 1) of feasibility members, got "
                             f"{[len(f) for f in self.feasibility]}")
        self.reward = reward
        self.reward_scale, self.reward_shift = float(reward_scale), float(reward_shift)
        self.loss_terms, self.chunk = loss_terms, int(chunk)

    @classmethod
    def from_models(cls, models, loss_terms: LossTerms, chunk: int = 0) -> "FusedHeadsLoss":
        """From :class:`~diffskill_ros.models.SkillModels` (its heads and reward normalisation)."""
        norm = models.normalization
        return cls([[FrozenMLP.from_sequential(m.net) for m in feasibility_members(h)] for h in models.feasibility],
                   FrozenMLP.from_sequential(models.reward.net), norm.reward_std, norm.reward_mean,
                   loss_terms, chunk)

    def __call__(self, z: torch.Tensor, z_obs: torch.Tensor, z_goal: torch.Tensor,
                 seqs: Sequence[Sequence[int]], n_seeds: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Loss and gradient of S sequences' seeds.

        Args:
            z: (S * n_seeds, H, D) subgoals; rows s * n_seeds ... (s + 1) * n_seeds - 1 use seqs[s].
            z_obs, z_goal: (1, D) latents of the observation and the goal.
            seqs: the S tool sequences, each H tool ids.
            n_seeds: rows per sequence.

        Returns:
            (loss (S * n_seeds,), d sum(loss) / dz (S * n_seeds, H, D)).
        """
        B, H, D = z.shape
        if B != len(seqs) * n_seeds:
            raise ValueError(f"z has {B} rows, expected {len(seqs)} sequences x {n_seeds} seeds")
        z = z.detach()
        loss = torch.empty(B, device=z.device)
        grad = torch.zeros(B, H, D, device=z.device)
        chunk = self.chunk or 512 * torch.get_num_threads()
        with torch.no_grad():
            for s, tools in enumerate(seqs):
                for lo in range(s * n_seeds, (s + 1) * n_seeds, chunk):
                    hi = min(lo + chunk, (s + 1) * n_seeds)
                    loss[lo:hi] = self._chunk(z[lo:hi], z_obs, z_goal, tools, grad[lo:hi])
        return loss, grad

    def _chunk(self, z: torch.Tensor, z_obs: torch.Tensor, z_goal: torch.Tensor, tools: Sequence[int],
               grad: torch.Tensor) -> torch.Tensor:
        """Loss (c,) of one chunk z (c, H, D); adds its gradient into ``grad`` (c, H, D) in place."""
        c, H, D = z.shape
        prev = [z_obs.expand(c, D)] + [z[:, i - 1] for i in range(1, H)]
        pairs = [pair_features(prev[i], z[:, i]) for i in range(H)]
        feas = [[m.forward(pairs[i]) for m in self.feasibility[k]] for i, k in enumerate(tools)]  # [H][M]
        rew = self.reward.forward(pair_features(z[:, -1], z_goal.expand(c, D)))
        # (c, H, M); F = the members' mean probability (M = 1: sigmoid(logit), the mean is exact)
        logits = torch.stack([torch.cat([o[0] for o in members], dim=1) for members in feas], dim=1)
        logits.requires_grad_(True)
        r_std = rew[0][:, 0].clone().requires_grad_(True)                        # (c,)
        with torch.enable_grad():
            loss = self.loss_terms(torch.sigmoid(logits).mean(-1), r_std * self.reward_scale + self.reward_shift)
            g_logits, g_r = torch.autograd.grad(loss.sum(), (logits, r_std))
        for i, k in enumerate(tools):
            members = self.feasibility[k]
            g_pair = members[0].input_grad(g_logits[:, i, 0:1], feas[i][0][1])
            for j in range(1, len(members)):  # an ensemble head: the members' gradients add up
                g_pair += members[j].input_grad(g_logits[:, i, j:j + 1], feas[i][j][1])
            g_t, g_g = _unpair(g_pair, D)
            grad[:, i] += g_g
            if i > 0:
                grad[:, i - 1] += g_t
        grad[:, -1] += _unpair(self.reward.input_grad(g_r[:, None], rew[1]), D)[0]
        return loss.detach()
