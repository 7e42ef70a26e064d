"""Relabelled reward targets: the Sinkhorn distance of demo frames to *other* trajectories' goals.

The reference trains the reward predictor r(z_t, z_g) only on (frame, its own trajectory's goal)
pairs, so it sees as many distinct goals as there are trajectories (44 in the 48-demo LiftSpread
bundle). The planner then chooses tool sequences by predicted-reward differences of ~0.01 m,
below that predictor's held-out error (0.025 m; docs/RESULTS.md, session 7). Trajectory files
now store every frame's particles and the goal's, so the distance of any frame to any goal can be
computed exactly as the demos' own ``emd`` is (the task's ShapeMetric: at most ``subsample``
points of each set, Sinkhorn p / blur / scaling of the task's loss). A bank of such pairs,
computed once per run and cached, gives the reward predictor relabelled goals
(``TrainConfig.reward_relabel_p``) and a held-out metric on goals it was not trained with.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffskill_ros.data.dataset import DemoDataset
from diffskill_ros.data.trajectory import atomic_write_bytes
from diffskill_ros.losses.sinkhorn import loss_kwargs, sinkhorn_distance, subsample_indices

#: Pairs per Sinkhorn call. The tensorized backend is memory-bound: per pair, batches of 4 run
#: ~3x faster than batches of 51 here (500 x 500 points, one thread).
_CHUNK = 4


@dataclass(frozen=True)
class RewardBank:
    """P (frame, goal) pairs and their distances.

    Args:
        frame: int64 (P,) frame index into the dataset.
        goal_traj: int64 (P,) trajectory whose goal image / particles are the pair's goal.
        emd: float32 (P,) Sinkhorn distance of the frame's particles to that goal, metres.
    """

    frame: np.ndarray
    goal_traj: np.ndarray
    emd: np.ndarray

    def __len__(self) -> int:
        return int(self.frame.size)


def draw_pairs(ds: DemoDataset, trajs: np.ndarray, n_pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n_pairs (frame, goal trajectory) pairs: frames uniform over ``trajs``' frames, each paired
    with the goal of a uniformly drawn trajectory of ``trajs`` other than its own.

    Raises:
        ValueError: fewer than 2 trajectories with particles.
    """
    trajs = ds.has_particles(trajs)
    if trajs.size < 2:
        raise ValueError(f"the reward bank needs >= 2 trajectories with stored particles, got {trajs.size} "
                         "(regenerate the demos: files from before session 7 lack particles)")
    frames = ds.frames_of(trajs)
    f = frames[rng.integers(0, frames.size, n_pairs)]
    own = ds.traj_of_frame[f]
    g = trajs[rng.integers(0, trajs.size, n_pairs)]
    clash = g == own
    while clash.any():
        g[clash] = trajs[rng.integers(0, trajs.size, int(clash.sum()))]
        clash = g == own
    return f.astype(np.int64), g.astype(np.int64)


def pair_distances(ds: DemoDataset, frame: np.ndarray, goal_traj: np.ndarray, loss, seed: int,
                   progress: bool = False) -> np.ndarray:
    """Sinkhorn distance (metres, float32 (P,)) of each frame's particles to the goal's.

    Each pair subsamples both sets as the demos' ShapeMetric does (``loss.subsample`` points
    without replacement, from ``np.random.default_rng([seed, pair])``); pairs with equal subsample
    sizes are batched.
    """
    P = int(frame.size)
    xs, ys = [], []
    for i in range(P):
        fr = int(frame[i])
        tr = int(ds.traj_of_frame[fr])
        x = ds.particles[tr][fr - int(ds.start[tr])]
        y = ds.goal_particles[int(goal_traj[i])]
        rng = np.random.default_rng([int(seed), i])
        xs.append(x[subsample_indices(len(x), loss.subsample, rng)])
        ys.append(y[subsample_indices(len(y), loss.subsample, rng)])
    out = np.empty(P, np.float32)
    groups: dict[tuple[int, int], list[int]] = {}
    for i in range(P):
        groups.setdefault((len(xs[i]), len(ys[i])), []).append(i)
    kw = loss_kwargs(loss)
    bar = tqdm(total=P, desc="reward bank (Sinkhorn)", disable=not progress, leave=False)
    with torch.no_grad():
        for idx in groups.values():
            for c in range(0, len(idx), _CHUNK):
                sel = idx[c: c + _CHUNK]
                x = torch.from_numpy(np.stack([xs[i] for i in sel]).astype(np.float32))
                y = torch.from_numpy(np.stack([ys[i] for i in sel]).astype(np.float32))
                out[sel] = sinkhorn_distance(x, y, **kw).numpy()
                bar.update(len(sel))
    bar.close()
    return out


def bank_key(ds: DemoDataset, trajs: np.ndarray, n_pairs: int, seed: int, loss) -> str:
    """SHA-256 (16 hex) of what a bank depends on: the data, the trajectories, the count, the seed, the metric."""
    d = {"manifest": ds.manifest_digest, "trajs": [int(t) for t in trajs], "n": int(n_pairs), "seed": int(seed),
         "loss": {k: getattr(loss, k) for k in ("sinkhorn_p", "sinkhorn_blur", "sinkhorn_scaling", "subsample")}}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def build_reward_bank(ds: DemoDataset, trajs: np.ndarray, n_pairs: int, loss, seed: int,
                      cache: str | Path | None = None, progress: bool = False) -> RewardBank:
    """Draw and score ``n_pairs`` relabelled pairs of ``trajs`` (cached in ``cache`` if given).

    A cache file whose key (:func:`bank_key`) matches is loaded instead of recomputed (a resumed
    or repeated run); any other or unreadable file is recomputed and replaced atomically.
    """
    key = bank_key(ds, trajs, n_pairs, seed, loss)
    if cache is not None and Path(cache).exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return RewardBank(z["frame"].astype(np.int64), z["goal_traj"].astype(np.int64),
                                      z["emd"].astype(np.float32))
        except (OSError, ValueError, KeyError):
            pass  # recomputed below
    f, g = draw_pairs(ds, trajs, n_pairs, np.random.default_rng([int(seed), 11]))
    emd = pair_distances(ds, f, g, loss, seed, progress)
    if not np.all(np.isfinite(emd)):
        raise ValueError(f"reward bank: {int((~np.isfinite(emd)).sum())} non-finite Sinkhorn values")
    bank = RewardBank(f, g, emd)
    if cache is not None:
        buf = io.BytesIO()
        np.savez(buf, key=np.array(key), frame=f, goal_traj=g, emd=emd)
        atomic_write_bytes(cache, lambda fh: fh.write(buf.getvalue()))
    return bank
