"""Load a dataset directory into flat arrays, with a seeded 90/10 split by trajectory.

Frames of all trajectories are concatenated: trajectory i owns frames
``start[i] .. start[i] + horizon[i]`` (T_i + 1 observations); frame ``start[i] + t`` for
t < T_i is also transition t (its action is ``actions[start[i] + t]``; rows of final frames
are zero and flagged by ``is_transition``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from diffskill_ros.data.manifest import Manifest
from diffskill_ros.data.trajectory import TrajectoryMeta, read_trajectory


def split_by_trajectory(groups: np.ndarray, val_fraction: float = 0.1, seed: int = 42) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of trajectory indices, stratified by group (tool id).

    Each group with >= 2 trajectories puts max(1, round(val_fraction * n)) of them in validation.

    Args:
        groups: (N,) int group label per trajectory.
        val_fraction: fraction of trajectories held out, in [0, 1).
        seed: split seed.

    Returns:
        (train indices, validation indices), sorted int64 arrays.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    train, val = [], []
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        idx = idx[rng.permutation(idx.size)]
        n_val = 0 if (idx.size < 2 or val_fraction == 0.0) else max(1, int(round(val_fraction * idx.size)))
        val.extend(idx[:n_val].tolist())
        train.extend(idx[n_val:].tolist())
    return np.array(sorted(train), np.int64), np.array(sorted(val), np.int64)


def tool_groups(metas) -> np.ndarray:
    """(N,) int64 tool id of each trajectory's one-tool skill, -1 for multi-tool skills: the
    groups :func:`split_by_trajectory` stratifies by."""
    return np.array([-1 if m.single_tool_id is None else m.single_tool_id for m in metas], np.int64)


@dataclass
class DemoDataset:
    """All demonstrations of a dataset directory in memory (F frames, N trajectories).

    Args:
        rgb: uint8 (F, H, W, 3) observations.
        depth: float32 (F, H, W) metric depth, NaN = no return.
        actions: float32 (F, A) action taken at each frame (zeros at final frames).
        is_transition: bool (F,) whether the frame has an action.
        emd: float32 (F,) Sinkhorn to the trajectory's goal.
        traj_of_frame: int64 (F,) trajectory index of each frame.
        start: int64 (N,) first frame of each trajectory.
        horizon: int64 (N,) T_i.
        goal_rgb: uint8 (N, H, W, 3) goal observation per trajectory.
        goal_depth: float32 (N, H, W).
        after_rgb: uint8 (N, H, W, 3) the observation after the skill's tool reset (the last
            reset-motion frame; the final frame when the demo has no reset motion): what the
            next skill of a plan starts from.
        after_depth: float32 (N, H, W) its depth.
        action_mask: float32 (N, A).
        tool_id: int64 (N,) index into ``action_tools``; -1 for multi-tool skills ('all').
        metas: per-trajectory metadata.
        files: per-trajectory file names.
        action_tools: actuated tools in action order (the one tool numbering).
        action_slices: tool name -> (start, stop) in the action vector.
        task: task name.
        manifest_digest: SHA-256 of the manifest (identifies the data in checkpoints).
        manifest_digests: each directory's manifest SHA-256, in load order (one for one directory).
        train_idx, val_idx: trajectory indices of the split.
        particles: per trajectory, float32 (T_i+1, N_i, 3) dough particles of its frames, metres,
            or None (files from before the generator stored them).
        goal_particles: per trajectory, float32 (M_i, 3) goal particles, metres, or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    actions: np.ndarray
    is_transition: np.ndarray
    emd: np.ndarray
    traj_of_frame: np.ndarray
    start: np.ndarray
    horizon: np.ndarray
    goal_rgb: np.ndarray
    goal_depth: np.ndarray
    after_rgb: np.ndarray
    after_depth: np.ndarray
    action_mask: np.ndarray
    tool_id: np.ndarray
    metas: list[TrajectoryMeta]
    files: list[str]
    action_tools: tuple[str, ...]
    action_slices: dict[str, tuple[int, int]]
    task: str
    manifest_digest: str
    manifest_digests: tuple[str, ...] = ()
    train_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    val_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    particles: list = field(default_factory=list)
    goal_particles: list = field(default_factory=list)

    @property
    def n_traj(self) -> int:
        """Number of trajectories N."""
        return len(self.metas)

    @property
    def action_dim(self) -> int:
        """Full action length A."""
        return int(self.actions.shape[1])

    @property
    def n_tools(self) -> int:
        """Number of actuated tools."""
        return len(self.action_tools)

    def has_particles(self, traj: np.ndarray) -> np.ndarray:
        """The trajectories of ``traj`` whose files hold frame and goal particles."""
        traj = np.asarray(traj, np.int64)
        ok = [i for i in traj if i < len(self.particles) and self.particles[i] is not None
              and self.goal_particles[i] is not None]
        return np.asarray(ok, np.int64)

    def frames_of(self, traj: np.ndarray, transitions_only: bool = False) -> np.ndarray:
        """Frame indices of the given trajectories (all frames, or only those with an action)."""
        sel = np.isin(self.traj_of_frame, traj)
        if transitions_only:
            sel &= self.is_transition
        return np.flatnonzero(sel)

    def trajectories_of_tool(self, tool_id: int, traj: np.ndarray | None = None) -> np.ndarray:
        """Trajectory indices whose skill is the single tool ``tool_id`` (within ``traj`` if given)."""
        idx = np.flatnonzero(self.tool_id == tool_id)
        return idx if traj is None else np.intersect1d(idx, traj)

    @classmethod
    def load(cls, directory: str | os.PathLike | Sequence[str | os.PathLike], val_fraction: float = 0.1,
             split_seed: int = 42, max_trajectories: int | None = None,
             skill_by_stage: Mapping[str, str] | None = None) -> "DemoDataset":
        """Load every trajectory the manifest lists (each checked against its SHA-256).

        Args:
            directory: dataset directory with ``manifest.json``, or several (DAgger's aggregate:
                e.g. the policy chains of several rounds), read in the order given. A file that
                an earlier directory already holds (the same SHA-256) is read once. With several
                directories ``files`` are ``'<directory name>/<file>'`` and ``manifest_digest``
                is the SHA-256 of the manifests' digests in order.
            val_fraction: held-out fraction of trajectories (per tool).
            split_seed: seed of the split.
            max_trajectories: load only the first n files (sorted by name), for quick runs.
            skill_by_stage: initial stage -> the only skill whose demos from that stage are kept
                (``TrainConfig.skill_by_stage``; the stage is the demo's ``extra['stage']``,
                'init->goal'). Unknown stages or skills are an error: a typo would keep everything.

        Raises:
            FileNotFoundError: no manifest (run the generator, or its reconcile step).
            CorruptTrajectoryError: a listed file is corrupt (names the file).
            ValueError: empty dataset, or files disagree on task / tools / action layout / image size.
        """
        dirs = [Path(directory)] if isinstance(directory, (str, os.PathLike)) else [Path(x) for x in directory]
        if not dirs:
            raise ValueError("no dataset directory given")
        listed, digests, seen = [], [], set()  # (name as reported, path, sha256); earlier directories' SHA-256
        for d in dirs:
            if not Manifest.path_in(d).exists():
                raise FileNotFoundError(f"{d}: no {Manifest.path_in(d).name}; not a dataset directory")
            manifest = Manifest.load(d)
            if not manifest.trajectories:
                raise ValueError(f"{d}: the manifest lists no trajectories")
            digests.append(manifest.digest())
            shas = {n: e.sha256 for n, e in sorted(manifest.trajectories.items())}
            listed += [(n if len(dirs) == 1 else f"{d.name}/{n}", d / n, sha) for n, sha in shas.items() if sha not in seen]
            seen.update(shas.values())
        listed = listed[:max_trajectories]
        where = str(dirs[0]) if len(dirs) == 1 else " + ".join(map(str, dirs))
        if not listed:
            raise ValueError(f"{where}: no trajectories to load (max_trajectories {max_trajectories})")
        names, paths = [n for n, _, _ in listed], [q for _, q, _ in listed]
        trajs = [read_trajectory(q, expected_sha256=sha) for _, q, sha in listed]
        if skill_by_stage:
            keep = _kept_by_stage(where, trajs, dict(skill_by_stage))
            names, paths, trajs = ([x[i] for i in keep] for x in (names, paths, trajs))
        first = trajs[0].meta
        for q, tr in zip(paths, trajs):
            m = tr.meta
            if (m.task, m.action_tools, dict(m.action_slices)) != (first.task, first.action_tools, dict(first.action_slices)):
                raise ValueError(f"{q}: task/tools/action layout differ from {paths[0]}")
            if tr.rgb.shape[1:] != trajs[0].rgb.shape[1:]:
                raise ValueError(f"{q}: image size {tr.rgb.shape[1:3]} differs from {trajs[0].rgb.shape[1:3]}")
        horizon = np.array([tr.horizon for tr in trajs], np.int64)
        start = np.concatenate([[0], np.cumsum(horizon + 1)[:-1]]).astype(np.int64)
        A = trajs[0].actions.shape[1]
        actions = np.concatenate([np.concatenate([tr.actions, np.zeros((1, A), np.float32)]) for tr in trajs])
        is_tr = np.concatenate([np.r_[np.ones(tr.horizon, bool), False] for tr in trajs])
        tool_id = tool_groups([tr.meta for tr in trajs])
        ds = cls(
            rgb=np.concatenate([tr.rgb for tr in trajs]),
            depth=np.concatenate([tr.depth for tr in trajs]),
            actions=actions, is_transition=is_tr,
            emd=np.concatenate([tr.emd for tr in trajs]).astype(np.float32),
            traj_of_frame=np.repeat(np.arange(len(trajs)), horizon + 1),
            start=start, horizon=horizon,
            goal_rgb=np.stack([tr.goal_rgb for tr in trajs]),
            goal_depth=np.stack([tr.goal_depth for tr in trajs]),
            after_rgb=np.stack([tr.reset_rgb[-1] if len(tr.reset_rgb) else tr.rgb[-1] for tr in trajs]),
            after_depth=np.stack([tr.reset_depth[-1] if len(tr.reset_depth) else tr.depth[-1] for tr in trajs]),
            action_mask=np.stack([tr.action_mask for tr in trajs]),
            tool_id=tool_id, metas=[tr.meta for tr in trajs], files=names,
            action_tools=tuple(first.action_tools),
            action_slices={k: (int(v[0]), int(v[1])) for k, v in first.action_slices.items()},
            task=first.task,
            manifest_digest=digests[0] if len(dirs) == 1 else hashlib.sha256("\n".join(digests).encode()).hexdigest(),
            manifest_digests=tuple(digests),
            particles=[tr.particles for tr in trajs], goal_particles=[tr.goal_particles for tr in trajs])
        ds.train_idx, ds.val_idx = split_by_trajectory(tool_id, val_fraction, split_seed)
        return ds


def _kept_by_stage(where: str, trajs: list, skill_by_stage: dict[str, str]) -> list[int]:
    """Indices of the trajectories that ``skill_by_stage`` keeps (see :meth:`DemoDataset.load`)."""
    from diffskill_ros.tasks.generators import initial_stage  # the stage string's one owner
    init = [initial_stage(str(tr.meta.extra.get("stage", ""))) for tr in trajs]
    unknown = set(skill_by_stage) - set(init)
    if unknown:
        raise ValueError(f"{where}: skill_by_stage names stages {sorted(unknown)} that no demo starts at; "
                         f"demos start at {sorted(set(init))}")
    skills = {tr.meta.skill for tr in trajs}
    if set(skill_by_stage.values()) - skills:
        raise ValueError(f"{where}: skill_by_stage names skills {sorted(set(skill_by_stage.values()) - skills)}; "
                         f"the demos are of {sorted(skills)}")
    keep = [i for i, (st, tr) in enumerate(zip(init, trajs)) if skill_by_stage.get(st, tr.meta.skill) == tr.meta.skill]
    if not keep:
        raise ValueError(f"{where}: skill_by_stage keeps no trajectory")
    return keep
