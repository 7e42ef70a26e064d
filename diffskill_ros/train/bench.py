"""Training benchmark on a synthetic dataset: wall time and samples/s per stage."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from diffskill_ros.data.synthetic import make_synthetic_dataset
from diffskill_ros.train.config import TrainConfig


def bench_train(n_configs: int = 20, horizon: int = 50, tools: tuple[str, ...] = ("rolling_pin", "spatula"),
                vae_epochs: int = 2, skill_epochs: int = 2, bc_epochs: int = 1, num_threads: int = 1,
                seed: int = 0, workdir: str | None = None, full_epochs: dict[str, int] | None = None) -> dict[str, Any]:
    """Time each training stage on a synthetic dataset.

    Args:
        n_configs: configurations (each demonstrated by every tool: n_configs * len(tools) demos).
        horizon: action steps T per demo.
        tools: synthetic tools.
        vae_epochs, skill_epochs, bc_epochs: epochs timed per stage.
        num_threads: torch threads.
        seed: seed.
        workdir: where to put data and run (a temp dir by default, removed afterwards).
        full_epochs: epochs of a complete training per stage (default: :class:`TrainConfig`'s), used
            to extrapolate ``projected_full_training_s``.

    Returns:
        ``{"dataset": {...}, "stages": {stage: {"wall_s", "samples_per_s", "epochs", "s_per_epoch"}},
        "projected_full_training_s", "policy_shift_ms_per_batch", "finetune": one epoch of
        ``train.finetune`` on the rolling pin's demos of a second synthetic set ({"wall_s",
        "samples_per_s"}), "metrics": held-out metrics}``.
    """
    from diffskill_ros.train.finetune import FinetuneConfig, finetune_policies
    from diffskill_ros.train.run import train_run

    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    root = Path(tmp.name if tmp else workdir)
    try:
        t0 = time.perf_counter()
        make_synthetic_dataset(root / "data", n_configs, T=horizon, tools=tools, seed=seed)
        gen_s = time.perf_counter() - t0
        cfg = TrainConfig(stage="all", seed=seed, vae_epochs=vae_epochs, skill_epochs=skill_epochs,
                          bc_epochs=bc_epochs, num_threads=num_threads, tensorboard=False, progress=False)
        t0 = time.perf_counter()
        m = train_run(root / "data", root / "run", cfg)
        total = time.perf_counter() - t0
        make_synthetic_dataset(root / "new", max(n_configs // 2, 5), T=horizon, tools=tools, seed=seed + 1)
        ft = finetune_policies(root / "new", root / "ft", FinetuneConfig(
            init=str(root / "run"), tools=(tools[0],), epochs=1, num_threads=num_threads, seed=seed, progress=False))
    finally:
        if tmp:
            tmp.cleanup()
    d = TrainConfig()
    full = full_epochs or {"vae": d.vae_epochs, "skills": d.skill_epochs, "bc": d.bc_epochs}
    stages = {}
    for st, ep in (("vae", vae_epochs), ("skills", skill_epochs), ("bc", bc_epochs)):
        wall = m.get(f"{st}_wall_s", 0.0)
        stages[st] = {"wall_s": wall, "samples_per_s": m.get(f"{st}_samples_per_s", 0.0), "epochs": ep,
                      "s_per_epoch": wall / ep if ep else 0.0}
    projected = sum(stages[s]["s_per_epoch"] * full[s] for s in stages)
    return {"dataset": {"n_configs": n_configs, "tools": list(tools), "horizon": horizon,
                        "n_trajectories": m["n_trajectories"], "n_frames": m["n_frames"], "generate_s": gen_s},
            "num_threads": num_threads, "stages": stages, "total_wall_s": total,
            "projected_full_training_s": projected, "full_epochs": full,
            "policy_shift_ms_per_batch": bench_random_shift(batch=TrainConfig().batch_size),
            "finetune": {"wall_s": ft["finetune/wall_s"], "samples_per_s": ft["finetune/samples_per_s"],
                         "tools": ft["finetune/tools"]},
            "metrics": {k: v for k, v in m.items() if isinstance(v, float) and not k.endswith(("_wall_s", "_per_s"))}}


def bench_random_shift(batch: int = 128, image_size: int = 64, pad: int = 4, repeats: int = 20) -> float:
    """Milliseconds per ``train.augment.random_shift`` of one policy batch (observations and goals,
    (batch, 4, H, W) each; best of ``repeats``): what ``--policy-shift`` adds to a policy step."""
    import torch

    from diffskill_ros.train.augment import random_shift

    gen = torch.Generator().manual_seed(0)
    obs, goal = torch.rand(batch, 4, image_size, image_size, generator=gen), torch.rand(
        batch, 4, image_size, image_size, generator=gen)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        random_shift([obs, goal], pad, gen)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3
