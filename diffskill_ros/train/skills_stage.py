"""Stage 2: per-tool policies, feasibility predictors and the reward predictor, trained jointly.

The VAE is frozen; every frame and goal image is encoded once (mean latents) and the cached
latents get N(0, latent_noise^2) noise in training. Loss per step
= sum_k [w_action * MSE(action_k) + w_done * BCE(done_k) + w_feasibility * BCE_w(feas_k)]
  + w_reward * MSE(reward), with each module's best weights chosen by its own validation loss.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from diffskill_ros.models.heads import FeasibilityEnsemble
from diffskill_ros.models.latent_prior import LatentPrior
from diffskill_ros.models.policy import policy_members
from diffskill_ros.models.skill_set import SkillModels
from diffskill_ros.planning.config import PlannerConfig
from diffskill_ros.train.augment import random_shift
from diffskill_ros.train.config import TrainConfig
from diffskill_ros.train.logs import RunLogger
from diffskill_ros.train.mined import mine_feasible_pairs
from diffskill_ros.train.optim import adam_with_policy_decay
from diffskill_ros.train.prepared import PreparedData
from diffskill_ros.train.reward_bank import RewardBank, build_reward_bank
from diffskill_ros.train.sampling import (
    TRAJ_GOAL, PolicyBatch, feasibility_weights, sample_cross_tool_negatives, sample_feasibility_batch, sample_frames,
    sample_policy_batch,
)

_VAL_N = 512


@torch.no_grad()
def encode_images(models: SkillModels, images: torch.Tensor, batch: int = 512) -> torch.Tensor:
    """Mean latents (B, dimz) of normalised images (B, 4, H, W)."""
    models.vae.eval()
    return torch.cat([models.vae.encode(images[i: i + batch].float())[0] for i in range(0, images.shape[0], batch)])


def cache_latents(models: SkillModels, data: PreparedData, batch: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean latents of every frame (F, dimz) and goal image (N, dimz)."""
    return encode_images(models, data.obs, batch), encode_images(models, data.goals, batch)


@dataclass
class _Latents:
    frames: torch.Tensor
    goals: torch.Tensor
    noise: float
    gen: torch.Generator

    def get(self, idx: np.ndarray, goals: bool = False, noisy: bool = True) -> torch.Tensor:
        z = (self.goals if goals else self.frames)[torch.from_numpy(np.asarray(idx, np.int64))]
        if noisy and self.noise > 0:
            z = z + torch.randn(z.shape, generator=self.gen) * self.noise
        return z


@torch.no_grad()
def reconstruct(models: SkillModels, z: torch.Tensor, batch: int = 512) -> torch.Tensor:
    """float16 VAE decodings (B, 4, H, W) of latents z (B, dimz)."""
    models.vae.eval()
    return torch.cat([models.vae.decode(z[i: i + batch]).half() for i in range(0, z.shape[0], batch)])


@dataclass
class _Reconstructions:
    """decode(encode(.)) of every frame (F, 4, H, W) and goal image (N, 4, H, W), float16."""

    frames: torch.Tensor
    goals: torch.Tensor

    def goal_images(self, traj: np.ndarray, goal_frame: np.ndarray) -> torch.Tensor:
        """The reconstructions of :meth:`PreparedData.goal_images`'s goals."""
        out = self.goals[torch.from_numpy(np.asarray(traj, np.int64))].float()
        rel = np.flatnonzero(goal_frame != TRAJ_GOAL)
        if rel.size:
            out[torch.from_numpy(rel)] = self.frames[torch.from_numpy(goal_frame[rel])].float()
        return out


def policy_goals(data: PreparedData, pb: PolicyBatch, recon: _Reconstructions | None = None,
                 use_recon: np.ndarray | None = None) -> torch.Tensor:
    """Goal images (B, 4, H, W) of a policy batch; where ``use_recon`` (B,) is set, the goal's
    VAE reconstruction instead of the image itself."""
    goals = data.goal_images(pb.traj, pb.goal_frame)
    if recon is not None and use_recon is not None and use_recon.any():
        sel = np.flatnonzero(use_recon)
        goals[torch.from_numpy(sel)] = recon.goal_images(pb.traj[sel], pb.goal_frame[sel])
    return goals


def policy_member_losses(models: SkillModels, data: PreparedData, tool: int, pb: PolicyBatch,
                         goals: torch.Tensor | None = None, shift: int = 0) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(action MSE over the tool's dims, done BCE) of each member of tool ``tool``'s policy (one
    pair for a single policy) on one policy batch (goals default: the batch's goal images), the
    images randomly shifted by up to ``shift`` pixels (``train.augment``; 0 = as they are).
    Members share the batch and are trained on their own losses, not on their average's."""
    lo, hi = models.config.action_slices[tool]
    goals = data.goal_images(pb.traj, pb.goal_frame) if goals is None else goals
    obs, goals = random_shift([data.frames(pb.frame), goals], shift)
    target = data.actions[torch.from_numpy(pb.frame)][:, lo:hi]
    done = torch.from_numpy(pb.done)
    out = []
    for member in policy_members(models.policies[tool]):
        a_pred, done_logit = member(obs, goals)
        out.append((F.mse_loss(a_pred, target), F.binary_cross_entropy_with_logits(done_logit, done)))
    return out


def policy_unit_losses(models: SkillModels, data: PreparedData, tool: int, pb: PolicyBatch,
                       goals: torch.Tensor | None = None, shift: int = 0) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """:func:`policy_member_losses` keyed by the parameter prefix under which each member's best
    weights are selected: ``policies.k`` for a single policy, ``policies.k.members.m`` for an
    ensemble's members."""
    per = policy_member_losses(models, data, tool, pb, goals, shift)
    if len(per) == 1:
        return {f"policies.{tool}": per[0]}
    return {f"policies.{tool}.members.{m}": pair for m, pair in enumerate(per)}


def feasibility_unit_losses(models: SkillModels, tool: int, z_t: torch.Tensor, z_g: torch.Tensor,
                            label: torch.Tensor, weight: torch.Tensor) -> dict[str, torch.Tensor]:
    """Balanced (weights sum to 1) binary cross-entropy of f_tool on latent pairs, per unit whose
    weights are selected: ``feasibility.k`` for a single head, ``feasibility.k.members.m`` for an
    ensemble's members (each trained on its own loss, as the policies' members)."""
    head = models.feasibility[tool]

    def bce(logits: torch.Tensor) -> torch.Tensor:
        return (F.binary_cross_entropy_with_logits(logits, label, reduction="none") * weight).sum()

    if not isinstance(head, FeasibilityEnsemble):
        return {f"feasibility.{tool}": bce(head.logits(z_t, z_g))}
    return {f"feasibility.{tool}.members.{m}": bce(lg) for m, lg in enumerate(head.member_logits(z_t, z_g))}


class _Sampler:
    """Draws the stage-2 batches of one split."""

    def __init__(self, data: PreparedData, cfg: TrainConfig, split: str, rng: np.random.Generator,
                 lat: _Latents, n: int, recon: _Reconstructions | None = None, bank: RewardBank | None = None,
                 n_mined: int = 0, prior: LatentPrior | None = None) -> None:
        self.data, self.cfg, self.rng, self.lat, self.n, self.recon = data, cfg, rng, lat, n, recon
        self.n_mined = n_mined
        self.prior = prior  # where random and mined negatives lie (cfg.neg_latent_prior 'data'); None: N(0, I)
        self.bank = bank
        # The bank's draws have their own stream, so runs with and without relabelling see the
        # same policy, feasibility and own-goal batches (only which reward samples are replaced differs).
        self.bank_rng = np.random.default_rng([cfg.seed, {"train": 0, "val": 1}.get(split, 2), 17])
        self.tool_trajs = [data.tool_trajs(k, split) for k in range(data.ds.n_tools)]
        self.all_trajs = data.split_trajs(split)
        nb, nr, nc = cfg.n_buffer_neg, cfg.n_random_neg, cfg.n_cross_tool_neg
        tool_of = data.ds.tool_id
        self.other_trajs = []  # per tool: single-tool demos of the other tools (val falls back to train)
        for k in range(data.ds.n_tools):
            other = self.all_trajs[(tool_of[self.all_trajs] >= 0) & (tool_of[self.all_trajs] != k)]
            if other.size == 0:
                other = data.ds.train_idx[(tool_of[data.ds.train_idx] >= 0) & (tool_of[data.ds.train_idx] != k)]
            if nc and other.size == 0:
                raise ValueError(f"n_cross_tool_neg > 0 needs demos of a tool other than "
                                 f"{data.ds.action_tools[k]!r}")
            self.other_trajs.append(other)
        # Order: positives, buffer negatives, random, cross-tool, mined; every negative weighs the same.
        self.weight = torch.from_numpy(feasibility_weights(n, nb, nr + nc + n_mined))
        self.label = torch.cat([torch.ones(n), torch.zeros(nb + nr + nc + n_mined)])

    def policy(self, k: int, hindsight_p: float | None = None) -> tuple[PolicyBatch, torch.Tensor]:
        """A policy batch of tool k and its goal images (reconstructed with goal_recon_p)."""
        p = self.cfg.hindsight_p if hindsight_p is None else hindsight_p
        pb = sample_policy_batch(self.data.index, self.tool_trajs[k], self.n, self.rng, p, self.data.done_orig)
        use_recon = None
        if self.recon is not None:
            use_recon = self.rng.random(self.n) < self.cfg.goal_recon_p
        return pb, policy_goals(self.data, pb, self.recon, use_recon)

    def feasibility(self, k: int, noisy: bool = True, models: SkillModels | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_t, z_g) of tool k's pairs; after-reset endpoints index the rows after the F frames
        of ``lat.frames`` (``train_skills`` appends them when ``feas_after_reset_p`` > 0). With
        ``n_mined`` > 0, ``models``' head k is mined for that many more negatives (appended)."""
        fb = sample_feasibility_batch(self.data.index, self.tool_trajs[k], self.all_trajs, self.n,
                                      self.cfg.n_buffer_neg, self.cfg.n_random_neg, self.rng,
                                      self.cfg.feas_after_reset_p)
        zr = torch.randn((2, fb.n_random, self.lat.frames.shape[1]), generator=self.lat.gen)
        if self.prior is not None:
            zr = self.prior.to_latent(zr)
        z_t = torch.cat([self.lat.get(fb.frame_t, noisy=noisy), zr[0]])
        z_g = torch.cat([self.lat.get(fb.frame_g, noisy=noisy), zr[1]])
        if self.cfg.n_cross_tool_neg:
            ct, cg = sample_cross_tool_negatives(self.data.index, self.other_trajs[k], self.tool_trajs[k],
                                                 self.cfg.n_cross_tool_neg, self.rng, self.cfg.feas_after_reset_p)
            z_t = torch.cat([z_t, self.lat.get(ct, noisy=noisy)])
            z_g = torch.cat([z_g, self.lat.get(cg, noisy=noisy)])
        if self.n_mined:
            if models is None:
                raise ValueError("mined negatives need the models")
            zm_t, zm_g = mine_feasible_pairs(models.feasibility[k], z_t[: self.n], self.n_mined, self.cfg.mined_steps,
                                             self.cfg.mined_lr, PlannerConfig().max_sq_norm, self.lat.gen,
                                             self.prior)
            z_t, z_g = torch.cat([z_t, zm_t]), torch.cat([z_g, zm_g])
        return z_t, z_g

    def reward(self, noisy: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z_t, z_g, normalised target): own-goal samples, a ``reward_relabel_p`` share of them
        replaced by bank pairs (drawn from ``bank_rng``, so the main stream is unchanged)."""
        tr, frame = sample_frames(self.data.index, self.all_trajs, self.n, self.rng)
        target = self.data.reward_target[torch.from_numpy(frame)]
        if self.bank is not None and self.cfg.reward_relabel_p > 0:
            sel = np.flatnonzero(self.bank_rng.random(self.n) < self.cfg.reward_relabel_p)
            b = self.bank_rng.integers(0, len(self.bank), sel.size)
            frame, tr = frame.copy(), tr.copy()
            frame[sel], tr[sel] = self.bank.frame[b], self.bank.goal_traj[b]
            target = target.clone()
            target[torch.from_numpy(sel)] = torch.from_numpy(
                self.data.norm.reward_to_normalized(-self.bank.emd[b]).astype(np.float32))
        return self.lat.get(frame, noisy=noisy), self.lat.get(tr, goals=True, noisy=noisy), target


def _step_losses(models: SkillModels, data: PreparedData, s: _Sampler, batches: dict, cfg: TrainConfig
                 ) -> tuple[dict, dict]:
    """(losses by name, summed into the total; {parameter prefix: its loss terms}, whose weights
    are selected each on its own by their sum: ``policies.k`` (action, done) for a single policy,
    ``policies.k.members.m`` for an ensemble's members, and ``feasibility.k.members.m``
    (feasibility,) for an ensemble head's; a single head is selected by ``feas_k``)."""
    out: dict[str, torch.Tensor] = {}
    units: dict[str, tuple[torch.Tensor, ...]] = {}
    for k in range(data.ds.n_tools):
        per_unit = policy_unit_losses(models, data, k, *batches[f"pol{k}"],
                                      shift=cfg.policy_shift if models.training else 0)
        units.update(per_unit)
        out[f"action_{k}"] = torch.stack([la for la, _ in per_unit.values()]).mean()
        out[f"done_{k}"] = torch.stack([ld for _, ld in per_unit.values()]).mean()
        z_t, z_g = batches[f"feas{k}"]
        per_head = feasibility_unit_losses(models, k, z_t, z_g, s.label, s.weight)
        if len(per_head) == 1:
            out[f"feas_{k}"] = next(iter(per_head.values()))
        else:
            out[f"feas_{k}"] = torch.stack(list(per_head.values())).mean()
            units.update({u: (v,) for u, v in per_head.items()})
    z_t, z_g, r = batches["reward"]
    out["reward"] = F.mse_loss(models.reward(z_t, z_g), r)
    return out, units


def _total(losses: dict, cfg: TrainConfig) -> torch.Tensor:
    w = {"action": cfg.w_action, "done": cfg.w_done, "feas": cfg.w_feasibility, "reward": cfg.w_reward}
    return sum(w[name.split("_")[0]] * v for name, v in losses.items())


def reward_banks(data: PreparedData, cfg: TrainConfig, run_dir=None) -> tuple[RewardBank | None, RewardBank | None]:
    """(train bank or None, val bank or None) of relabelled reward pairs (``train.reward_bank``).

    The train bank is built only when ``cfg.reward_relabel_p > 0``; the val bank whenever the data
    holds particles (so runs with and without relabelling report the same held-out metric).
    Both are cached in ``run_dir`` (keyed by data, trajectories, count, seed and metric).
    """
    from pathlib import Path

    from diffskill_ros.config import LossConfig
    from diffskill_ros.tasks import load_task
    ds = data.ds
    try:
        loss = load_task(ds.task).loss
    except (KeyError, ValueError, FileNotFoundError):  # synthetic data: the default metric
        loss = LossConfig()
    run = Path(run_dir) if run_dir is not None else None
    train_t, val_t = ds.has_particles(data.split_trajs("train")), ds.has_particles(data.split_trajs("val"))
    train = val = None
    if cfg.reward_relabel_p > 0:
        if train_t.size < 2:
            raise ValueError(f"reward_relabel_p > 0 needs demos with stored particles; {ds.n_traj} trajectories, "
                             f"{train_t.size} training ones with particles (regenerate the dataset)")
        train = build_reward_bank(ds, train_t, cfg.reward_bank_pairs, loss, cfg.seed,
                                  run / "reward_bank_train.npz" if run else None, cfg.progress)
    if val_t.size >= 2 and cfg.reward_bank_val_pairs > 0:
        val = build_reward_bank(ds, val_t, cfg.reward_bank_val_pairs, loss, cfg.seed + 1,
                                run / "reward_bank_val.npz" if run else None, cfg.progress)
    return train, val


def negatives_prior(models: SkillModels, cfg: TrainConfig) -> LatentPrior | None:
    """The latent prior the random and mined negatives follow (``cfg.neg_latent_prior``), or None
    for N(0, I).

    Raises:
        ValueError: 'data' and the models carry no latent prior of their VAE.
    """
    if cfg.neg_latent_prior == "standard":
        return None
    prior = getattr(models, "latent_prior", None)
    if prior is None:
        raise ValueError(f"neg_latent_prior 'data' needs the run's latent prior (latent_prior.json, "
                         f"python -m diffskill_ros.train.latent_prior): "
                         f"{getattr(models, 'latent_prior_error', None) or 'none loaded'}")
    return prior


def train_skills(models: SkillModels, data: PreparedData, cfg: TrainConfig, logger: RunLogger) -> dict[str, float]:
    """Train policies, feasibility and reward in place (best val weights per module loaded at the end)."""
    bank, val_bank = reward_banks(data, cfg, logger.path.parent)
    torch.manual_seed(cfg.seed + 2)
    gen = torch.Generator().manual_seed(cfg.seed + 3)
    zf, zg = cache_latents(models, data)
    recon = _Reconstructions(reconstruct(models, zf), reconstruct(models, zg)) if cfg.goal_recon_p > 0 else None
    if cfg.feas_after_reset_p > 0:  # after-reset endpoint ids are F + traj (train.sampling)
        zf = torch.cat([zf, encode_images(models, data.after)])
    lat = _Latents(zf, zg, cfg.latent_noise, gen)
    K = data.ds.n_tools
    prior = negatives_prior(models, cfg)
    train_s = _Sampler(data, cfg, "train", np.random.default_rng([cfg.seed, 3]), lat, cfg.batch_size, recon, bank,
                       n_mined=cfg.n_mined_neg, prior=prior)
    val_gen = torch.Generator().manual_seed(cfg.seed + 4)
    val_lat = _Latents(zf, zg, 0.0, val_gen)
    # With relabelling on, the reward head is also selected on relabelled held-out pairs.
    val_s = _Sampler(data, cfg, "val", np.random.default_rng([cfg.seed, 4]), val_lat, _VAL_N, recon,
                     val_bank if cfg.reward_relabel_p > 0 else None, prior=prior)
    val_batches = {**{f"pol{k}": val_s.policy(k) for k in range(K)},
                   **{f"feas{k}": val_s.feasibility(k, noisy=False) for k in range(K)}, "reward": val_s.reward(False)}
    for m in models.vae.parameters():
        m.requires_grad_(False)
    params = [p for n, p in models.named_parameters() if n.startswith(("policies.", "feasibility.", "reward."))]
    opt = adam_with_policy_decay(params, cfg.lr, cfg.policy_weight_decay, models.policies.parameters())
    # Best weights by validation loss per module; the policies' units (a policy, or each member of
    # an ensemble) and an ensemble head's members come from _step_losses.
    modules = {**{f"feasibility.{k}": (f"feas_{k}",) for k in range(K)
                  if not isinstance(models.feasibility[k], FeasibilityEnsemble)}, "reward": ("reward",)}
    best = {m: float("inf") for m in modules}
    best_state = copy.deepcopy(models.state_dict())
    n_train_tr = max(int(data.index.horizon[t].sum()) for t in train_s.tool_trajs)
    steps = max(1, int(np.ceil(n_train_tr / cfg.batch_size)))
    n_samples, t0 = 0, time.perf_counter()
    for epoch in range(cfg.skill_epochs):
        models.train()
        models.vae.eval()
        sums: dict[str, float] = {}
        bar = tqdm(range(steps), desc=f"skills {epoch + 1}/{cfg.skill_epochs}", disable=not cfg.progress, leave=False)
        for _ in bar:
            batches = {**{f"pol{k}": train_s.policy(k) for k in range(K)},
                       **{f"feas{k}": train_s.feasibility(k, models=models) for k in range(K)},
                       "reward": train_s.reward()}
            losses, _ = _step_losses(models, data, train_s, batches, cfg)
            total = _total(losses, cfg)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            n_samples += K * cfg.batch_size
            for name, v in {**losses, "total": total}.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach())
            bar.set_postfix(loss=f"{float(total.detach()):.3f}")
        models.eval()
        with torch.no_grad():
            val_t, units_t = _step_losses(models, data, val_s, val_batches, cfg)
        val = {n: float(v) for n, v in val_t.items()}
        val["total"] = float(_total(val, cfg))
        logger.log("skills", epoch, "train", {n: v / steps for n, v in sums.items()})
        logger.log("skills", epoch, "val", val)
        state = models.state_dict()
        by_module = {mod: sum(val[n] for n in names) for mod, names in modules.items()}
        by_module.update({mod: sum(float(t) for t in terms) for mod, terms in units_t.items()})
        for mod, v in by_module.items():
            if v < best.setdefault(mod, float("inf")):
                best[mod] = v
                for key in state:
                    if key.startswith(mod + "."):
                        best_state[key] = state[key].detach().clone()
    models.load_state_dict(best_state)
    wall = time.perf_counter() - t0
    out = evaluate_skills(models, data, lat, cfg, recon, val_bank)
    if bank is not None:
        out["reward_bank_pairs"] = len(bank)
    out.update({"skills_wall_s": wall, "skills_samples_per_s": n_samples / max(wall, 1e-9)})
    return out


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two 1-D arrays (no ties handling beyond argsort order)."""
    if a.size < 2:
        return float("nan")
    ra, rb = np.argsort(np.argsort(a)).astype(np.float64), np.argsort(np.argsort(b)).astype(np.float64)
    return float(np.corrcoef(ra, rb)[0, 1])


@torch.no_grad()
def evaluate_skills(models: SkillModels, data: PreparedData, lat: _Latents, cfg: TrainConfig,
                    recon: _Reconstructions | None = None, val_bank: RewardBank | None = None) -> dict[str, float]:
    """Held-out metrics: per-tool action MSE / done accuracy (original goals; with ``recon``, the
    action MSE on reconstructed goals too), feasibility accuracy on positives, buffer and random
    negatives, reward MSE in Sinkhorn units on own goals and (with ``val_bank``) on other
    held-out trajectories' goals, plus the rank correlation that sequence choice depends on."""
    models.eval()
    noiseless = _Latents(lat.frames, lat.goals, 0.0, torch.Generator().manual_seed(cfg.seed + 5))
    s = _Sampler(data, cfg, "val", np.random.default_rng([cfg.seed, 5]), noiseless, _VAL_N,
                 prior=negatives_prior(models, cfg))
    data_prior = getattr(models, "latent_prior", None)
    out: dict[str, float] = {}
    names = data.ds.action_tools
    for k in range(data.ds.n_tools):
        pb = sample_policy_batch(data.index, s.tool_trajs[k], _VAL_N, s.rng, 0.0, data.done_orig)
        lo, hi = models.config.action_slices[k]
        target = data.actions[torch.from_numpy(pb.frame)][:, lo:hi]
        obs, goals = data.frames(pb.frame), data.goal_images(pb.traj, pb.goal_frame)
        a, d = models.policies[k](obs, goals)
        out[f"action_mse/{names[k]}"] = float(F.mse_loss(a, target))
        members = policy_members(models.policies[k])
        if len(members) > 1:  # the ensemble's gain over its members
            out[f"action_mse_member_mean/{names[k]}"] = float(np.mean(
                [float(F.mse_loss(member(obs, goals)[0], target)) for member in members]))
        if recon is not None:
            a_r, _ = models.policies[k](obs, recon.goal_images(pb.traj, pb.goal_frame))
            out[f"action_mse_recon_goal/{names[k]}"] = float(F.mse_loss(a_r, target))
        out[f"done_acc/{names[k]}"] = float(((d > 0).float() == torch.from_numpy(pb.done)).float().mean())
        z_t, z_g = s.feasibility(k, noisy=False)
        p = models.feasibility[k](z_t, z_g)
        n, nb = _VAL_N, cfg.n_buffer_neg
        acc_pos = float((p[:n] > 0.5).float().mean())
        acc_buf = float((p[n: n + nb] < 0.5).float().mean()) if nb else float("nan")
        nr, nc = cfg.n_random_neg, cfg.n_cross_tool_neg
        acc_rand = float((p[n + nb: n + nb + nr] < 0.5).float().mean()) if nr else float("nan")
        if nc:
            out[f"feas_acc_cross_tool_neg/{names[k]}"] = float((p[n + nb + nr:] < 0.5).float().mean())
        acc_neg = float((p[n:] < 0.5).float().mean())
        out[f"feas_acc/{names[k]}"] = 0.5 * (acc_pos + acc_neg)
        out[f"feas_acc_pos/{names[k]}"] = acc_pos
        out[f"feas_acc_buffer_neg/{names[k]}"] = acc_buf
        out[f"feas_acc_random_neg/{names[k]}"] = acc_rand
        # The head's mean at what the planner's optimiser finds in 100 steps: a ceiling, not an error
        # rate (staying put, f(z, z), is feasible and found too), compared between runs.
        zm_t, zm_g = mine_feasible_pairs(models.feasibility[k], z_t[:n], 256, 100, 0.5, PlannerConfig().max_sq_norm,
                                         torch.Generator().manual_seed(cfg.seed + 6))
        out[f"feas_mined/{names[k]}"] = float(models.feasibility[k](zm_t, zm_g).mean())
        if data_prior is not None:  # the same, where a latent_prior='data' planner searches
            zm_t, zm_g = mine_feasible_pairs(models.feasibility[k], z_t[:n], 256, 100, 0.5, PlannerConfig().max_sq_norm,
                                             torch.Generator().manual_seed(cfg.seed + 6), data_prior)
            out[f"feas_mined_data/{names[k]}"] = float(models.feasibility[k](zm_t, zm_g).mean())
    trajs = data.split_trajs("val")
    frames = data.ds.frames_of(trajs)
    z_t, z_g = noiseless.get(frames, noisy=False), noiseless.get(data.ds.traj_of_frame[frames], goals=True, noisy=False)
    pred = models.reward_value(z_t, z_g)
    true = torch.from_numpy(-data.ds.emd[frames])
    out["reward_mse"] = float(F.mse_loss(pred, true))
    out["reward_rmse"] = out["reward_mse"] ** 0.5
    out["reward_target_std"] = float(true.std()) if true.numel() > 1 else 0.0
    if val_bank is not None and len(val_bank):
        pred = models.reward_value(noiseless.get(val_bank.frame, noisy=False),
                                   noiseless.get(val_bank.goal_traj, goals=True, noisy=False))
        true = torch.from_numpy(-val_bank.emd)
        out["reward_rmse_relabelled"] = float(F.mse_loss(pred, true)) ** 0.5
        out["reward_target_std_relabelled"] = float(true.std()) if true.numel() > 1 else 0.0
        out["reward_spearman_relabelled"] = _spearman(pred.numpy(), true.numpy())
    out["feas_acc"] = float(np.mean([out[f"feas_acc/{n}"] for n in names]))
    return out
