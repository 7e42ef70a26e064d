"""Stage 1: train the RGB-D VAE on all training frames and goal images; keep the best by val loss."""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from tqdm import tqdm

from diffskill_ros.models.vae import RGBDVAE
from diffskill_ros.train.config import TrainConfig
from diffskill_ros.train.logs import RunLogger
from diffskill_ros.train.prepared import PreparedData

_VAL_MAX = 2048
#: Below this mean per-dimension spread of the held-out latents (the prior's is 1) the VAE has
#: all but collapsed onto its prior. On test-scene images, CutRearrange's at beta 1 measured 0.012
#: and LiftSpread's 0.76 (docs/RESULTS.md, session 20).
COLLAPSED_LATENT_STD = 0.1


@torch.no_grad()
def evaluate_vae(vae: RGBDVAE, data: PreparedData, ids: np.ndarray, batch: int = 256) -> dict[str, float]:
    """Deterministic (mean-latent) loss and per-channel-group reconstruction MSE on pool ids, and
    the spread of the latent means across them (``latent_std_mean`` / ``_min``: per-dimension
    standard deviation; near 0 the latents carry almost nothing about the scene)."""
    vae.eval()
    tot = {"loss": 0.0, "recon_mse": 0.0, "rgb_mse": 0.0, "depth_mse": 0.0, "kl": 0.0}
    mus = []
    for i in range(0, ids.size, batch):
        x = data.pool_images(ids[i: i + batch])
        loss, parts = vae.loss(x)
        mu = vae.encode(x)[0]
        mus.append(mu)
        recon = vae.decode(mu)
        n = x.shape[0]
        tot["loss"] += float(loss) * n
        tot["kl"] += parts["kl"] * n
        tot["recon_mse"] += float(((recon - x) ** 2).mean()) * n
        tot["rgb_mse"] += float(((recon[:, :3] - x[:, :3]) ** 2).mean()) * n
        tot["depth_mse"] += float(((recon[:, 3] - x[:, 3]) ** 2).mean()) * n
    out = {k: v / max(ids.size, 1) for k, v in tot.items()}
    std = torch.cat(mus).std(dim=0) if ids.size > 1 else torch.zeros(vae.config.latent_dim)
    out["latent_std_mean"], out["latent_std_min"] = float(std.mean()), float(std.min())
    return out


def train_vae(vae: RGBDVAE, data: PreparedData, cfg: TrainConfig, logger: RunLogger) -> dict[str, float]:
    """Train ``vae`` in place (best validation weights loaded at the end).

    Returns:
        Held-out metrics (``vae_recon_mse`` etc.) and throughput.
    """
    rng = np.random.default_rng([cfg.seed, 1])
    train_ids = data.vae_pool(data.split_trajs("train"))
    val_ids = data.vae_pool(data.split_trajs("val"))
    if val_ids.size > _VAL_MAX:
        val_ids = np.sort(np.random.default_rng([cfg.seed, 2]).choice(val_ids, _VAL_MAX, replace=False))
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.lr)
    best, best_state = float("inf"), copy.deepcopy(vae.state_dict())
    n_samples, t0 = 0, time.perf_counter()
    n_batches = int(np.ceil(train_ids.size / cfg.vae_batch_size))
    for epoch in range(cfg.vae_epochs):
        vae.train()
        perm = train_ids[rng.permutation(train_ids.size)]
        running = 0.0
        bar = tqdm(range(n_batches), desc=f"vae {epoch + 1}/{cfg.vae_epochs}", disable=not cfg.progress, leave=False)
        for b in bar:
            x = data.pool_images(perm[b * cfg.vae_batch_size: (b + 1) * cfg.vae_batch_size])
            loss, parts = vae.loss(x)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += float(loss.detach())
            n_samples += x.shape[0]
            bar.set_postfix(loss=f"{float(loss.detach()):.2f}", mse=f"{parts['recon_mse']:.4f}")
        val = evaluate_vae(vae, data, val_ids)
        logger.log("vae", epoch, "train", {"loss": running / max(n_batches, 1)})
        logger.log("vae", epoch, "val", val)
        if val["loss"] < best:
            best, best_state = val["loss"], copy.deepcopy(vae.state_dict())
    vae.load_state_dict(best_state)
    wall = time.perf_counter() - t0
    val = evaluate_vae(vae, data, val_ids)
    if val["latent_std_mean"] < COLLAPSED_LATENT_STD:
        print(f"warning: the VAE's held-out latents barely vary (per-dimension std {val['latent_std_mean']:.3g}, "
              f"the prior's is 1): it encodes little of the scene, and planning in its latent space will not "
              f"work; retrain with a lower --vae-beta (now {vae.config.beta:g})", flush=True)
    return {"vae_val_loss": val["loss"], "vae_recon_mse": val["recon_mse"], "vae_rgb_mse": val["rgb_mse"],
            "vae_depth_mse": val["depth_mse"], "vae_latent_std_mean": val["latent_std_mean"],
            "vae_latent_std_min": val["latent_std_min"], "vae_wall_s": wall,
            "vae_samples_per_s": n_samples / max(wall, 1e-9)}
