"""Exhaustive search over the K^H tool sequences, each with N Adam-optimised subgoal seeds.

For a sequence (k_1..k_H) and subgoals z_1..z_H (z_0 = the observation's latent, z_g the goal's),
reference section 5::

    F_i   = f_{k_i}(z_{i-1}, z_i)                       feasibility of skill i
    R     = r(z_H, z_g)                                 predicted reward (-Sinkhorn), <= 0
    score = prod_i max(F_i, 0.01) * exp(10 min(R, 0))
    loss  = -score - 0.01 sum_i F_i                     (the planner's cost C)

``PlannerConfig.objective='log'`` (not the reference's) optimises the same maximiser on a log
scale, ``loss = -sum_i log F_i - 10 min(R, 0)`` (= -log score without the floor), and still
selects by ``score``. Its gradient through a sigmoid feasibility stays ~1 where F ~ 0: with the
product, a subgoal whose F starts below the floor gets no gradient but the 0.01 bonus's, and on
LiftSpread (session 8 models) every seed of spatula -> spatula stayed at F_1 ~ 1e-21.

This module knows the heads only as two callables (``feasibility(tool, z_t, z_g)`` and
``reward(z_t, z_g)``); :func:`plan_with_models` binds them to :class:`~diffskill_ros.models.SkillModels`.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from diffskill_ros.planning.config import PlannerConfig, resolve_dtype
from diffskill_ros.planning.fused import FusedHeadsLoss
from diffskill_ros.planning.planner import adam_optimize, project_ball

FeasibilityFn = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]
RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def tool_sequences(n_tools: int, horizon: int) -> list[tuple[int, ...]]:
    """All K^H tool sequences in lexicographic order, e.g. K=2, H=2: (0,0), (0,1), (1,0), (1,1)."""
    if n_tools < 1 or horizon < 1:
        raise ValueError(f"need n_tools >= 1 and horizon >= 1, got {n_tools}, {horizon}")
    return list(itertools.product(range(n_tools), repeat=horizon))


@dataclass
class SequenceResult:
    """Best seeds of one tool sequence.

    Args:
        tools: the sequence (tool ids).
        score: best final score over its seeds.
        top_scores: (top_k,) scores of its best seeds, descending.
        top_latents: (top_k, H, D) their subgoals.
        feasibility: (H,) F_i of the best seed.
        reward: R of the best seed (Sinkhorn units).
        planning_time_s: its share of the optimisation wall time, seconds.
        search_score: with ``PlannerConfig.rerank``, the best score at the optimised latents
            (``score`` is then at the re-encoded ones); else None.
    """

    tools: tuple[int, ...]
    score: float
    top_scores: np.ndarray
    top_latents: torch.Tensor
    feasibility: np.ndarray
    reward: float
    planning_time_s: float
    search_score: float | None = None


def machine_load() -> dict:
    """The host's 1-minute load average and CPU count, recorded next to a plan's wall times.

    Planning is compute-bound, so a load above the planner's own threads means other work shared
    the cores and the time is not a benchmark (``python -m diffskill_ros.bench planner`` is): the
    11.7-15.7 s per sequence of session 28's evaluations came from two planners on 2 cores.
    """
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:  # no load average on this platform
        load = None
    return {"load_avg_1min": load, "cpus": os.cpu_count()}


@dataclass
class PlanResult:
    """Output of :func:`search_plans`.

    Args:
        tools: the chosen sequence (tool ids).
        latents: (H, D) its subgoals z_1..z_H.
        score: its score.
        feasibility: (H,) F_i; reward: R.
        sequences: every sequence's :class:`SequenceResult`, in search order.
        planning_time_s: total wall time, seconds.
        loss_history: (iterations + 1,) mean loss over all seeds.
        dtype: the precision the heads ran in ('float32' or 'bfloat16').
        machine_load: :func:`machine_load` when the search ended (None: not recorded).
    """

    tools: tuple[int, ...]
    latents: torch.Tensor
    score: float
    feasibility: np.ndarray
    reward: float
    sequences: list[SequenceResult] = field(default_factory=list)
    planning_time_s: float = 0.0
    loss_history: torch.Tensor | None = None
    dtype: str = "float32"
    machine_load: dict | None = None

    @property
    def time_per_sequence_s(self) -> float:
        """Mean planning wall time per tool sequence, seconds."""
        return self.planning_time_s / max(len(self.sequences), 1)

    def summary(self, names: Sequence[str]) -> dict:
        """JSON-ready summary (what ``/plan`` carries besides its id and stamps); ``names[k]`` = tool k."""
        return {"skills": [names[k] for k in self.tools], "tool_ids": list(self.tools), "score": self.score,
                "feasibility": [float(f) for f in self.feasibility], "predicted_reward": self.reward,
                "planning_time_s": self.planning_time_s, "planning_s_per_sequence": self.time_per_sequence_s,
                "dtype": self.dtype, "machine_load": self.machine_load, "latents": self.latents.tolist(),
                "sequences": [{"skills": [names[k] for k in s.tools], "score": s.score,
                               "feasibility": [float(f) for f in s.feasibility], "predicted_reward": s.reward,
                               "planning_time_s": s.planning_time_s}
                              | ({"search_score": s.search_score} if s.search_score is not None else {})
                              for s in self.sequences]}


def score_terms(feas: torch.Tensor, reward: torch.Tensor, cfg: PlannerConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(score (B,), loss (B,)) from feasibilities (B, H) and rewards (B,) (module docstring)."""
    if cfg.objective == "auto":
        raise ValueError("planner objective 'auto' must be resolved against the models' run directory first "
                         "(diffskill_ros.planning.config.resolve_for_run)")
    if cfg.reward_scale < 0:
        raise ValueError("planner reward_scale 'auto' must be resolved against the models' run directory first "
                         "(diffskill_ros.planning.config.resolve_for_run)")
    r_term = cfg.reward_scale * reward.clamp(max=0.0)
    score = feas.clamp_min(cfg.feasibility_floor).prod(dim=-1) * torch.exp(r_term)
    if cfg.objective == "log":
        # 1e-30: far below any useful F, above float32's underflow (log stays finite)
        return score, -torch.log(feas.clamp_min(1e-30)).sum(dim=-1) - r_term
    return score, -score - cfg.feasibility_bonus * feas.sum(dim=-1)


def _batch_terms(z: torch.Tensor, z_obs: torch.Tensor, z_goal: torch.Tensor, seq_of_row: torch.Tensor,
                 feasibility: FeasibilityFn, reward: RewardFn) -> tuple[torch.Tensor, torch.Tensor]:
    """Feasibilities (B, H) and rewards (B,) of B rows, row b using sequence ``seq_of_row[b]`` (B, H)."""
    B, H, D = z.shape
    prev = torch.cat([z_obs.expand(B, 1, D), z[:, :-1]], dim=1)
    cols = []
    for i in range(H):
        tools_i = seq_of_row[:, i]
        groups = [(k, (tools_i == k).nonzero().squeeze(1)) for k in torch.unique(tools_i).tolist()]
        if len(groups) == 1:
            cols.append(feasibility(groups[0][0], prev[:, i], z[:, i]))
            continue
        parts = [feasibility(k, prev[idx, i], z[idx, i]) for k, idx in groups]
        order = torch.cat([idx for _, idx in groups])
        cols.append(torch.cat(parts)[torch.argsort(order)])
    return torch.stack(cols, dim=1).float(), reward(z[:, -1], z_goal.expand(B, D)).float()


def search_plans(feasibility: FeasibilityFn, reward: RewardFn, z_obs: torch.Tensor, z_goal: torch.Tensor,
                 n_tools: int, cfg: PlannerConfig, sequences: Sequence[Sequence[int]] | None = None,
                 fused: FusedHeadsLoss | None = None, prior=None) -> PlanResult:
    """Optimise N subgoal seeds for each tool sequence and return the best (sequence, subgoals).

    Args:
        feasibility: (tool id, z_t (B, D), z_g (B, D)) -> F (B,) in [0, 1], differentiable.
        reward: (z_t (B, D), z_g (B, D)) -> R (B,), Sinkhorn units (<= 0), differentiable.
        z_obs: (D,) latent of the current observation (z_0).
        z_goal: (D,) latent of the goal.
        n_tools: K.
        cfg: planner settings; ``cfg.horizon`` must be >= 1 here.
        sequences: the sequences to search (default all K^H, :func:`tool_sequences`).
        fused: the same heads as a :class:`~diffskill_ros.planning.fused.FusedHeadsLoss`: the Adam
            steps then use its chunked loss and gradient instead of autograd (float32 only;
            bfloat16 keeps autocast + autograd).
        prior: where to search (``cfg.latent_prior == 'data'``): a
            :class:`~diffskill_ros.models.latent_prior.LatentPrior` (mean m, std s, (D,) each).
            Adam then runs on u with z = m + s * u, seeds u ~ N(0, I) and the ball on u. None:
            on z itself (the reference; the same as m = 0, s = 1).

    Returns:
        :class:`PlanResult` (the best seed over all sequences; ties go to the earlier sequence);
        its latents are z, whatever space the search ran in.
    """
    H = cfg.horizon
    if H < 1:
        raise ValueError("cfg.horizon must be >= 1 (resolve 0 to the task's num_stages first)")
    seqs = [tuple(int(k) for k in s) for s in (sequences if sequences is not None else tool_sequences(n_tools, H))]
    if not seqs or any(len(s) != H or not all(0 <= k < n_tools for k in s) for s in seqs):
        raise ValueError(f"every sequence needs {H} tool ids in [0, {n_tools}), got {seqs}")
    z_obs, z_goal = z_obs.detach().float().reshape(1, -1), z_goal.detach().float().reshape(1, -1)
    D, N, S = z_obs.shape[1], cfg.n_seeds, len(seqs)
    if prior is not None and prior.dim != D:
        raise ValueError(f"the latent prior has {prior.dim} dimensions, the latents {D}")
    if prior is None:
        to_z, grad_scale = (lambda u: u), None
    else:  # search in the data's whitened coordinates: dC/du = s * dC/dz
        m_, s_ = prior.mean.float(), prior.std.float()
        to_z, grad_scale = (lambda u: torch.addcmul(m_, s_, u)), s_
    gen = torch.Generator().manual_seed(int(cfg.seed))
    z_init = torch.randn(S, N, H, D, generator=gen)
    seq_t = torch.tensor(seqs, dtype=torch.long)
    project = lambda z: project_ball(z, cfg.max_sq_norm)  # noqa: E731
    dtype = resolve_dtype(cfg.dtype)
    cast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if dtype == "bfloat16" else contextlib.nullcontext

    use_fused = fused is not None and dtype == "float32"

    def run(z0: torch.Tensor, rows: torch.Tensor, block: list[tuple[int, ...]]):
        def loss_fn(u: torch.Tensor) -> torch.Tensor:
            with cast():
                f, r = _batch_terms(to_z(u), z_obs, z_goal, rows, feasibility, reward)
            return score_terms(f, r, cfg)[1]

        def vg(u: torch.Tensor):
            loss, g = fused(to_z(u), z_obs, z_goal, block, N)
            return loss, (g if grad_scale is None else g * grad_scale)
        return adam_optimize(loss_fn, z0, project, cfg.lr, cfg.iterations, value_and_grad=vg if use_fused else None)

    t0 = time.perf_counter()
    if cfg.batch_sequences:
        res = run(z_init.reshape(S * N, H, D), seq_t.repeat_interleave(N, dim=0), seqs)
        z_all, history = res.z.reshape(S, N, H, D), res.loss_history
        times = [res.wall_s / S] * S
    else:
        outs = [run(z_init[s], seq_t[s].expand(N, H), [seqs[s]]) for s in range(S)]
        z_all = torch.stack([o.z for o in outs])
        history = torch.stack([o.loss_history for o in outs]).mean(0)
        times = [o.wall_s for o in outs]
    z_all = to_z(z_all)
    with torch.no_grad(), cast():
        f, r = _batch_terms(z_all.reshape(S * N, H, D), z_obs, z_goal, seq_t.repeat_interleave(N, dim=0),
                            feasibility, reward)
    score = score_terms(f, r, cfg)[0].reshape(S, N)
    f, r = f.reshape(S, N, H), r.reshape(S, N)
    k = min(max(cfg.top_k, cfg.rerank), N)
    results = []
    for s in range(S):
        top = torch.topk(score[s], k)
        b = int(top.indices[0])
        results.append(SequenceResult(seqs[s], float(top.values[0]), top.values.numpy().copy(),
                                      z_all[s, top.indices].clone(), f[s, b].numpy().copy(), float(r[s, b]), times[s]))
    best = max(range(S), key=lambda s: (results[s].score, -s))
    bs = results[best]
    return PlanResult(bs.tools, bs.top_latents[0].clone(), bs.score, bs.feasibility, bs.reward, results,
                      time.perf_counter() - t0, history, dtype, machine_load())


@contextlib.contextmanager
def frozen(module: torch.nn.Module):
    """Temporarily turn off requires_grad on a module's parameters (planning needs dC/dz only)."""
    flags = [(p, p.requires_grad) for p in module.parameters()]
    for p, _ in flags:
        p.requires_grad_(False)
    try:
        yield module
    finally:
        for p, f in flags:
            p.requires_grad_(f)


def plan_with_models(models, obs: torch.Tensor, goal: torch.Tensor, cfg: PlannerConfig,
                     sequences: Sequence[Sequence[int]] | None = None) -> PlanResult:
    """Plan from an observation and a goal image with a task's trained models.

    Args:
        models: :class:`~diffskill_ros.models.SkillModels` (eval mode).
        obs: (1, 4, H, W) or (4, H, W) normalised current observation.
        goal: same shape, the goal observation.
        cfg: planner settings (``horizon`` >= 1).
        sequences: restrict the search to these tool sequences (ablations); default all.
    """
    obs, goal = obs.reshape(1, *obs.shape[-3:]), goal.reshape(1, *goal.shape[-3:])
    prior = None
    if cfg.latent_prior == "data":
        prior = getattr(models, "latent_prior", None)
        if prior is None:
            raise ValueError(f"latent_prior 'data' needs the models' latent prior: "
                             f"{getattr(models, 'latent_prior_error', None) or 'none loaded'}")
    elif cfg.latent_prior != "standard":
        raise ValueError(f"planner latent_prior {cfg.latent_prior!r} must be resolved against the models' run "
                         f"directory first (diffskill_ros.planning.config.resolve_for_run)")
    if cfg.rerank < 0:
        raise ValueError(f"planner rerank {cfg.rerank} (auto) must be resolved against the models' run directory "
                         f"first (diffskill_ros.planning.config.resolve_for_run)")
    fused = FusedHeadsLoss.from_models(models, lambda f, r: score_terms(f, r, cfg)[1]) if cfg.fused else None
    with frozen(models):
        z_obs, z_goal = models.encode(obs)[0], models.encode(goal)[0]
        res = search_plans(models.feasibility_prob, models.reward_value, z_obs, z_goal,
                           models.config.n_tools, cfg, sequences, fused, prior)
        return rerank_reencoded(models, res, z_obs, z_goal, cfg) if cfg.rerank else res


@torch.no_grad()
def rerank_reencoded(models, res: PlanResult, z_obs: torch.Tensor, z_goal: torch.Tensor,
                     cfg: PlannerConfig) -> PlanResult:
    """Re-score each sequence's best ``cfg.rerank`` seeds at encode(decode(z)) and choose again.

    The re-encoding goes through :func:`subgoal_images` (uint8 RGB + metric depth), i.e. the
    latents of the very images the policy will be given. Latents, images and timing stay those
    of the search; ``score``, ``feasibility`` and ``reward`` become the re-encoded ones, and
    ``search_score`` keeps the search's.

    Args:
        models: the :class:`~diffskill_ros.models.SkillModels` that planned.
        res: :func:`search_plans`'s result (with >= 1 top latents per sequence).
        z_obs, z_goal: (D,) latents of the observation and the goal.
        cfg: the planner settings (``rerank`` >= 1).
    """
    t0 = time.perf_counter()
    t_search = res.planning_time_s
    seqs = []
    for s in res.sequences:
        lat = s.top_latents[:cfg.rerank]                                             # (M, H, D)
        M, H, D = lat.shape
        rgb, depth = subgoal_images(models, lat)
        z_re = models.encode(models.observation(rgb, depth)).reshape(M, H, D)
        f, r = _batch_terms(z_re, z_obs.reshape(1, D), z_goal.reshape(1, D),
                            torch.tensor(s.tools).expand(M, H), models.feasibility_prob, models.reward_value)
        score = score_terms(f, r, cfg)[0]
        order = torch.argsort(score, descending=True, stable=True)
        b = int(order[0])
        seqs.append(SequenceResult(s.tools, float(score[b]), score[order].numpy().copy(), lat[order].clone(),
                                   f[b].numpy().copy(), float(r[b]), s.planning_time_s, search_score=s.score))
    best = max(range(len(seqs)), key=lambda i: (seqs[i].score, -i))
    bs = seqs[best]
    return PlanResult(bs.tools, bs.top_latents[0].clone(), bs.score, bs.feasibility, bs.reward, seqs,
                      t_search + time.perf_counter() - t0, res.loss_history, res.dtype, machine_load())


@torch.no_grad()
def subgoal_images(models, latents: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Decode subgoals to images: latents (H, D) -> (rgb uint8 (H, h, w, 3), metric depth float32 (H, h, w)).

    These (not the raw float decodings) are what the policy sees as goals, in process and through
    ROS alike (an ``rgb8`` + ``32FC1`` image pair carries them exactly).
    """
    return models.normalization.tensor_to_rgbd(models.decode(latents.reshape(-1, latents.shape[-1])))


def plan_goal_images(models, latents: torch.Tensor, goal: tuple[np.ndarray, np.ndarray],
                     cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The goal image of each of a plan's skills: its decoded subgoals (:func:`subgoal_images`),
    the last replaced by the goal image itself when ``cfg.last_subgoal == 'goal'``, by the goal's
    VAE reconstruction G(E(goal)) when it is 'goal_decoded'.

    Args:
        models: the planning models.
        latents: (H, D) the plan's subgoals.
        goal: the goal's (uint8 rgb (h, w, 3), metric depth float32 (h, w)), what the planner got.
        cfg: planner settings.

    Returns:
        (rgb uint8 (H, h, w, 3), depth float32 (H, h, w)); what planner_node publishes and the
        policy is given, in process and through ROS alike.
    """
    if cfg.last_subgoal == "auto":
        raise ValueError("planner last_subgoal 'auto' must be resolved against the models' run directory first "
                         "(diffskill_ros.planning.config.resolve_for_run)")
    rgb, depth = subgoal_images(models, latents)
    if cfg.last_subgoal in ("goal", "goal_decoded"):
        g_rgb, g_depth = np.asarray(goal[0], np.uint8), np.asarray(goal[1], np.float32)
        if g_rgb.shape != rgb.shape[1:] or g_depth.shape != depth.shape[1:]:
            raise ValueError(f"goal images {g_rgb.shape} / {g_depth.shape} do not match the subgoals "
                             f"{rgb.shape[1:]} / {depth.shape[1:]}")
        if cfg.last_subgoal == "goal_decoded":
            (g_rgb,), (g_depth,) = subgoal_images(models, models.encode(models.observation(g_rgb, g_depth)[None]))
        rgb, depth = rgb.copy(), depth.copy()
        rgb[-1], depth[-1] = g_rgb, g_depth
    return rgb, depth
