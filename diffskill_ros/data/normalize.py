"""Observation and reward normalisation shared by training, the planner and the policy node.

RGB-D tensor layout everywhere in the models: float32 (..., 4, H, W), channels (r, g, b, d):

* RGB: uint8 / 255 -> [0, 1].
* Depth: metric depth d (metres) -> (d - near) / (far - near), clipped to [0, 1]. **NaN (no
  return) maps to 1.0**, i.e. the far bound: "nothing there" looks like "very far". ``near`` and
  ``far`` are fitted once on the training set (min / max finite depth) and saved with the
  checkpoint, so run-time observations are normalised exactly as the training data were.

Rewards: the reward predictor learns the standardised target (-emd - mean) / std and reports
values back in Sinkhorn units through :meth:`Normalization.reward_from_normalized`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch


@dataclass(frozen=True)
class Normalization:
    """Normalisation statistics (saved as JSON with every checkpoint).

    Args:
        depth_near: metric depth mapped to 0, metres.
        depth_far: metric depth mapped to 1 (and the value NaN depth takes), metres.
        reward_mean: mean of the reward target (-Sinkhorn) on the training set.
        reward_std: its standard deviation (> 0).
    """

    depth_near: float = 0.0
    depth_far: float = 2.0
    reward_mean: float = 0.0
    reward_std: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.depth_near) and np.isfinite(self.depth_far) and self.depth_far > self.depth_near):
            raise ValueError(f"need finite depth_near < depth_far, got {self.depth_near}, {self.depth_far}")
        if not (np.isfinite(self.reward_std) and self.reward_std > 0 and np.isfinite(self.reward_mean)):
            raise ValueError(f"need finite reward_mean and reward_std > 0, got {self.reward_mean}, {self.reward_std}")

    @classmethod
    def fit(cls, depth: np.ndarray, reward_target: np.ndarray) -> "Normalization":
        """Fit on training depths (any shape, NaN allowed) and reward targets (-Sinkhorn)."""
        finite = depth[np.isfinite(depth)]
        near, far = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 2.0)
        if far - near < 1e-3:
            far = near + 1e-3
        r = np.asarray(reward_target, np.float64)
        return cls(depth_near=near, depth_far=far, reward_mean=float(r.mean()),
                   reward_std=float(max(r.std(), 1e-6)))

    def normalize_depth(self, depth: np.ndarray) -> np.ndarray:
        """Metric depth (..., H, W) with NaN -> float32 in [0, 1], NaN -> 1."""
        d = (np.asarray(depth, np.float32) - self.depth_near) / (self.depth_far - self.depth_near)
        return np.clip(np.nan_to_num(d, nan=1.0), 0.0, 1.0).astype(np.float32)

    def rgbd_to_numpy(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """uint8 rgb (..., H, W, 3) + metric depth (..., H, W) -> float32 (..., 4, H, W)."""
        if rgb.shape[-1] != 3 or rgb.shape[:-1] != depth.shape:
            raise ValueError(f"rgb {rgb.shape} and depth {depth.shape} do not match (..., H, W, 3) / (..., H, W)")
        out = np.concatenate([np.asarray(rgb, np.float32) / 255.0, self.normalize_depth(depth)[..., None]], -1)
        return np.moveaxis(out, -1, -3).astype(np.float32)

    def rgbd_to_tensor(self, rgb: np.ndarray, depth: np.ndarray) -> torch.Tensor:
        """Like :meth:`rgbd_to_numpy`, as a torch tensor."""
        return torch.from_numpy(self.rgbd_to_numpy(rgb, depth))

    def tensor_to_rgbd(self, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Inverse for display: (..., 4, H, W) -> (uint8 rgb (..., H, W, 3), metric depth (..., H, W))."""
        a = x.detach().cpu().float().numpy()
        rgb = (np.clip(np.moveaxis(a[..., :3, :, :], -3, -1), 0, 1) * 255).round().astype(np.uint8)
        depth = self.depth_near + np.clip(a[..., 3, :, :], 0, 1) * (self.depth_far - self.depth_near)
        return rgb, depth.astype(np.float32)

    def reward_to_normalized(self, r: torch.Tensor | np.ndarray) -> Any:
        """-Sinkhorn -> standardised target."""
        return (r - self.reward_mean) / self.reward_std

    def reward_from_normalized(self, r: torch.Tensor | np.ndarray) -> Any:
        """Standardised prediction -> -Sinkhorn units."""
        return r * self.reward_std + self.reward_mean

    def to_dict(self) -> dict[str, float]:
        """Plain dict for JSON."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Normalization":
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known:
            raise ValueError(f"unknown normalization keys {sorted(set(d) - known)}")
        return cls(**{k: float(v) for k, v in d.items()})
