"""Benchmark of one skill demonstration's optimisation (for ``python -m diffskill_ros.bench trajopt``)."""

from __future__ import annotations

import time
from typing import Any

from diffskill_ros.trajopt.config import TrajOptConfig, preset


def bench_trajopt(task: str = "Lift", skill: str | None = None, profile: str = "cpu", preset_name: str = "fast",
                  iterations: int | None = None, config_index: int = 0, split: str = "train", seed: int = 0,
                  reference_iterations: int | None = 0, progress: bool = False) -> dict[str, Any]:
    """Time one 50-step skill optimisation at ``profile`` with a preset's budget.

    Args:
        task: task name.
        skill: skill (default: the task's first skill).
        profile: simulator profile ('cpu').
        preset_name: 'fast' (default) or 'reference'.
        iterations: override the preset's iterations.
        config_index, split, seed: which configuration.
        reference_iterations: also run the reference settings for this many iterations on the same
            configuration and report its quality side by side (0 = skip, None = the full 200).
        progress: tqdm bars.

    Returns:
        {'task', 'skill', 'profile', 'preset', 'iterations', 'n_particles', 'horizon',
        'wall_s' (optimisation incl. settling), 'forward_s', 'backward_s', 'loss_s', 'metric_s',
        'per_iteration_s', 'normalized_improvement', 'best_iteration', 'setup_s' (env build + kernel
        compile/cache load), 'reference': {...same keys...} or None}.
    """
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.tasks import load_task
    from diffskill_ros.tasks.generators import make_configuration
    from diffskill_ros.trajopt.optimizer import settle, solve

    t0 = time.perf_counter()
    tc = load_task(task)
    skill = skill or tc.skills[0].name
    env = DoughEnv(tc, profile)
    conf = make_configuration(tc, split, config_index, seed, profile)
    # warm-up: build and compile forward + backward kernels outside the timed region
    env.reset(conf)
    settle(env, 1)
    import torch
    a = torch.zeros(2, tc.action_dim, dtype=torch.float64, requires_grad=True)
    st, _ = env.rollout(a)
    st[-1].x.sum().backward()
    setup = time.perf_counter() - t0

    def one(cfg: TrajOptConfig, name: str) -> dict[str, Any]:
        t = time.perf_counter()
        r = solve(env, conf, skill, cfg)
        wall = time.perf_counter() - t
        n_it = max(1, r.iterations)
        return {"preset": name, "iterations": r.iterations, "lr": cfg.lr, "schedule": cfg.schedule,
                "subsample": cfg.subsample, "step_stride": cfg.step_stride, "wall_s": wall,
                "forward_s": r.timings["forward"], "backward_s": r.timings["backward"], "loss_s": r.timings["loss"],
                "metric_s": r.timings["metric"], "per_iteration_s": r.timings["total"] / n_it,
                "normalized_improvement": r.normalized_improvement, "best_iteration": r.best_iteration,
                "best_loss": r.best_loss, "initial_loss": r.initial_loss,
                "ni_curve": [round(x, 4) for x in r.nis]}

    kw = {"progress": progress, **({} if iterations is None else {"iterations": iterations})}
    main = one(preset(preset_name, tc, **kw), preset_name)
    ref = None
    if reference_iterations != 0:
        rk = {"progress": progress, **({} if reference_iterations is None else {"iterations": reference_iterations})}
        ref = one(TrajOptConfig.reference(tc, **rk), "reference")
    return {"task": task, "skill": skill, "profile": profile, "n_particles": env.n_particles,
            "horizon": tc.horizon, "setup_s": setup, **main, "reference": ref}
