"""Evaluation metrics: normalized improvement, success, and a consistent shape metric.

Normalized improvement = (d_0 - d_T) / d_0 with d the Sinkhorn distance to the goal (p 1, blur
0.001). The original computed d_0 on all particles and d_T on a 500-particle subsample; here
:class:`ShapeMetric` fixes ONE subsample (of the current particles and of the goal) at reset and
uses it for every distance, d_0 included.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from diffskill_ros.config import LossConfig, TaskConfig
from diffskill_ros.losses.sinkhorn import loss_kwargs, sinkhorn_distance, subsample_indices


def _as_f32(a) -> torch.Tensor:
    """A float32 tensor copy of an array or tensor (copies: inputs may be read-only numpy views)."""
    if isinstance(a, torch.Tensor):
        return a.detach().to(torch.float32).clone()
    return torch.from_numpy(np.array(a, dtype=np.float32))


def normalized_improvement(d0: Any, dT: Any) -> Any:
    """(d0 - dT) / d0, elementwise for arrays/tensors.

    Args:
        d0: initial distance(s) to the goal, > 0.
        dT: final distance(s).

    Returns:
        Same type as the inputs: 1 = goal reached, 0 = no progress, < 0 = worse.

    Raises:
        ValueError: if any d0 <= 0 (the metric is undefined when the start already is the goal).
    """
    d0_arr = d0.detach().cpu().numpy() if torch.is_tensor(d0) else np.asarray(d0)
    if np.any(d0_arr <= 0):
        raise ValueError(f"normalized improvement needs d0 > 0, got {d0}")
    out = (d0 - dT) / d0
    return float(out) if isinstance(out, (np.floating, float)) else out


def success(task: TaskConfig, ni: float) -> bool:
    """Whether a normalized improvement reaches the task's threshold (LiftSpread 0.88, ...)."""
    return bool(ni >= task.success_threshold)


class ShapeMetric:
    """Distance to a goal on a subsample fixed at reset, so d_0 and d_t are defined the same way.

    Usage::

        m = ShapeMetric(task.loss)
        d0 = m.reset(init_particles, goal_particles, rng)
        ...
        ni = m.normalized_improvement(current_particles)

    Args:
        loss: the task's LossConfig (sinkhorn p, blur, scaling, subsample size).
    """

    def __init__(self, loss: LossConfig | None = None):
        self.loss = loss or LossConfig()
        self.idx: np.ndarray | None = None
        self.goal_idx: np.ndarray | None = None
        self.goal: torch.Tensor | None = None
        self.d0: float | None = None

    def reset(self, init_particles, goal_particles, rng: np.random.Generator | int = 0) -> float:
        """Fix the subsamples (of the N current and M goal particles) and return d_0, metres.

        Args:
            init_particles: (N, 3) the initial particles (N stays fixed for the episode).
            goal_particles: (M, 3) the goal particles.
            rng: generator or seed for the subsample draw.
        """
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        x0 = _as_f32(init_particles)
        g = _as_f32(goal_particles)
        self.idx = subsample_indices(len(x0), self.loss.subsample, rng)
        self.goal_idx = subsample_indices(len(g), self.loss.subsample, rng)
        self.goal = g[torch.from_numpy(self.goal_idx)]
        self.d0 = self.distance(x0)
        return self.d0

    def distance_torch(self, particles: torch.Tensor) -> torch.Tensor:
        """Differentiable distance of (N, 3) or (B, N, 3) particles to the goal on the fixed subsample."""
        if self.idx is None or self.goal is None:
            raise RuntimeError("ShapeMetric.reset() first")
        if particles.shape[-2] <= int(self.idx.max()):
            raise ValueError(f"{particles.shape[-2]} particles; the subsample was drawn for more")
        x = particles[..., torch.from_numpy(self.idx), :]
        return sinkhorn_distance(x, self.goal.to(particles.dtype), **loss_kwargs(self.loss))

    def distance(self, particles) -> float:
        """Distance (metres, float) of (N, 3) particles to the goal on the fixed subsample."""
        with torch.no_grad():
            return float(self.distance_torch(_as_f32(particles)))

    def normalized_improvement(self, particles) -> float:
        """(d_0 - d) / d_0 for the current particles."""
        if self.d0 is None:
            raise RuntimeError("ShapeMetric.reset() first")
        return normalized_improvement(self.d0, self.distance(particles))

    def success(self, task: TaskConfig, particles) -> bool:
        """Whether the current particles reach the task's success threshold."""
        return success(task, self.normalized_improvement(particles))
