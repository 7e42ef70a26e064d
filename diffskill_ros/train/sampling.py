"""Batch sampling for stage 2: hindsight relabelling, done labels, feasibility pairs (numpy only).

Frame indexing follows :class:`diffskill_ros.data.DemoDataset`: trajectory i owns frames
``start[i] + 0 .. start[i] + horizon[i]``; frame ``start[i] + t`` with t < horizon[i] is transition t.
Feasibility endpoints may also be after-reset observations: id ``F + i`` (F = frame count) is
trajectory i's observation after its tool reset (:func:`after_reset_id`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: goal_frame value meaning "the trajectory's own goal observation".
TRAJ_GOAL = -1


@dataclass(frozen=True)
class FrameIndex:
    """Where each trajectory's frames are.

    Args:
        start: int64 (N,) first frame of each trajectory.
        horizon: int64 (N,) number of transitions T_i.
        emd: float32 (F,) Sinkhorn of each frame to its trajectory's goal.
    """

    start: np.ndarray
    horizon: np.ndarray
    emd: np.ndarray

    @property
    def n_frames(self) -> int:
        """Frame count F (after-reset ids start here)."""
        return int(self.emd.shape[0])


def after_reset_id(index: FrameIndex, traj: np.ndarray) -> np.ndarray:
    """Endpoint ids (F + traj) of the trajectories' after-reset observations."""
    return index.n_frames + np.asarray(traj, np.int64)


@dataclass(frozen=True)
class PolicyBatch:
    """Indices of one policy batch (B samples).

    Args:
        traj: (B,) trajectory of each sample.
        frame: (B,) frame of the current observation (always a transition).
        goal_frame: (B,) frame used as goal, or :data:`TRAJ_GOAL` for the trajectory's goal image.
        done: float32 (B,) done label.
        relabelled: bool (B,) whether the goal was relabelled (hindsight).
    """

    traj: np.ndarray
    frame: np.ndarray
    goal_frame: np.ndarray
    done: np.ndarray
    relabelled: np.ndarray


def best_remaining_done(index: FrameIndex) -> np.ndarray:
    """Done label for the original goal, per frame: 1 iff emd[t] is the minimum of emd[t..T].

    Returns:
        float32 (F,) (final frames get 1).
    """
    done = np.zeros(index.emd.shape[0], np.float32)
    for s, T in zip(index.start, index.horizon):
        e = index.emd[s: s + T + 1]
        suffix_min = np.minimum.accumulate(e[::-1])[::-1]
        done[s: s + T + 1] = (e <= suffix_min).astype(np.float32)
    return done


def sample_transitions(index: FrameIndex, trajs: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n uniformly drawn transitions of the given trajectories: (traj (n,), t (n,))."""
    if trajs.size == 0:
        raise ValueError("no trajectories to sample from")
    h = index.horizon[trajs].astype(np.float64)
    tr = trajs[rng.choice(trajs.size, size=n, p=h / h.sum())]
    t = rng.integers(0, index.horizon[tr])
    return tr, t


def sample_frames(index: FrameIndex, trajs: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n uniformly drawn frames (final observations included): (traj (n,), frame (n,))."""
    if trajs.size == 0:
        raise ValueError("no trajectories to sample from")
    h = index.horizon[trajs].astype(np.float64) + 1.0
    tr = trajs[rng.choice(trajs.size, size=n, p=h / h.sum())]
    return tr, index.start[tr] + rng.integers(0, index.horizon[tr] + 1)


def sample_policy_batch(index: FrameIndex, trajs: np.ndarray, n: int, rng: np.random.Generator,
                        hindsight_p: float, done_orig: np.ndarray) -> PolicyBatch:
    """Policy batch with hindsight relabelling.

    With probability ``hindsight_p`` a sample's goal becomes the observation at t' ~ U[t, T] of the
    same trajectory, and done = 1 iff t' == t (the reference's "sampled index == 0" was a bug).
    Otherwise the goal is the trajectory's goal image and done = ``done_orig`` at t (t is the best
    remaining step). Each transition t is drawn uniformly over all transitions of ``trajs``.

    Args:
        index: frame layout.
        trajs: trajectories to draw from.
        n: batch size.
        rng: numpy generator.
        hindsight_p: relabelling probability (0.5).
        done_orig: (F,) from :func:`best_remaining_done`.
    """
    tr, t = sample_transitions(index, trajs, n, rng)
    T = index.horizon[tr]
    relabel = rng.random(n) < hindsight_p
    t_goal = t + np.floor(rng.random(n) * (T - t + 1)).astype(np.int64)  # U{t, ..., T}
    frame = index.start[tr] + t
    goal_frame = np.where(relabel, index.start[tr] + t_goal, TRAJ_GOAL)
    done = np.where(relabel, (t_goal == t).astype(np.float32), done_orig[frame]).astype(np.float32)
    return PolicyBatch(traj=tr, frame=frame, goal_frame=goal_frame, done=done, relabelled=relabel)


@dataclass(frozen=True)
class FeasibilityBatch:
    """Frame pairs for one tool's feasibility predictor, plus how many random pairs to add.

    Args:
        frame_t: (P + Nb,) frames of the first element (positives first, then buffer negatives).
        frame_g: (P + Nb,) frames of the second element (frame ids, or :func:`after_reset_id` ids).
        label: float32 (P + Nb,) 1 for positives, 0 for buffer negatives.
        n_random: number of N(0, I) latent pairs (label 0) the caller appends.
    """

    frame_t: np.ndarray
    frame_g: np.ndarray
    label: np.ndarray
    n_random: int


def sample_feasibility_batch(index: FrameIndex, pos_trajs: np.ndarray, neg_trajs: np.ndarray, n_pos: int,
                             n_buffer_neg: int, n_random_neg: int, rng: np.random.Generator,
                             after_reset_p: float = 0.0) -> FeasibilityBatch:
    """Positives (o_t, o_t'), t' ~ U{t..T} of the same trajectory (a tool-k demo); buffer
    negatives: the positives' o_t tiled to ``n_buffer_neg``, each paired with a random frame of a
    different trajectory drawn from ``neg_trajs``.

    With ``after_reset_p`` > 0 that share of the second elements, positives and buffer negatives
    alike (so that the look of an after-reset image tells nothing by itself), is instead the
    trajectory's observation after its tool reset. A plan's next skill starts from that state, not
    from the final frame, where the tool still holds the dough and the reset may drag it back.

    Args:
        index: frame layout.
        pos_trajs: trajectories of tool k.
        neg_trajs: trajectories negatives are drawn from (all training trajectories).
        n_pos: positives.
        n_buffer_neg: buffer negatives.
        n_random_neg: random latent pairs (generated by the caller, counted here).
        rng: numpy generator.
        after_reset_p: probability that a second element is an after-reset observation.
    """
    if not 0.0 <= after_reset_p <= 1.0:
        raise ValueError(f"after_reset_p must be in [0, 1], got {after_reset_p}")
    tr, t = sample_transitions(index, pos_trajs, n_pos, rng)
    T = index.horizon[tr]
    t_pos = t + np.floor(rng.random(n_pos) * (T - t + 1)).astype(np.int64)
    f_t = index.start[tr] + t
    f_pos = index.start[tr] + t_pos
    rep = np.resize(np.arange(n_pos), n_buffer_neg)
    neg_tr_of = tr[rep]
    if np.unique(neg_trajs).size < 2:
        raise ValueError("buffer negatives need at least 2 trajectories")
    other = neg_trajs[rng.integers(0, neg_trajs.size, n_buffer_neg)]
    clash = other == neg_tr_of
    while clash.any():  # redraw until every negative comes from a different trajectory
        other[clash] = neg_trajs[rng.integers(0, neg_trajs.size, int(clash.sum()))]
        clash = other == neg_tr_of
    f_neg = index.start[other] + rng.integers(0, index.horizon[other] + 1)
    if after_reset_p > 0:
        f_pos = np.where(rng.random(n_pos) < after_reset_p, after_reset_id(index, tr), f_pos)
        f_neg = np.where(rng.random(n_buffer_neg) < after_reset_p, after_reset_id(index, other), f_neg)
    return FeasibilityBatch(
        frame_t=np.concatenate([f_t, f_t[rep]]), frame_g=np.concatenate([f_pos, f_neg]),
        label=np.concatenate([np.ones(n_pos, np.float32), np.zeros(n_buffer_neg, np.float32)]),
        n_random=n_random_neg)


def sample_cross_tool_negatives(index: FrameIndex, other_trajs: np.ndarray, own_trajs: np.ndarray, n: int,
                                rng: np.random.Generator, after_reset_p: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Negatives for tool k from the other tools' demos (not in the reference), half of each kind:

    - another tool's transitions: (o_t, o_t') of one trajectory of ``other_trajs``, t' ~ U{t+1..T}
      (t' > t: staying put is feasible for any tool);
    - tool k's results from another tool's start: (o_0 of an ``other_trajs`` demo, o_t' of an
      ``own_trajs`` demo, t' ~ U{1..T}).

    Each endpoint is the after-reset observation with probability ``after_reset_p``. Together they
    say "where another tool's demos start, this tool does nothing useful, and what the other tool
    does, this one cannot", which holds where each tool serves its own stages (GatherTransport
    trained with ``skill_by_stage`` scatter=gripper, gathered=spatula; CutRearrange: only the knife
    cuts), not where the tools' roles overlap.

    Returns:
        (frame_t (n,), frame_g (n,)) frame / after-reset ids, label 0.
    """
    na = n - n // 2
    tr, t = sample_transitions(index, other_trajs, na, rng)
    T = index.horizon[tr]
    t_g = t + 1 + np.floor(rng.random(na) * (T - t)).astype(np.int64)  # U{t+1, ..., T}
    f_t_a, f_g_a, g_tr_a = index.start[tr] + t, index.start[tr] + t_g, tr
    start_tr = other_trajs[rng.integers(0, other_trajs.size, n // 2)]
    own, _ = sample_transitions(index, own_trajs, n // 2, rng)
    t_own = 1 + np.floor(rng.random(n // 2) * index.horizon[own]).astype(np.int64)  # U{1, ..., T}
    f_t = np.concatenate([f_t_a, index.start[start_tr]])
    f_g = np.concatenate([f_g_a, index.start[own] + t_own])
    g_tr = np.concatenate([g_tr_a, own])
    if after_reset_p > 0:
        f_g = np.where(rng.random(n) < after_reset_p, after_reset_id(index, g_tr), f_g)
    return f_t, f_g


def feasibility_weights(n_pos: int, n_neg: int, n_rand: int) -> np.ndarray:
    """Balanced per-pair weights: 0.5 / n_pos per positive, 0.5 / (n_neg + n_rand) per negative.

    Order: positives, buffer negatives, random negatives; the weights sum to 1. The reference
    additionally divided the weighted sum by the total pair count, which with 2048 + 2048
    negatives shrank the (x10) feasibility term by ~4000x; we do not.
    """
    return np.concatenate([np.full(n_pos, 0.5 / max(n_pos, 1)),
                           np.full(n_neg + n_rand, 0.5 / max(n_neg + n_rand, 1))]).astype(np.float32)
