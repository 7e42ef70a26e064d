"""Where the data lies in the VAE's latent space: a per-dimension Gaussian fitted to it.

The planner draws its subgoal seeds from N(0, I) and keeps them in the ball ||z||^2 <= M
(reference section 5), which assumes that the encoder's means fill the prior. A VAE trained with a
KL weight below 1 (``train --vae-beta``) does not: over CutRearrange's training images, the median
||z||^2 is 10 at beta 0.1 and 21 at beta 0.02, against M = 8; at beta 1 it is 0.9, with a std
below 0.14 in 7 of 8 dimensions (docs/RESULTS.md, session 21). Most of what the planner may then choose
is a latent of no image, where the heads extrapolate.

A :class:`LatentPrior` is the mean and standard deviation, per dimension, of the encoder means of
the training images. With ``PlannerConfig.latent_prior = 'data'`` the planner optimises
u = (z - mean) / std instead of z: seeds u ~ N(0, I), the ball on u. For a VAE that does fill its
prior (mean 0, std 1) that is the reference's planner.

It lives beside the checkpoint, in ``latent_prior.json``, with the SHA-256 of the VAE weights it
was fitted with; the VAE stage writes it, and ``python -m diffskill_ros.train.latent_prior`` fits
it for a run trained before it existed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import torch

from diffskill_ros.data.trajectory import atomic_write_bytes

LATENT_PRIOR_JSON = "latent_prior.json"
LATENT_PRIOR_FORMAT = "diffskill_ros.latent_prior"
#: a dimension the data (nearly) never varies keeps this spread, so u stays well scaled
MIN_STD = 1e-3


@dataclass(frozen=True)
class LatentPrior:
    """Per-dimension Gaussian over the VAE's latent means.

    Args:
        mean: (D,) float32, the data's mean latent.
        std: (D,) float32, > 0, its standard deviation per dimension (at least :data:`MIN_STD`).
        n_images: how many images it was fitted on.
    """

    mean: torch.Tensor
    std: torch.Tensor
    n_images: int = 0

    def __post_init__(self) -> None:
        m, s = self.mean, self.std
        if m.ndim != 1 or s.shape != m.shape:
            raise ValueError(f"mean and std must be (D,) of one shape, got {tuple(m.shape)} and {tuple(s.shape)}")
        if not (bool(torch.isfinite(m).all()) and bool(torch.isfinite(s).all()) and bool((s > 0).all())):
            raise ValueError("mean must be finite and std finite and > 0")

    @property
    def dim(self) -> int:
        """D."""
        return int(self.mean.shape[0])

    def to_latent(self, u: torch.Tensor) -> torch.Tensor:
        """Whitened u (..., D) -> latent z = mean + std * u (..., D)."""
        return self.mean.to(u.dtype) + self.std.to(u.dtype) * u

    def to_whitened(self, z: torch.Tensor) -> torch.Tensor:
        """Latent z (..., D) -> u = (z - mean) / std (..., D)."""
        return (z - self.mean.to(z.dtype)) / self.std.to(z.dtype)

    def to_dict(self) -> dict:
        """JSON-ready (format, n_images, mean, std)."""
        return {"format": LATENT_PRIOR_FORMAT, "n_images": int(self.n_images),
                "mean": [float(x) for x in self.mean], "std": [float(x) for x in self.std]}


@torch.no_grad()
def fit_latent_prior(encode: Callable[[torch.Tensor], torch.Tensor], batches: Iterable[torch.Tensor]) -> LatentPrior:
    """Fit a :class:`LatentPrior` to the latent means of images.

    Args:
        encode: images (B, 4, H, W) -> latent means (B, D) (e.g. ``SkillModels.encode``).
        batches: image batches (B, 4, H, W), normalised as the VAE's inputs.

    Raises:
        ValueError: fewer than 2 images, or non-finite latents.
    """
    mus = [encode(x).detach().double() for x in batches]
    mu = torch.cat(mus) if mus else torch.empty(0, 0, dtype=torch.float64)
    if mu.shape[0] < 2:
        raise ValueError(f"a latent prior needs >= 2 images, got {mu.shape[0]}")
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("the encoder returned non-finite latents")
    return LatentPrior(mu.mean(0).float(), mu.std(0).clamp_min(MIN_STD).float(), int(mu.shape[0]))


def save_latent_prior(run_dir: str | os.PathLike, prior: LatentPrior, vae_sha256: str) -> Path:
    """Write ``latent_prior.json`` atomically, tied to the VAE weights' SHA-256; returns its path."""
    path = Path(run_dir) / LATENT_PRIOR_JSON
    doc = {**prior.to_dict(), "vae_sha256": vae_sha256}
    atomic_write_bytes(path, lambda f: f.write(json.dumps(doc, indent=1).encode()))
    return path


def load_latent_prior(run_dir: str | os.PathLike, vae_sha256: str | None, latent_dim: int) -> LatentPrior:
    """Read a run's ``latent_prior.json`` and check it belongs to its VAE.

    Args:
        run_dir: the run directory.
        vae_sha256: the SHA-256 of the run's VAE weights (``checkpoint.json``).
        latent_dim: D of the VAE.

    Raises:
        FileNotFoundError: no such file (the run predates it: fit one with
            ``python -m diffskill_ros.train.latent_prior``).
        ValueError: unreadable, malformed, or fitted with other VAE weights; the message names the file.
    """
    path = Path(run_dir) / LATENT_PRIOR_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: fit it with python -m diffskill_ros.train.latent_prior "
                                f"--data DATA --models {run_dir}")
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != LATENT_PRIOR_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, not {LATENT_PRIOR_FORMAT!r}")
        mean, std = (torch.tensor([float(x) for x in doc[k]], dtype=torch.float32) for k in ("mean", "std"))
        prior = LatentPrior(mean, std, int(doc.get("n_images", 0)))
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ValueError(f"{path}: not a latent prior ({exc})") from None
    if prior.dim != latent_dim:
        raise ValueError(f"{path}: {prior.dim} dimensions, the VAE has {latent_dim}")
    if vae_sha256 is None or doc.get("vae_sha256") != vae_sha256:
        raise ValueError(f"{path} was fitted with other VAE weights than the run's (retrained since?): refit it "
                         f"with python -m diffskill_ros.train.latent_prior --data DATA --models {run_dir}")
    return prior


def standard_prior(latent_dim: int) -> LatentPrior:
    """N(0, I): the reference's planning space (u = z)."""
    return LatentPrior(torch.zeros(latent_dim), torch.ones(latent_dim), 0)

