"""Training-time image augmentation of the policies' (observation, goal) pairs.

Random shift (not in the reference): every sample's images are padded by ``pad`` pixels with
their edge values and cropped back at a uniformly drawn integer offset in [-pad, pad]^2. The
observation and its goal move together, so what a policy must read off the pair (where the
dough is against its goal, the tool against the dough) is unchanged, while the absolute pixel
position it could memorise is not. Measured on LiftSpread (docs/RESULTS.md, session 27) at 4
pixels: it narrows the rolling pin's train / held-out action MSE gap but does not improve the pin
in closed loop, and it breaks the spatula, whose goal is a place fixed in the camera's frame (its
lift reached NI 0.5 on 4 of 20 test episodes instead of 18). Off by default.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch.nn import functional as F


def random_shift(images: Sequence[torch.Tensor], pad: int, generator: torch.Generator | None = None
                 ) -> list[torch.Tensor]:
    """Shift each sample of several image batches by one random offset shared across the batches.

    Args:
        images: tensors (B, C_i, H, W) with the same B, H, W (e.g. observations and goals).
        pad: largest shift in pixels per axis (0 returns the inputs unchanged).
        generator: torch RNG of the offsets (None: the global one).

    Returns:
        The shifted tensors, same shapes and dtypes: out[b, :, y, x] = in[b, :, clamp(y + dy_b),
        clamp(x + dx_b)] with dy_b, dx_b uniform in {-pad, ..., pad}.
    """
    if pad < 0:
        raise ValueError(f"shift pad must be >= 0, got {pad}")
    if pad == 0 or not images:
        return list(images)
    B, _, H, W = images[0].shape
    for t in images:
        if t.dim() != 4 or t.shape[0] != B or t.shape[2:] != (H, W):
            raise ValueError(f"images must share (B, H, W) = {(B, H, W)}; got {tuple(t.shape)}")
    off = torch.randint(0, 2 * pad + 1, (2, B), generator=generator)
    Wp = W + 2 * pad
    # Flat index into the padded (H + 2 pad) x Wp image of each output pixel: one gather for all
    # channels of all batches (advanced indexing with broadcast (b, c, y, x) indices was ~8x slower).
    rows = off[0][:, None] + torch.arange(H)                              # (B, H)
    cols = off[1][:, None] + torch.arange(W)                              # (B, W)
    flat = (rows[:, :, None] * Wp + cols[:, None, :]).reshape(B, 1, H * W)
    sizes = [t.shape[1] for t in images]
    stacked = torch.cat([t.float() for t in images], dim=1)
    padded = F.pad(stacked, (pad, pad, pad, pad), mode="replicate").reshape(B, sum(sizes), -1)
    out = torch.gather(padded, 2, flat.expand(B, sum(sizes), H * W)).reshape(B, sum(sizes), H, W)
    return [o.to(t.dtype) for o, t in zip(torch.split(out, sizes, dim=1), images)]
