"""The trajectory-optimisation oracle baseline (reference section 6: 'TrajOpt', tool_combo_id 2).

All tools at once, from the full simulator state, one horizon, the same optimiser as
the demonstration generator. For the evaluation harness.
"""

from __future__ import annotations

import numpy as np

from diffskill_ros.trajopt.config import TrajOptConfig


def trajopt_oracle(env, configuration, budget: int | TrajOptConfig | None = None, horizon: int | None = None,
                   progress: bool = False) -> tuple[np.ndarray, float]:
    """Optimise all tools' actions for one configuration and replay them.

    Args:
        env: a ``DoughEnv`` of the configuration's task (reused; it is reset here).
        configuration: a ``tasks.generators.Configuration``.
        budget: Adam iterations (int; the reference's other settings), a full
            :class:`TrajOptConfig`, or None for the reference's 200 iterations.
        horizon: T (default ``task.horizon``, 50).
        progress: tqdm progress bar.

    Returns:
        (actions (T, A) float32, final normalized improvement of the replayed actions on the
        task's ShapeMetric: (d0 - dT) / d0 with d0 at the settled start). The env is left at the
        end of the replay.
    """
    from diffskill_ros.losses import ShapeMetric
    from diffskill_ros.trajopt.optimizer import solve

    task = env.task
    if isinstance(budget, TrajOptConfig):
        cfg = budget
    else:
        cfg = TrajOptConfig.reference(task, **({} if budget is None else {"iterations": int(budget)}))
    cfg = cfg.replace(progress=progress or cfg.progress)
    skill = "all" if "all" in [s.name for s in task.skills] else None
    res = solve(env, configuration, skill, cfg, horizon=horizon, desc=f"oracle {task.name}")
    metric = ShapeMetric(task.loss)
    metric.reset(env.particles(), np.array(configuration.goal_particles), rng=cfg.seed)
    for a in res.actions:
        env.step(a.astype(np.float64))
    return res.actions, float(metric.normalized_improvement(env.particles()))
