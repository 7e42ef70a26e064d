"""The dataset as normalised torch tensors, plus the index arrays the samplers use."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from diffskill_ros.data.dataset import DemoDataset
from diffskill_ros.data.normalize import Normalization
from diffskill_ros.train.sampling import TRAJ_GOAL, FrameIndex, best_remaining_done


@dataclass
class PreparedData:
    """Normalised observations and labels (F frames, N trajectories).

    Args:
        ds: the loaded dataset.
        norm: normalisation fitted on the training trajectories.
        obs: float16 (F, 4, H, W) normalised frames (converted to float32 per batch).
        goals: float16 (N, 4, H, W) normalised goal images.
        after: float16 (N, 4, H, W) normalised after-reset observations (``DemoDataset.after_rgb``).
        actions: float32 (F, A).
        index: frame layout for the samplers.
        done_orig: float32 (F,) done label for the original goal.
        reward_target: float32 (F,) -emd, standardised with ``norm``.
    """

    ds: DemoDataset
    norm: Normalization
    obs: torch.Tensor
    goals: torch.Tensor
    after: torch.Tensor
    actions: torch.Tensor
    index: FrameIndex
    done_orig: np.ndarray
    reward_target: torch.Tensor

    @classmethod
    def from_dataset(cls, ds: DemoDataset, norm: Normalization | None = None) -> "PreparedData":
        """Convert everything once, normalised with ``norm`` or, when None, a normalisation fitted on
        the training split (a fine-tune passes the models' own: their inputs keep their scale)."""
        if norm is None:
            train_frames = ds.frames_of(ds.train_idx)
            norm = Normalization.fit(np.concatenate([ds.depth[train_frames].ravel(),
                                                     ds.goal_depth[ds.train_idx].ravel()]), -ds.emd[train_frames])
        obs = torch.from_numpy(norm.rgbd_to_numpy(ds.rgb, ds.depth)).half()
        goals = torch.from_numpy(norm.rgbd_to_numpy(ds.goal_rgb, ds.goal_depth)).half()
        after = torch.from_numpy(norm.rgbd_to_numpy(ds.after_rgb, ds.after_depth)).half()
        index = FrameIndex(start=ds.start, horizon=ds.horizon, emd=ds.emd)
        return cls(ds=ds, norm=norm, obs=obs, goals=goals, after=after, actions=torch.from_numpy(ds.actions),
                   index=index, done_orig=best_remaining_done(index),
                   reward_target=torch.from_numpy(norm.reward_to_normalized(-ds.emd).astype(np.float32)))

    def frames(self, idx: np.ndarray) -> torch.Tensor:
        """Observations (B, 4, H, W) float32 of frames ``idx``."""
        return self.obs[torch.from_numpy(np.asarray(idx, np.int64))].float()

    def goal_images(self, traj: np.ndarray, goal_frame: np.ndarray) -> torch.Tensor:
        """Goals (B, 4, H, W): frame ``goal_frame`` or, where it is TRAJ_GOAL, the trajectory's goal."""
        out = self.goals[torch.from_numpy(np.asarray(traj, np.int64))].float()
        rel = np.flatnonzero(goal_frame != TRAJ_GOAL)
        if rel.size:
            out[torch.from_numpy(rel)] = self.frames(goal_frame[rel])
        return out

    def vae_pool(self, traj: np.ndarray) -> np.ndarray:
        """Image ids of the trajectories' frames and goals: frame f -> f, goal of traj i -> F + i."""
        return np.concatenate([self.ds.frames_of(traj), self.obs.shape[0] + np.asarray(traj, np.int64)])

    def pool_images(self, ids: np.ndarray) -> torch.Tensor:
        """Images (B, 4, H, W) of :meth:`vae_pool` ids."""
        F = self.obs.shape[0]
        ids = np.asarray(ids, np.int64)
        out = torch.empty((ids.size, *self.obs.shape[1:]), dtype=torch.float32)
        fr, go = ids < F, ids >= F
        if fr.any():
            out[torch.from_numpy(np.flatnonzero(fr))] = self.frames(ids[fr])
        if go.any():
            out[torch.from_numpy(np.flatnonzero(go))] = self.goals[torch.from_numpy(ids[go] - F)].float()
        return out

    def tool_trajs(self, tool: int, split: str) -> np.ndarray:
        """Trajectories of one tool in 'train' or 'val'; falls back to train when val has none."""
        idx = self.ds.trajectories_of_tool(tool, self.ds.train_idx if split == "train" else self.ds.val_idx)
        if idx.size == 0 and split == "val":
            idx = self.ds.trajectories_of_tool(tool, self.ds.train_idx)
        return idx

    def split_trajs(self, split: str) -> np.ndarray:
        """All trajectories of a split (val falls back to train when empty)."""
        idx = self.ds.train_idx if split == "train" else self.ds.val_idx
        return idx if idx.size or split == "train" else self.ds.train_idx
