"""Convolutional VAE on 64 x 64 RGB-D observations (reference section 4, ``CNNVAE``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from diffskill_ros.models.mlp import check_positive, mlp


@dataclass(frozen=True)
class VAEConfig:
    """VAE architecture and loss.

    Args:
        image_size: H = W of the input, pixels (64; must be a multiple of 16).
        in_channels: 4 (normalised r, g, b, depth; see :mod:`diffskill_ros.data.normalize`).
        latent_dim: dimz (reference 8).
        enc_channels: encoder conv channels, kernel 4, stride 2, no padding (reference 32-64-128-256,
            64 px -> 2 x 2 x 256 = 1024 features).
        enc_hidden: hidden sizes of the MLP from the conv features to (mu, log sigma^2); empty =
            linear heads, as the reference.
        dec_channels: decoder channels, starting at (image_size / 16)^2, each transposed conv
            (kernel 4, stride 2, padding 1) doubles the size; the last one outputs in_channels.
            Smaller than the reference's 1024-channel 1 x 1 start (3.4 M parameters) so that a
            task's checkpoints stay under 10 MB.
        beta: KL weight (reference 1).
    """

    image_size: int = 64
    in_channels: int = 4
    latent_dim: int = 8
    enc_channels: tuple[int, ...] = (32, 64, 128, 256)
    enc_hidden: tuple[int, ...] = ()
    dec_channels: tuple[int, ...] = (128, 64, 32, 16)
    beta: float = 1.0

    def __post_init__(self) -> None:
        check_positive("latent_dim", self.latent_dim)
        check_positive("enc_channels", self.enc_channels)
        check_positive("dec_channels", self.dec_channels)
        if self.enc_hidden:
            check_positive("enc_hidden", self.enc_hidden)
        if len(self.dec_channels) != 4 or self.image_size % 16:
            raise ValueError(f"need 4 dec_channels and image_size % 16 == 0, got {self.dec_channels}, {self.image_size}")
        if self.image_size < 64 and len(self.enc_channels) == 4:
            raise ValueError(f"image_size {self.image_size} too small for 4 stride-2 kernel-4 convs")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")


class RGBDVAE(nn.Module):
    """VAE: obs (B, 4, H, W) in [0, 1] -> z (B, dimz) -> reconstruction (B, 4, H, W).

    RGB channels of the reconstruction go through a sigmoid, depth is linear.
    """

    def __init__(self, config: VAEConfig) -> None:
        super().__init__()
        self.config = c = config
        convs: list[nn.Module] = []
        ch, size = c.in_channels, c.image_size
        for out in c.enc_channels:
            convs += [nn.Conv2d(ch, out, 4, 2), nn.ReLU()]
            ch, size = out, (size - 4) // 2 + 1
        self.encoder = nn.Sequential(*convs, nn.Flatten())
        self.enc_features = ch * size * size
        self.to_stats = mlp(self.enc_features, c.enc_hidden, 2 * c.latent_dim)
        self.start = c.image_size // 16
        self.from_z = nn.Sequential(nn.Linear(c.latent_dim, c.dec_channels[0] * self.start**2), nn.ReLU())
        deconvs: list[nn.Module] = []
        chans = list(c.dec_channels) + [c.in_channels]
        for a, b in zip(chans[:-1], chans[1:]):
            deconvs += [nn.ConvTranspose2d(a, b, 4, 2, 1), nn.ReLU()]
        self.decoder = nn.Sequential(*deconvs[:-1])

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 4, H, W) -> (mu (B, dimz), logvar (B, dimz))."""
        mu, logvar = self.to_stats(self.encoder(x)).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 10.0)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, dimz) -> reconstruction (B, 4, H, W): sigmoid RGB, linear depth."""
        h = self.from_z(z).view(-1, self.config.dec_channels[0], self.start, self.start)
        out = self.decoder(h)
        return torch.cat([torch.sigmoid(out[:, :3]), out[:, 3:]], dim=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised pass: x (B, 4, H, W) -> (recon (B, 4, H, W), mu, logvar)."""
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        return self.decode(z), mu, logvar

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Reference loss: sum of squared errors / B + beta * KL / B.

        Returns:
            (loss, {'recon': per-pixel-channel MSE, 'kl': KL per sample}).
        """
        recon, mu, logvar = self(x)
        b = x.shape[0]
        sse = F.mse_loss(recon, x, reduction="sum") / b
        kl = -0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp()) / b
        return sse + self.config.beta * kl, {"recon_mse": float(sse.detach()) / x[0].numel(), "kl": float(kl.detach())}
