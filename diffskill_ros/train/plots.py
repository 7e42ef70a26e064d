"""End-of-run figures: loss curves and a grid of VAE reconstructions and samples."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from diffskill_ros.models.skill_set import SkillModels  # noqa: E402
from diffskill_ros.train.logs import read_log  # noqa: E402


def plot_loss_curves(log_csv: str | os.PathLike, out_png: str | os.PathLike) -> None:
    """One panel per stage: train and val total loss per epoch (log scale when positive)."""
    rows = read_log(log_csv)
    curves: dict[str, dict[str, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["name"] in ("loss", "total"):
            curves[r["stage"]][r["split"]].append((int(r["epoch"]), float(r["value"])))
    stages = [s for s in ("vae", "skills", "bc", "finetune") if s in curves]
    fig, axes = plt.subplots(1, max(len(stages), 1), figsize=(4.5 * max(len(stages), 1), 3.4), squeeze=False)
    for ax, stage in zip(axes[0], stages):
        for split, pts in sorted(curves[stage].items()):
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=split, marker=".")
        ax.set_title(stage)
        ax.set_xlabel("epoch")
        ax.set_ylabel("loss")
        if all(p[1] > 0 for pts in curves[stage].values() for p in pts):
            ax.set_yscale("log")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


@torch.no_grad()
def plot_vae_grid(models: SkillModels, images: torch.Tensor, out_png: str | os.PathLike, n_samples: int = 8,
                  seed: int = 0) -> None:
    """Rows: input RGB, reconstruction RGB, input depth, reconstruction depth, sampled RGB, sampled depth.

    Args:
        models: trained models (VAE used).
        images: (n, 4, H, W) normalised held-out observations.
        out_png: output path.
        n_samples: columns of prior samples z ~ N(0, I).
        seed: sampling seed.
    """
    models.eval()
    recon = models.decode(models.encode(images))
    z = torch.randn((n_samples, models.config.vae.latent_dim), generator=torch.Generator().manual_seed(seed))
    samples = models.decode(z)
    n = max(images.shape[0], n_samples)
    fig, axes = plt.subplots(6, n, figsize=(1.2 * n, 7.4), squeeze=False)
    rows = [(images, "rgb", "input"), (recon, "rgb", "recon"), (images, "d", "input depth"),
            (recon, "d", "recon depth"), (samples, "rgb", "sample"), (samples, "d", "sample depth")]
    for r, (x, kind, title) in enumerate(rows):
        for c in range(n):
            ax = axes[r][c]
            ax.axis("off")
            if c >= x.shape[0]:
                continue
            a = x[c].clamp(0, 1).numpy()
            ax.imshow(np.moveaxis(a[:3], 0, -1) if kind == "rgb" else a[3], cmap=None if kind == "rgb" else "viridis",
                      vmin=0, vmax=1)
            if c == 0:
                ax.set_title(title, fontsize=8, loc="left")
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
