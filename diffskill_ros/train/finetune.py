"""Fine-tune skill policies on new demonstrations (DAgger-style); every other part is kept.

A skill policy trained on demonstrations starts, at run time, where the previous *policy* left
the dough, not where a demonstration did (LiftSpread's rolling pin adds ~0.2 normalized
improvement after a demonstrated spatula but 0.06 after the spatula policy; docs/RESULTS.md
session 30). ``generate --after SKILL --after-policy MODELS --tools TOOL`` makes TOOL's
demonstrations from those states (policy chains); this module trains MODELS' TOOL policy on them:

* the VAE, the feasibility and reward heads, the other tools' policies and BC are copied as they
  are, so the planner's plans do not change (``evaluate --reuse-plans`` pairs the runs);
* the new demos are normalised with the models' own normalisation (the policy's inputs keep
  their scale);
* each policy member keeps the weights of its best epoch on held-out new demos, the starting
  weights (epoch 0) included, so the fine-tune never ends worse on them than it began.

::

    python -m diffskill_ros.train.finetune --init models/LiftSpread --data data/LS_pc32 \\
        --tools rolling_pin --out runs/LS32_ft

The output is a run directory like ``train``'s (``checkpoint.json``, safetensors parts,
``metrics.json``, ``log.csv``, ``loss_curves.png``), loadable wherever a run or bundle is and
exportable with ``python -m diffskill_ros.models.export``.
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

_VAL_N = 512


@dataclass(frozen=True)
class FinetuneConfig:
    """Settings of a policy fine-tune (None = the starting models' skills-stage setting).

    Args:
        init: run directory or bundle whose models are fine-tuned (read only).
        tools: the tools whose policies are trained; () = every tool with demos in the data.
        epochs: passes; one = (training transitions of the largest tool / batch_size) steps.
        lr: Adam learning rate (lower than training's 1e-3: the policy starts trained).
        batch_size: policy batch per tool (None: the models' training batch).
        hindsight_p: goal relabelling probability (None: the models' training setting).
        goal_recon_p: share of goals replaced by their VAE reconstruction (None: as trained).
        policy_shift: random-shift augmentation, pixels (None: as trained).
        policy_weight_decay: decoupled weight decay on the policies' weights (``train.optim``;
            None: as trained, 0 for runs before the setting existed).
        val_fraction: held-out share of the new demos, by trajectory (they pick each member's epoch).
        split_seed: seed of that split.
        seed: seeds torch and numpy.
        num_threads: torch CPU threads.
        progress: tqdm progress bars.
    """

    init: str
    tools: tuple[str, ...] = ()
    epochs: int = 30
    lr: float = 3e-4
    batch_size: int | None = None
    hindsight_p: float | None = None
    goal_recon_p: float | None = None
    policy_shift: int | None = None
    policy_weight_decay: float | None = None
    val_fraction: float = 0.2
    split_seed: int = 42
    seed: int = 0
    num_threads: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.num_threads < 1 or (self.batch_size is not None and self.batch_size < 1):
            raise ValueError(f"need epochs >= 0, num_threads >= 1, batch_size >= 1; got {self.epochs}, "
                             f"{self.num_threads}, {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1): the held-out demos pick the epoch; got {self.val_fraction}")
        if self.policy_shift is not None and self.policy_shift < 0:
            raise ValueError(f"policy_shift must be >= 0 pixels, got {self.policy_shift}")
        if self.policy_weight_decay is not None:
            from diffskill_ros.train.config import check_weight_decay
            check_weight_decay("policy_weight_decay", self.policy_weight_decay)
        for name in ("hindsight_p", "goal_recon_p"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")

    def resolved(self, trained: dict[str, Any]) -> "FinetuneConfig":
        """This config with every None taken from ``trained`` (the models' skills-stage TrainConfig
        as stored in checkpoint.json; TrainConfig's defaults where it names none)."""
        from diffskill_ros.train.config import TrainConfig
        d = TrainConfig()
        keys = ("batch_size", "hindsight_p", "goal_recon_p", "policy_shift", "policy_weight_decay")
        fill = {k: trained.get(k, getattr(d, k)) for k in keys if getattr(self, k) is None}
        return dataclasses.replace(self, **fill)


def _trained_skills_config(info: dict[str, Any]) -> dict[str, Any]:
    extra = info.get("extra", {}) if isinstance(info.get("extra"), dict) else {}
    by_stage = extra.get("train_config_by_stage", {})
    cfg = by_stage.get("skills") if isinstance(by_stage, dict) else None
    return dict(cfg if isinstance(cfg, dict) else extra.get("train_config", {}) or {})


def finetune_policies(data_dir: str | os.PathLike | Sequence[str | os.PathLike], run_dir: str | os.PathLike,
                      cfg: FinetuneConfig) -> dict[str, Any]:
    """Fine-tune ``cfg.init``'s policies of ``cfg.tools`` on the demos in ``data_dir``; write ``run_dir``.

    ``data_dir`` may be several dataset directories, aggregated as DAgger does (e.g. the policy
    chains of every round so far; :meth:`DemoDataset.load`).

    Returns:
        The run's metrics (also ``run_dir/metrics.json``): the starting models' ones, less the
        fine-tuned tools' policy metrics (measured on data these policies no longer are), plus
        ``finetune/*``: held-out action MSE and done accuracy on the new demos before and after.

    Raises:
        CheckpointError: ``cfg.init`` does not load.
        ValueError: ``run_dir`` is ``cfg.init``; the data is of another task or tool layout; a
            named tool is unknown or has no training or held-out demos in the data.
    """
    from diffskill_ros.data.dataset import DemoDataset
    from diffskill_ros.models.checkpoint import load_skill_models, read_checkpoint_info, save_checkpoint, start_derived_run
    from diffskill_ros.train.logs import CSV_NAME, RunLogger
    from diffskill_ros.train.optim import adam_with_policy_decay
    from diffskill_ros.train.plots import plot_loss_curves
    from diffskill_ros.train.prepared import PreparedData
    from diffskill_ros.train.run import seed_everything
    from diffskill_ros.train.sampling import sample_policy_batch
    from diffskill_ros.train.skills_stage import (_Reconstructions, cache_latents, policy_goals, policy_unit_losses,
                                                  reconstruct)
    from tqdm import tqdm

    init, run = Path(cfg.init), Path(run_dir)
    if run.resolve() == init.resolve():
        raise ValueError(f"--out {run} is --init: the fine-tune writes a new run and leaves its models as they are")
    info = read_checkpoint_info(init)
    cfg = cfg.resolved(_trained_skills_config(info))
    seed_everything(cfg.seed, cfg.num_threads)
    parts = tuple(p for p in ("vae", "skills", "bc") if p in info.get("weights", {}))
    models = load_skill_models(init, parts=parts)
    mc = models.config
    names = list(mc.action_tools)
    unknown = [t for t in cfg.tools if t not in names]
    if unknown:
        raise ValueError(f"unknown tools {unknown}; the models' tools: {names}")
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    ds = DemoDataset.load(dirs, cfg.val_fraction, cfg.split_seed)
    data_dir = " + ".join(map(str, dirs))  # for messages
    if (ds.task, tuple(ds.action_tools)) != (mc.task, tuple(mc.action_tools)) or \
            tuple(tuple(ds.action_slices[t]) for t in ds.action_tools) != tuple(tuple(s) for s in mc.action_slices):
        raise ValueError(f"{data_dir}: task {ds.task!r} with tools {list(ds.action_tools)} is not the models' "
                         f"({mc.task!r}, {list(mc.action_tools)}) or their action layout differs")
    data = PreparedData.from_dataset(ds, norm=models.normalization)
    with_demos = [k for k in range(len(names)) if data.tool_trajs(k, "train").size]
    tools = [names.index(t) for t in cfg.tools] if cfg.tools else with_demos
    for k in tools:
        if not ds.trajectories_of_tool(k, ds.train_idx).size or not ds.trajectories_of_tool(k, ds.val_idx).size:
            raise ValueError(f"{data_dir}: tool {names[k]!r} needs training and held-out demos "
                             f"({ds.trajectories_of_tool(k).size} in all; val_fraction {cfg.val_fraction})")
    recon = None
    if cfg.goal_recon_p > 0:
        zf, zg = cache_latents(models, data)
        recon = _Reconstructions(reconstruct(models, zf), reconstruct(models, zg))
    # the held-out batch depends on the split only, so runs with other training seeds are compared on it
    rng, val_rng = np.random.default_rng([cfg.seed, 11]), np.random.default_rng([cfg.split_seed, 12])

    def batch(k: int, split: str, n: int, r: np.random.Generator):
        pb = sample_policy_batch(data.index, data.tool_trajs(k, split), n, r, cfg.hindsight_p, data.done_orig)
        use = r.random(n) < cfg.goal_recon_p if recon is not None else None
        return pb, policy_goals(data, pb, recon, use)

    val_batches = {k: batch(k, "val", _VAL_N, val_rng) for k in tools}

    @torch.no_grad()
    def held_out() -> tuple[dict[str, float], dict[str, float]]:
        """(per-unit val loss action + done; per-tool ensemble action MSE and done accuracy)."""
        models.eval()
        units, summary = {}, {}
        for k in tools:
            pb, goals = val_batches[k]
            per = policy_unit_losses(models, data, k, pb, goals)
            units.update({u: float(la) + float(ld) for u, (la, ld) in per.items()})
            lo, hi = mc.action_slices[k]
            a, d = models.policies[k](data.frames(pb.frame), goals)
            target = data.actions[torch.from_numpy(pb.frame)][:, lo:hi]
            summary[f"action_mse/{names[k]}"] = float(torch.nn.functional.mse_loss(a, target))
            summary[f"done_acc/{names[k]}"] = float(((d > 0).float() == torch.from_numpy(pb.done)).float().mean())
        return units, summary

    run.mkdir(parents=True, exist_ok=True)
    logger = RunLogger(run, tensorboard=False)
    best, before = held_out()
    before["val_loss"] = sum(best.values())
    logger.log("finetune", 0, "val", {"total": before["val_loss"], **before})
    best_state = copy.deepcopy(models.state_dict())
    params = [p for k in tools for p in models.policies[k].parameters()]
    for p in models.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = adam_with_policy_decay(params, cfg.lr, cfg.policy_weight_decay, params)
    n_tr = max(int(data.index.horizon[data.tool_trajs(k, "train")].sum()) for k in tools)
    steps = max(1, int(np.ceil(n_tr / cfg.batch_size)))
    n_samples, t0 = 0, time.perf_counter()
    try:
        for epoch in range(1, cfg.epochs + 1):
            models.train()
            models.vae.eval()
            total_sum = 0.0
            for _ in tqdm(range(steps), desc=f"finetune {epoch}/{cfg.epochs}", disable=not cfg.progress, leave=False):
                loss = 0.0
                for k in tools:
                    pb, goals = batch(k, "train", cfg.batch_size, rng)
                    per = policy_unit_losses(models, data, k, pb, goals, shift=cfg.policy_shift).values()
                    loss = loss + torch.stack([la + ld for la, ld in per]).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total_sum += float(loss.detach())
                n_samples += len(tools) * cfg.batch_size
            units, summary = held_out()
            logger.log("finetune", epoch, "train", {"total": total_sum / steps})
            logger.log("finetune", epoch, "val", {"total": sum(units.values()), **summary})
            state = models.state_dict()
            for unit, v in units.items():
                if v < best[unit]:
                    best[unit] = v
                    best_state.update({n: t.detach().clone() for n, t in state.items() if n.startswith(unit + ".")})
    finally:
        logger.close()
    wall = time.perf_counter() - t0
    models.load_state_dict(best_state)
    units, after = held_out()
    after["val_loss"] = sum(units.values())

    extra = start_derived_run(init, run)
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    for k in tools:  # measured on the data the old weights were trained on
        for key in [m for m in metrics if m.endswith("/" + names[k]) and m.startswith(("action_mse", "done_acc"))]:
            metrics.pop(key)
    metrics.update({f"finetune/before/{n}": v for n, v in before.items()})
    metrics.update({f"finetune/after/{n}": v for n, v in after.items()})
    metrics.update({"finetune/wall_s": wall, "finetune/samples_per_s": n_samples / max(wall, 1e-9),
                    "finetune/epochs": cfg.epochs, "finetune/tools": [names[k] for k in tools],
                    "finetune/n_train": int(sum(data.tool_trajs(k, "train").size for k in tools)),
                    "finetune/n_val": int(sum(data.tool_trajs(k, "val").size for k in tools)),
                    "finetune/data_manifest_sha256": ds.manifest_digest})
    history = list(extra.get("finetunes", []))
    history.append({"init": str(init), "init_weights": info.get("weights", {}), "data": str(dirs[0]) if len(dirs) == 1 else [str(d) for d in dirs],
                    "data_manifest_sha256": ds.manifest_digest,
                    "data_manifest_sha256s": list(ds.manifest_digests), "config": dataclasses.asdict(cfg),
                    "tools": [names[k] for k in tools]})
    extra.update({"finetunes": history, "metrics": metrics})
    # The dataset digest stays the starting models': their VAE and heads were trained on it.
    save_checkpoint(run, models, ["skills"], info["dataset_manifest_sha256"], extra=extra)
    from diffskill_ros.data.trajectory import atomic_write_bytes
    text = json.dumps(metrics, indent=1, sort_keys=True).encode()
    atomic_write_bytes(run / "metrics.json", lambda f: f.write(text))
    plot_loss_curves(run / CSV_NAME, run / "loss_curves.png")
    return metrics


def build_parser() -> argparse.ArgumentParser:
    d = FinetuneConfig(init="")
    p = argparse.ArgumentParser(
        prog="python -m diffskill_ros.train.finetune",
        description="Fine-tune a run's or bundle's skill policies on new demonstrations (DAgger-style: e.g. the "
                    "policy chains of generate --after-policy), keeping the VAE, feasibility, reward, the other "
                    "policies and BC as they are (the plans do not change). Each policy member keeps its best "
                    "epoch on the held-out new demos, the starting weights included.")
    p.add_argument("--init", required=True, metavar="MODELS", help="run directory or bundle to start from (read only)")
    p.add_argument("--data", required=True, nargs="+", metavar="DATA",
                   help="dataset directory of the new demos (same task and tools); several are aggregated "
                        "(DAgger: e.g. every round's policy chains)")
    p.add_argument("--out", required=True, help="run directory to write (not --init)")
    p.add_argument("--tools", nargs="+", default=(), help="tools whose policies to train (default: every tool with demos)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--batch-size", type=int, default=None, help="policy batch (default: as the models were trained)")
    p.add_argument("--hindsight-p", type=float, default=None, help="goal relabelling probability (default: as trained)")
    p.add_argument("--policy-shift", type=int, default=None, metavar="PX",
                   help="random-shift augmentation of the policies' training images, pixels (default: as trained)")
    p.add_argument("--goal-recon-p", type=float, default=None,
                   help="share of training goals replaced by their VAE reconstruction (default: as trained)")
    p.add_argument("--policy-weight-decay", type=float, default=None,
                   help="decoupled (AdamW) weight decay on the policies' conv and linear weights (default: as trained)")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction,
                   help=f"held-out share of the new demos, by trajectory (default {d.val_fraction})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed (default {d.seed})")
    p.add_argument("--threads", type=int, default=d.num_threads, help=f"torch CPU threads (default {d.num_threads})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; prints the run's fine-tune metrics as JSON (exit 2 on bad input)."""
    a = build_parser().parse_args(argv)
    from diffskill_ros.models.checkpoint import derived_run_cli

    def job() -> dict[str, Any]:
        cfg = FinetuneConfig(init=a.init, tools=tuple(a.tools), epochs=a.epochs, lr=a.lr, batch_size=a.batch_size,
                             hindsight_p=a.hindsight_p, policy_shift=a.policy_shift, goal_recon_p=a.goal_recon_p,
                             policy_weight_decay=a.policy_weight_decay, val_fraction=a.val_fraction, seed=a.seed,
                             num_threads=a.threads, progress=not a.no_progress)
        return {k: v for k, v in finetune_policies(a.data, a.out, cfg).items() if k.startswith("finetune/")}
    return derived_run_cli(job)


if __name__ == "__main__":
    sys.exit(main())
