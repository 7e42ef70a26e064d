"""Retrain a VAE's decoder with its encoder frozen: sharper subgoal images, the same plans.

The planner works on latents only: it encodes the observation and the goal, and its heads score
latents. The policies, though, see the decoded subgoal G(z). A VAE trained at KL weight 1 decodes
blurred images, averaged over its wide posterior. LiftSpread's bundled VAE keeps where the
dough lies in its latent means: a linear read-out of the test goals' x from E(goal) is within
8 mm (correlation 0.97). Yet G(E(goal)) puts every goal near one x (slope 0.10;
docs/RESULTS.md, session 44).

This module trains the decoder alone on ``(mu, image)`` pairs, mu the frozen encoder's latent
means (plus ``latent_noise`` times its posterior spread, 0 by default). The encoder, the heads,
the policies and BC are copied as they are, so

* the latents of every observation and goal, and so every plan, stay the same (the plan
  fingerprint hashes only the encoder of a planner that does not re-rank;
  :func:`~diffskill_ros.models.checkpoint.encoder_weights_digest`), and ``evaluate --reuse-plans``
  pairs the two runs on the same plans;
* the decoder keeps the weights of its best epoch on held-out frames, the starting weights
  included, so it never ends worse there than it began.

::

    python -m diffskill_ros.train.decoder --init models/LiftSpread --data data/LS_sp43 data/LS_pc43 \\
        --out runs/LS44_dec

The output is a run directory like ``train``'s (``checkpoint.json``, safetensors parts,
``metrics.json``, ``log.csv``, ``loss_curves.png``, ``vae_grid.png``), loadable wherever a run or
bundle is and exportable with ``python -m diffskill_ros.models.export``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

#: images per encoder / evaluation pass (memory, not results)
_CHUNK = 512


@dataclass(frozen=True)
class DecoderConfig:
    """Settings of a decoder retrain.

    Args:
        init: run directory or bundle whose VAE decoder is retrained (read only).
        epochs: passes over the training frames and goals.
        lr: Adam learning rate.
        batch_size: images per step.
        latent_noise: z = mu + latent_noise * sigma * eps in training (0: the means only, the
            sharpest decoding of the latents the encoder gives; 1: the VAE's own sampling).
        val_fraction: held-out share of the demos, by trajectory (they pick the epoch).
        split_seed: seed of that split.
        seed: seeds torch and numpy.
        num_threads: torch CPU threads.
        progress: tqdm progress bars.
    """

    init: str
    epochs: int = 60
    lr: float = 1e-3
    batch_size: int = 64
    latent_noise: float = 0.0
    val_fraction: float = 0.1
    split_seed: int = 42
    seed: int = 0
    num_threads: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1 or self.num_threads < 1:
            raise ValueError(f"need epochs >= 0, batch_size >= 1, num_threads >= 1; got {self.epochs}, "
                             f"{self.batch_size}, {self.num_threads}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not self.latent_noise >= 0:
            raise ValueError(f"latent_noise must be >= 0, got {self.latent_noise}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1): the held-out frames pick the epoch; got {self.val_fraction}")


def _decoder_parameters(vae) -> list[torch.nn.Parameter]:
    return list(vae.from_z.parameters()) + list(vae.decoder.parameters())


@torch.no_grad()
def _encode_pool(vae, data, ids: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent means and log-variances (n, D) of pool images ``ids``."""
    mus, logvars = [], []
    for i in range(0, ids.size, _CHUNK):
        mu, logvar = vae.encode(data.pool_images(ids[i: i + _CHUNK]))
        mus.append(mu)
        logvars.append(logvar)
    return torch.cat(mus), torch.cat(logvars)


@torch.no_grad()
def _held_out_mse(vae, data, ids: np.ndarray, mu: torch.Tensor) -> dict[str, float]:
    """Per-pixel-channel MSE of G(mu) against the images, all channels, RGB and depth."""
    tot = {"recon_mse": 0.0, "rgb_mse": 0.0, "depth_mse": 0.0}
    for i in range(0, ids.size, _CHUNK):
        x = data.pool_images(ids[i: i + _CHUNK])
        err = (vae.decode(mu[i: i + _CHUNK]) - x) ** 2
        n = x.shape[0]
        tot["recon_mse"] += float(err.mean()) * n
        tot["rgb_mse"] += float(err[:, :3].mean()) * n
        tot["depth_mse"] += float(err[:, 3].mean()) * n
    return {k: v / max(ids.size, 1) for k, v in tot.items()}


def retrain_decoder(data_dir: str | os.PathLike | Sequence[str | os.PathLike], run_dir: str | os.PathLike,
                    cfg: DecoderConfig) -> dict[str, Any]:
    """Retrain ``cfg.init``'s VAE decoder on the frames and goals in ``data_dir``; write ``run_dir``.

    Returns:
        The run's metrics (also ``run_dir/metrics.json``): the starting models' ones, plus
        ``decoder/before/*`` and ``decoder/after/*`` (held-out reconstruction MSE of G(mu)),
        ``decoder/wall_s`` and the sizes.

    Raises:
        CheckpointError: ``cfg.init`` does not load.
        ValueError: ``run_dir`` is ``cfg.init``; the data is of another task; no held-out frames.
    """
    import torch.nn.functional as F
    from tqdm import tqdm

    from diffskill_ros.data.dataset import DemoDataset
    from diffskill_ros.data.trajectory import atomic_write_bytes
    from diffskill_ros.models.checkpoint import load_skill_models, read_checkpoint_info, save_checkpoint, start_derived_run
    from diffskill_ros.train.logs import CSV_NAME, RunLogger
    from diffskill_ros.train.plots import plot_loss_curves, plot_vae_grid
    from diffskill_ros.train.prepared import PreparedData
    from diffskill_ros.train.run import seed_everything

    init, run = Path(cfg.init), Path(run_dir)
    if run.resolve() == init.resolve():
        raise ValueError(f"--out {run} is --init: the retrain writes a new run and leaves its models as they are")
    info = read_checkpoint_info(init)
    seed_everything(cfg.seed, cfg.num_threads)
    parts = tuple(p for p in ("vae", "skills", "bc") if p in info.get("weights", {}))
    if "vae" not in parts:
        raise ValueError(f"{init}: has no VAE weights")
    models = load_skill_models(init, parts=parts)
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    ds = DemoDataset.load(dirs, cfg.val_fraction, cfg.split_seed)
    names = " + ".join(map(str, dirs))
    if ds.task != models.config.task:
        raise ValueError(f"{names}: task {ds.task!r} is not the models' {models.config.task!r}")
    if not ds.val_idx.size:
        raise ValueError(f"{names}: no held-out trajectories (val_fraction {cfg.val_fraction}); give more demos")
    # the models' own normalisation: the decoder's outputs keep the scale the policies were trained on
    data = PreparedData.from_dataset(ds, norm=models.normalization)
    vae = models.vae.eval()
    train_ids, val_ids = data.vae_pool(ds.train_idx), data.vae_pool(ds.val_idx)
    # the encoder is frozen, so each image's posterior is computed once
    mu_train, logvar_train = _encode_pool(vae, data, train_ids)
    mu_val, _ = _encode_pool(vae, data, val_ids)
    params = _decoder_parameters(vae)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    before = _held_out_mse(vae, data, val_ids, mu_val)
    best, best_state = before["recon_mse"], copy.deepcopy(vae.state_dict())
    rng = np.random.default_rng([cfg.seed, 21])
    n_batches = int(np.ceil(train_ids.size / cfg.batch_size))
    run.mkdir(parents=True, exist_ok=True)
    logger = RunLogger(run, tensorboard=False)
    t0, n_samples = time.perf_counter(), 0
    try:
        logger.log("decoder", 0, "val", before)
        for epoch in range(1, cfg.epochs + 1):
            perm = rng.permutation(train_ids.size)
            total = 0.0
            bar = tqdm(range(n_batches), desc=f"decoder {epoch}/{cfg.epochs}", disable=not cfg.progress, leave=False)
            for b in bar:
                j = perm[b * cfg.batch_size: (b + 1) * cfg.batch_size]
                x = data.pool_images(train_ids[j])
                mu = mu_train[j]
                z = mu + cfg.latent_noise * torch.randn_like(mu) * torch.exp(0.5 * logvar_train[j]) \
                    if cfg.latent_noise > 0 else mu
                # the VAE's own reconstruction term (sum of squares per image), without the KL: the
                # encoder, which the KL shapes, does not move
                loss = F.mse_loss(vae.decode(z), x, reduction="sum") / x.shape[0]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach())
                n_samples += x.shape[0]
                bar.set_postfix(sse=f"{float(loss.detach()):.1f}")
            val = _held_out_mse(vae, data, val_ids, mu_val)
            logger.log("decoder", epoch, "train", {"sse": total / max(n_batches, 1)})
            logger.log("decoder", epoch, "val", val)
            if val["recon_mse"] < best:
                best, best_state = val["recon_mse"], copy.deepcopy(vae.state_dict())
    finally:
        logger.close()
    wall = time.perf_counter() - t0
    vae.load_state_dict(best_state)
    after = _held_out_mse(vae, data, val_ids, mu_val)

    extra = start_derived_run(init, run)
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    metrics.update({f"decoder/before/{k}": v for k, v in before.items()})
    metrics.update({f"decoder/after/{k}": v for k, v in after.items()})
    metrics.update({"decoder/wall_s": wall, "decoder/samples_per_s": n_samples / max(wall, 1e-9),
                    "decoder/epochs": cfg.epochs, "decoder/n_train_images": int(train_ids.size),
                    "decoder/n_val_images": int(val_ids.size), "decoder/data_manifest_sha256": ds.manifest_digest})
    history = list(extra.get("decoder_retrains", []))
    history.append({"init": str(init), "init_weights": info.get("weights", {}), "data": [str(d) for d in dirs],
                    "data_manifest_sha256s": list(ds.manifest_digests), "config": dataclasses.asdict(cfg)})
    extra.update({"decoder_retrains": history, "metrics": metrics})
    # The dataset digest stays the starting models': their encoder and heads were trained on it.
    save_checkpoint(run, models, ["vae"], info["dataset_manifest_sha256"], extra=extra)
    text = json.dumps(metrics, indent=1, sort_keys=True).encode()
    atomic_write_bytes(run / "metrics.json", lambda f: f.write(text))
    plot_loss_curves(run / CSV_NAME, run / "loss_curves.png")
    plot_vae_grid(models, data.pool_images(val_ids[:: max(1, val_ids.size // 8)][:8]), run / "vae_grid.png")
    return metrics


def build_parser() -> argparse.ArgumentParser:
    d = DecoderConfig(init="")
    p = argparse.ArgumentParser(
        prog="python -m diffskill_ros.train.decoder",
        description="Retrain a run's or bundle's VAE decoder on demonstration frames with the encoder frozen: "
                    "sharper decoded subgoal images for the policies, the same latents and so the same plans "
                    "(evaluate --reuse-plans pairs the runs). Every other part is copied as it is; the decoder "
                    "keeps its best epoch on held-out frames, the starting weights included.")
    p.add_argument("--init", required=True, metavar="MODELS", help="run directory or bundle to start from (read only)")
    p.add_argument("--data", required=True, nargs="+", metavar="DATA",
                   help="dataset directories of the task's demos (frames and goals are the training images)")
    p.add_argument("--out", required=True, help="run directory to write (not --init)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"images per step (default {d.batch_size})")
    p.add_argument("--latent-noise", type=float, default=d.latent_noise,
                   help="train on mu + this x sigma x eps (default 0: the latent means)")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction,
                   help=f"held-out share of the demos, by trajectory (default {d.val_fraction})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed (default {d.seed})")
    p.add_argument("--threads", type=int, default=d.num_threads, help=f"torch CPU threads (default {d.num_threads})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; prints the run's decoder metrics as JSON (exit 2 on bad input)."""
    a = build_parser().parse_args(argv)
    from diffskill_ros.models.checkpoint import derived_run_cli

    def job() -> dict[str, Any]:
        cfg = DecoderConfig(init=a.init, epochs=a.epochs, lr=a.lr, batch_size=a.batch_size,
                            latent_noise=a.latent_noise, val_fraction=a.val_fraction, seed=a.seed,
                            num_threads=a.threads, progress=not a.no_progress)
        return {k: v for k, v in retrain_decoder(a.data, a.out, cfg).items() if k.startswith("decoder/")}
    return derived_run_cli(job)


if __name__ == "__main__":
    sys.exit(main())
