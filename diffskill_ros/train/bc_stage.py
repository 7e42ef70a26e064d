"""BC baseline: one goal-conditioned policy over the full action vector, trained on every demo
(all tools, including multi-tool skills) with the same hindsight relabelling."""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from diffskill_ros.models.skill_set import SkillModels
from diffskill_ros.train.augment import random_shift
from diffskill_ros.train.config import TrainConfig
from diffskill_ros.train.logs import RunLogger
from diffskill_ros.train.optim import adam_with_policy_decay
from diffskill_ros.train.prepared import PreparedData
from diffskill_ros.train.sampling import PolicyBatch, sample_policy_batch

_VAL_N = 512


def bc_loss(models: SkillModels, data: PreparedData, pb: PolicyBatch, shift: int = 0
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(action MSE over all A dims, done BCE); images randomly shifted by up to ``shift`` pixels."""
    a, d = models.bc(*random_shift([data.frames(pb.frame), data.goal_images(pb.traj, pb.goal_frame)], shift))
    return (F.mse_loss(a, data.actions[torch.from_numpy(pb.frame)]),
            F.binary_cross_entropy_with_logits(d, torch.from_numpy(pb.done)))


def train_bc(models: SkillModels, data: PreparedData, cfg: TrainConfig, logger: RunLogger) -> dict[str, float]:
    """Train ``models.bc`` in place; best validation weights loaded at the end."""
    torch.manual_seed(cfg.seed + 6)
    rng = np.random.default_rng([cfg.seed, 6])
    train_t, val_t = data.split_trajs("train"), data.split_trajs("val")
    val_pb = sample_policy_batch(data.index, val_t, _VAL_N, np.random.default_rng([cfg.seed, 7]), cfg.hindsight_p,
                                 data.done_orig)
    opt = adam_with_policy_decay(models.bc.parameters(), cfg.lr, cfg.policy_weight_decay, models.bc.parameters())
    steps = max(1, int(np.ceil(data.index.horizon[train_t].sum() / cfg.batch_size)))
    best, best_state = float("inf"), copy.deepcopy(models.bc.state_dict())
    n_samples, t0 = 0, time.perf_counter()
    for epoch in range(cfg.bc_epochs):
        models.bc.train()
        tot = 0.0
        bar = tqdm(range(steps), desc=f"bc {epoch + 1}/{cfg.bc_epochs}", disable=not cfg.progress, leave=False)
        for _ in bar:
            pb = sample_policy_batch(data.index, train_t, cfg.batch_size, rng, cfg.hindsight_p, data.done_orig)
            la, ld = bc_loss(models, data, pb, cfg.policy_shift)
            loss = cfg.w_action * la + cfg.w_done * ld
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach())
            n_samples += cfg.batch_size
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        models.bc.eval()
        with torch.no_grad():
            la, ld = bc_loss(models, data, val_pb)
        val = float(cfg.w_action * la + cfg.w_done * ld)
        logger.log("bc", epoch, "train", {"total": tot / steps})
        logger.log("bc", epoch, "val", {"total": val, "action": float(la), "done": float(ld)})
        if val < best:
            best, best_state = val, copy.deepcopy(models.bc.state_dict())
    models.bc.load_state_dict(best_state)
    wall = time.perf_counter() - t0
    out: dict[str, float] = {"bc_wall_s": wall, "bc_samples_per_s": n_samples / max(wall, 1e-9)}
    with torch.no_grad():
        for k, name in enumerate(data.ds.action_tools):
            trajs = data.tool_trajs(k, "val")
            if trajs.size == 0:
                continue
            pb = sample_policy_batch(data.index, trajs, _VAL_N, np.random.default_rng([cfg.seed, 8, k]), 0.0,
                                     data.done_orig)
            lo, hi = models.config.action_slices[k]
            a, _ = models.bc(data.frames(pb.frame), data.goal_images(pb.traj, pb.goal_frame))
            out[f"bc_action_mse/{name}"] = float(F.mse_loss(a[:, lo:hi],
                                                            data.actions[torch.from_numpy(pb.frame)][:, lo:hi]))
    return out
