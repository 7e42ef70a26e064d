"""Planner and policy timings (``python -m diffskill_ros.bench planner|policy [--json]``)."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch


def _models(task: str | None, models_dir: str | None):
    """(task name, models): ``models_dir``'s models and their task, or untrained heads of ``task``'s
    layout (LiftSpread if None).

    Raises:
        ValueError: ``task`` names another task than the models were trained for (a timing of the
            wrong horizon and tools, reported under the wrong name).
    """
    from diffskill_ros.models import SkillModels, SkillModelsConfig, load_skill_models
    from diffskill_ros.tasks import load_task

    if models_dir:
        models = load_skill_models(models_dir)
        if task is not None and task != models.config.task:
            raise ValueError(f"{models_dir} holds {models.config.task} models, not {task}'s: "
                             f"leave out --task or name {models.config.task}")
        return models.config.task, models
    t = load_task(task or "LiftSpread")
    sl = t.action_slices()
    names = tuple(x.name for x in t.actuated_tools)
    torch.manual_seed(0)
    return t.name, SkillModels(SkillModelsConfig(t.name, names, tuple((sl[n].start, sl[n].stop) for n in names))).eval()


def bench_planner(task: str | None = None, models_dir: str | None = None, n_seeds: int = 1000,
                  iterations: int = 500, threads: int = 1, dtype: str = "auto", horizon: int = 0,
                  fused: bool = True) -> dict[str, Any]:
    """Wall time of one full plan (all K^H sequences, N seeds x iterations Adam steps).

    Args:
        task: task name (tool count and default horizon); models are untrained unless
            ``models_dir`` is given (timing does not depend on the weights). None: the models'
            task, or LiftSpread without ``models_dir``.
        models_dir: a training run directory to time instead, with the planner settings its
            ``planner.json`` names (objective, latent prior, rerank), as planner_node and
            ``evaluate`` run it; without it, the reference's.
        n_seeds, iterations: planner settings (reference 1000 x 500).
        threads: torch CPU threads.
        dtype: planner precision ('auto', 'float32', 'bfloat16').
        horizon: H (0 = the task's num_stages).
        fused: PlannerConfig.fused (False times the autograd path).

    Returns:
        Figures: seconds per tool sequence (its share of the search plus the rerank), total,
        Adam steps per second, the precision and the bundle settings used.
    """
    from diffskill_ros.planning.config import PlannerConfig, bundle_auto, resolve_for_run
    from diffskill_ros.planning.search import plan_with_models
    from diffskill_ros.tasks import load_task

    torch.set_num_threads(int(threads))
    task, models = _models(task, models_dir)
    H = horizon or load_task(task).num_stages
    cfg = PlannerConfig(horizon=H, n_seeds=n_seeds, iterations=iterations, dtype=dtype, fused=fused)
    if models_dir:  # what planner_node runs with this bundle
        cfg = resolve_for_run(bundle_auto(cfg), models_dir)
    g = torch.Generator().manual_seed(0)
    obs, goal = torch.rand(1, 4, 64, 64, generator=g), torch.rand(1, 4, 64, 64, generator=g)
    plan_with_models(models, obs, goal, dataclasses.replace(cfg, n_seeds=8, iterations=2))
    res = plan_with_models(models, obs, goal, cfg)
    S = len(res.sequences)
    return {"task": task, "n_tools": models.config.n_tools, "horizon": H, "sequences": S, "n_seeds": n_seeds,
            "iterations": iterations, "threads": threads, "dtype": res.dtype,
            "gradients": "fused" if fused and res.dtype == "float32" else "autograd",
            "objective": cfg.objective, "latent_prior": cfg.latent_prior, "rerank": cfg.rerank,
            "planning_s_per_sequence": res.time_per_sequence_s, "planning_s_total": res.planning_time_s,
            "seed_steps_per_s": S * n_seeds * iterations / res.planning_time_s,
            "head_hidden": list(models.config.head.hidden), "target_s_per_sequence": 10.0}


def bench_policy(task: str | None = None, models_dir: str | None = None, steps: int = 200,
                 threads: int = 1) -> dict[str, Any]:
    """Milliseconds per policy step: image normalisation + one per-tool policy forward (batch 1).

    Args:
        task: task name (untrained models of its layout unless ``models_dir``; None: the models'
            task, or LiftSpread).
        models_dir: a training run directory to time instead.
        steps: timed steps (after 10 warm-up steps).
        threads: torch CPU threads.
    """
    from diffskill_ros.planning.execute import models_policy

    torch.set_num_threads(int(threads))
    task, models = _models(task, models_dir)
    policy = models_policy(models)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 1.2, (64, 64)).astype(np.float32)
    goal = models.observation(rgb, depth)[None]
    times = []
    for i in range(steps + 10):
        t0 = time.perf_counter()
        policy(i % models.config.n_tools, models.observation(rgb, depth)[None], goal)
        times.append(time.perf_counter() - t0)
    ms = np.array(times[10:]) * 1e3
    return {"task": task, "threads": threads, "steps": steps, "policy_ms_per_step_median": float(np.median(ms)),
            "policy_ms_per_step_p95": float(np.percentile(ms, 95)), "target_ms_per_step": 5.0,
            "policy_strides": list(models.config.policy.conv_strides)}
