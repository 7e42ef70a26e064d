"""Throughput of the Gymnasium environments: env steps per second with rendering."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from diffskill_ros.rl.envs import DiffSkillEnv

__all__ = ["bench_gym"]


def _run(step_fn, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        step_fn()
    return time.perf_counter() - t0


def bench_gym(task: str = "LiftSpread", profile: str = "cpu", tools: str = "all", steps: int = 100,
              n_envs: int = 4, vector: str = "sync", obs_dtype: str = "float32", seed: int = 0,
              num_threads: int = 1, warmup: int = 3) -> dict[str, Any]:
    """Measure env steps/s (simulate + render observation + Sinkhorn reward) with random actions.

    Episodes auto-reset at the horizon (50 steps), so resets (configuration generation, goal
    render) are included in proportion.

    Args:
        task: task name.
        profile: simulation profile.
        tools: action space ('all', a skill or a tool).
        steps: timed steps of the single env; the vectorised env is timed for ``steps`` env steps
            in total (``steps // n_envs`` vector steps).
        n_envs: sub-environments of the vectorised env (0 = skip it).
        vector: 'sync' (gymnasium SyncVectorEnv, one process) or 'dummy' (SB3 DummyVecEnv).
        obs_dtype: 'float32' or 'uint8'.
        seed: seed of episodes and actions.
        num_threads: torch threads (the Sinkhorn reward).
        warmup: untimed steps first (kernel compilation happens at the first step of a process).

    Returns:
        ``{"task", "profile", "n_particles", "single": {"steps", "wall_s", "steps_per_s",
        "ms_per_step", "ms_sim", "ms_render", "ms_reward"}, "vectorized": {"kind", "n_envs",
        "env_steps", "wall_s", "env_steps_per_s"}}`` (``vectorized`` absent when ``n_envs`` is 0).
    """
    import torch
    torch.set_num_threads(num_threads)
    kw = dict(task=task, profile=profile, tools=tools, obs_dtype=obs_dtype)
    env = DiffSkillEnv(**kw)
    rng = np.random.default_rng(seed)

    def step_single():
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if term or trunc:
            env.reset()

    env.reset(seed=seed)
    for _ in range(warmup):
        step_single()
    env.reset(seed=seed)
    before = dict(env.timings)
    wall = _run(step_single, steps)
    spent = {k: env.timings[k] - before[k] for k in before}
    out: dict[str, Any] = {
        "task": task, "profile": profile, "tools": tools, "obs_dtype": obs_dtype,
        "n_particles": int(env.dough.n_particles), "num_threads": num_threads,
        "single": {"steps": steps, "wall_s": wall, "steps_per_s": steps / wall, "ms_per_step": 1e3 * wall / steps,
                   "ms_sim": 1e3 * spent["sim"] / steps, "ms_render": 1e3 * spent["render"] / steps,
                   "ms_reward": 1e3 * spent["reward"] / steps},
    }
    env.close()
    if n_envs > 0:
        n_vec = max(1, steps // n_envs)
        if vector == "sync":
            import gymnasium as gym
            venv = gym.vector.SyncVectorEnv([lambda: DiffSkillEnv(**kw) for _ in range(n_envs)])
            venv.reset(seed=seed)
            venv.action_space.seed(seed)
            step_vec = lambda: venv.step(venv.action_space.sample())  # noqa: E731
        elif vector == "dummy":
            from stable_baselines3.common.vec_env import DummyVecEnv
            venv = DummyVecEnv([lambda: DiffSkillEnv(**kw) for _ in range(n_envs)])
            venv.seed(seed)
            venv.reset()
            step_vec = lambda: venv.step(  # noqa: E731
                rng.uniform(-1, 1, (n_envs,) + venv.action_space.shape).astype(np.float32))
        else:
            raise ValueError(f"vector must be 'sync' or 'dummy', got {vector!r}")
        for _ in range(warmup):
            step_vec()
        wall = _run(step_vec, n_vec)
        venv.close()
        out["vectorized"] = {"kind": vector, "n_envs": n_envs, "vector_steps": n_vec, "env_steps": n_vec * n_envs,
                             "wall_s": wall, "env_steps_per_s": n_vec * n_envs / wall}
    return out
