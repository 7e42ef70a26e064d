"""Run a training job: load data, run the requested stages, checkpoint, report metrics and figures."""

from __future__ import annotations

import dataclasses
import json
import os
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffskill_ros.config import from_dict
from diffskill_ros.data.dataset import DemoDataset
from diffskill_ros.models.checkpoint import (CHECKPOINT_JSON, CheckpointError, load_skill_models, read_checkpoint_info,
                                             save_checkpoint)
from diffskill_ros.models.heads import HeadConfig
from diffskill_ros.models.policy import PolicyConfig
from diffskill_ros.models.skill_set import SkillModels, SkillModelsConfig
from diffskill_ros.models.vae import VAEConfig
from diffskill_ros.train.bc_stage import train_bc
from diffskill_ros.train.config import TrainConfig
from diffskill_ros.train.latent_prior import fit_run_latent_prior
from diffskill_ros.train.logs import CSV_NAME, RunLogger
from diffskill_ros.train.plots import plot_loss_curves, plot_vae_grid
from diffskill_ros.train.prepared import PreparedData
from diffskill_ros.train.skills_stage import train_skills
from diffskill_ros.train.vae_stage import train_vae

METRICS_JSON = "metrics.json"


def seed_everything(seed: int, num_threads: int) -> None:
    """Seed python, numpy and torch and fix the thread count (CPU kernels are then deterministic;
    ``torch.use_deterministic_algorithms`` is not called: it imports the compiler stack, ~2 s)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(num_threads)


def model_config_for(ds: DemoDataset, cfg: TrainConfig) -> SkillModelsConfig:
    """Architecture for a dataset: its tools and action layout, image size, configured head/policy sizes."""
    size = int(ds.rgb.shape[1])
    vae = VAEConfig(image_size=size, beta=cfg.vae_beta)
    return SkillModelsConfig(
        task=ds.task, action_tools=ds.action_tools,
        action_slices=tuple(ds.action_slices[t] for t in ds.action_tools), vae=vae,
        head=HeadConfig(latent_dim=vae.latent_dim, hidden=tuple(cfg.head_hidden)),
        policy=PolicyConfig(action_dim=1, image_size=size, conv_strides=tuple(cfg.policy_strides)),
        policy_ensemble=cfg.policy_ensemble, feasibility_ensemble=cfg.feasibility_ensemble)


def warm_start_vae(models: SkillModels, source: str | os.PathLike) -> dict[str, Any]:
    """Load ``source``'s VAE weights into ``models.vae`` (``TrainConfig.vae_init``).

    Returns:
        {'vae_init', 'vae_init_sha256'}: the source and its VAE weights' SHA-256 (for metrics.json).

    Raises:
        CheckpointError: ``source`` has no valid VAE (missing, corrupt, wrong SHA-256 or shapes), or
            its architecture differs from this run's (the KL weight, a training setting, may differ).
    """
    src = load_skill_models(source, parts=("vae",))
    arch = src.config.vae
    if dataclasses.replace(arch, beta=models.config.vae.beta) != models.config.vae:
        raise CheckpointError(f"{source}: its VAE architecture {arch} is not this run's {models.config.vae}")
    models.vae.load_state_dict(src.vae.state_dict())
    return {"vae_init": str(source), "vae_init_sha256": read_checkpoint_info(source)["weights"]["vae"]}


def _stored_vae_beta(run: Path) -> float | None:
    """The VAE KL weight in the run's checkpoint.json (None if it names none; a corrupt file raises
    :class:`CheckpointError`, as loading it would)."""
    try:
        return float(read_checkpoint_info(run)["config"]["vae"]["beta"])
    except (KeyError, TypeError, ValueError):
        return None


def _with_stored_skill_shapes(run: Path, mcfg: SkillModelsConfig) -> SkillModelsConfig:
    """``mcfg`` with the head and policy architecture and the member counts of the run's
    checkpoint.json (``mcfg``'s own where it names none or does not parse): what only the skills
    stage shapes, so a continuation loads the stored VAE whatever the skills are retrained as,
    and a 'bc' continuation keeps the skills it has."""
    try:
        stored = from_dict(SkillModelsConfig, read_checkpoint_info(run)["config"])
    except (KeyError, TypeError, ValueError, AttributeError):
        return mcfg
    return dataclasses.replace(mcfg, head=stored.head, policy=stored.policy, policy_ensemble=stored.policy_ensemble,
                               feasibility_ensemble=stored.feasibility_ensemble)


def _stage_configs(run: Path) -> dict[str, Any]:
    """``extra.train_config_by_stage`` of the run's checkpoint.json ({} if none or unreadable)."""
    try:
        doc = json.loads((run / CHECKPOINT_JSON).read_text())
        return dict(doc.get("extra", {}).get("train_config_by_stage", {}))
    except (OSError, ValueError, AttributeError):
        return {}


def train_run(data_dir: str | os.PathLike | Sequence[str | os.PathLike], run_dir: str | os.PathLike,
              cfg: TrainConfig) -> dict[str, Any]:
    """Train the stages ``cfg`` asks for and write everything into ``run_dir``.

    ``data_dir`` may be several dataset directories of one task, trained on as one dataset (a
    continued run then expects the same directories: their manifests' joint digest).

    Stages 'skills' and 'bc' alone continue a run directory whose VAE (and config, data) match.

    Returns:
        Held-out metrics and per-stage wall time / throughput (also in ``run_dir/metrics.json``).

    Raises:
        CheckpointError: 'skills' without a matching trained VAE in ``run_dir``.
    """
    seed_everything(cfg.seed, cfg.num_threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    ds = DemoDataset.load(data_dir, cfg.val_fraction, cfg.split_seed, cfg.max_trajectories,
                          skill_by_stage=dict(cfg.skill_by_stage))
    data = PreparedData.from_dataset(ds)
    mcfg = model_config_for(ds, cfg)
    stages = cfg.stages()
    metrics: dict[str, Any] = {}
    if "vae" not in stages and (run / CHECKPOINT_JSON).exists():
        # The KL weight only shapes VAE training: a continued run keeps the one its VAE had.
        beta = _stored_vae_beta(run)
        if beta is not None:
            mcfg = dataclasses.replace(mcfg, vae=dataclasses.replace(mcfg.vae, beta=beta))
        parts = ("vae",) if "skills" in stages else ()
        # Head and policy shapes and the member count only shape the skills stage: retraining
        # skills may change them (the VAE is loaded under the stored ones), 'bc' keeps them.
        stored = _with_stored_skill_shapes(run, mcfg)
        models = load_skill_models(run, parts=parts, expected_manifest_digest=ds.manifest_digest,
                                   expected_config=stored)
        if "skills" in stages and stored != mcfg:
            fresh = SkillModels(mcfg, models.normalization)
            fresh.vae.load_state_dict(models.vae.state_dict())
            fresh.latent_prior, fresh.latent_prior_error = models.latent_prior, models.latent_prior_error
            models = fresh
        elif "skills" not in stages:
            mcfg = stored
        if models.normalization != data.norm:
            raise CheckpointError(f"{run / CHECKPOINT_JSON}: normalisation differs from the data's (other split?)")
        models.train()
        if (run / METRICS_JSON).exists():
            metrics.update(json.loads((run / METRICS_JSON).read_text()))
    elif "skills" in stages and "vae" not in stages:
        raise CheckpointError(f"{run / CHECKPOINT_JSON} not found: run --stage vae first (or --stage all)")
    else:
        models = SkillModels(mcfg, data.norm)
    if cfg.vae_init is not None:
        metrics.update(warm_start_vae(models, cfg.vae_init))
    metrics.update({"task": ds.task, "n_trajectories": ds.n_traj, "n_train": int(ds.train_idx.size),
                    "n_val": int(ds.val_idx.size), "n_frames": int(ds.rgb.shape[0]),
                    "dataset_manifest_sha256": ds.manifest_digest})
    logger = RunLogger(run, tensorboard=cfg.tensorboard)
    try:
        for stage in stages:
            fn = {"vae": train_vae, "skills": train_skills, "bc": train_bc}[stage]
            target = models.vae if stage == "vae" else models
            metrics.update(fn(target, data, cfg, logger))
            # Each stage's own settings (a run continued stage by stage keeps them all).
            by_stage = _stage_configs(run)
            by_stage[stage] = dataclasses.asdict(cfg)
            save_checkpoint(run, models, [stage], ds.manifest_digest,
                            extra={"train_config": dataclasses.asdict(cfg), "train_config_by_stage": by_stage,
                                   "metrics": metrics})
            if stage == "vae":  # where the training images lie in latent space (planner latent_prior='data')
                metrics.update(fit_run_latent_prior(models, data, run))
            (run / METRICS_JSON).write_text(json.dumps(metrics, indent=1, sort_keys=True))
    finally:
        logger.close()
    plot_loss_curves(run / CSV_NAME, run / "loss_curves.png")
    val = ds.frames_of(data.split_trajs("val"))
    pick = val[np.linspace(0, val.size - 1, min(8, val.size)).astype(int)]
    plot_vae_grid(models, data.frames(pick), run / "vae_grid.png", seed=cfg.seed)
    metrics["checkpoint_bytes"] = sum(p.stat().st_size for p in run.glob("*.safetensors"))
    (run / METRICS_JSON).write_text(json.dumps(metrics, indent=1, sort_keys=True))
    return metrics
