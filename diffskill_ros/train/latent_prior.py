"""Fit a run's latent prior (:mod:`diffskill_ros.models.latent_prior`) to its training images.

The VAE stage does this itself; this command fits it for a run trained before it did::

    python -m diffskill_ros.train.latent_prior --data data/CutRearrange_s19 --models runs/CutRearrange_s20_b01
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from diffskill_ros.models.checkpoint import CheckpointError, load_skill_models, read_checkpoint_info
from diffskill_ros.models.latent_prior import fit_latent_prior, save_latent_prior
from diffskill_ros.train.prepared import PreparedData

_BATCH = 256


def fit_run_latent_prior(models, data: PreparedData, run_dir: str | Path) -> dict[str, Any]:
    """Fit the prior to the encoder means of the training split's frames and goal images (the
    VAE's own training images), write ``latent_prior.json`` beside ``run_dir``'s checkpoint, and
    return its figures (``latent_prior_std_min`` / ``_max``, ``latent_prior_mean_norm``, ``n_images``).

    Args:
        models: the run's :class:`~diffskill_ros.models.SkillModels` with its trained VAE (as saved).
        data: the run's training data.
        run_dir: the run directory (its ``checkpoint.json`` names the VAE weights' SHA-256).
    """
    ids = data.vae_pool(data.split_trajs("train"))
    was_training = models.training
    models.eval()
    try:
        prior = fit_latent_prior(models.encode, (data.pool_images(ids[i: i + _BATCH]) for i in range(0, ids.size, _BATCH)))
    finally:
        models.train(was_training)
    vae_sha = read_checkpoint_info(run_dir).get("weights", {}).get("vae")
    if vae_sha is None:
        raise CheckpointError(f"{Path(run_dir)}: checkpoint.json lists no VAE weights")
    save_latent_prior(run_dir, prior, vae_sha)
    models.latent_prior, models.latent_prior_error = prior, None  # a run's later stages may use it at once
    return {"latent_prior_std_min": float(prior.std.min()), "latent_prior_std_max": float(prior.std.max()),
            "latent_prior_mean_norm": float(prior.mean.norm()), "latent_prior_n_images": prior.n_images}


def fit_for_existing_run(data_dir: str | Path, run_dir: str | Path) -> dict[str, Any]:
    """Load a finished run and its dataset (with the split and ``skill_by_stage`` its VAE stage
    used) and fit its prior.

    Raises:
        CheckpointError: the run does not load, or was trained on other data.
    """
    from diffskill_ros.data.dataset import DemoDataset
    info = read_checkpoint_info(run_dir)
    by_stage_cfg = info.get("extra", {}).get("train_config_by_stage", {})
    tc = by_stage_cfg.get("vae") or info.get("extra", {}).get("train_config") or {}
    ds = DemoDataset.load(data_dir, tc.get("val_fraction", 0.1), tc.get("split_seed", 42), tc.get("max_trajectories"),
                          skill_by_stage=dict(tc.get("skill_by_stage") or []) or None)
    data = PreparedData.from_dataset(ds)
    models = load_skill_models(run_dir, parts=("vae",), expected_manifest_digest=ds.manifest_digest)
    if models.normalization != data.norm:
        raise CheckpointError(f"{run_dir}: normalisation differs from the data's (another split or skill_by_stage?)")
    return fit_run_latent_prior(models, data, run_dir)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.train.latent_prior",
                                 description="Fit a run's latent prior (the training images' latent mean and std "
                                             "per dimension, latent_prior.json) for planning with "
                                             "--latent-prior data.")
    ap.add_argument("--data", required=True, nargs="+", metavar="DATA",
                    help="dataset directory (or directories) the run was trained on")
    ap.add_argument("--models", required=True, help="training run directory")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(max(1, a.threads))
    try:
        figures = fit_for_existing_run(a.data[0] if len(a.data) == 1 else a.data, a.models)
    except (OSError, ValueError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
