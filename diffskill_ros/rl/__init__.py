"""Gymnasium environments and model-free RL baselines (SAC, TD3 with stable-baselines3).

Importing this package registers ``DiffSkill/<Task>-v0`` for the five tasks (see
:mod:`diffskill_ros.rl.envs`); it needs ``gymnasium``. Training, loading and the benchmark also
need ``stable-baselines3`` and are imported lazily::

    python -m diffskill_ros.rl --algo sac --task LiftSpread --tools all --steps 2000 --out runs/sac

    from diffskill_ros.rl import load_rl_policy
    policy = load_rl_policy("runs/sac")      # callable(obs dict) -> full action (A,)
"""

from __future__ import annotations

from typing import Any

from diffskill_ros.rl.envs import ENV_IDS, DiffSkillEnv, observation_from_images, register_envs, resolve_tools

__all__ = ["DiffSkillEnv", "ENV_IDS", "register_envs", "resolve_tools", "observation_from_images",
           "RLConfig", "train_rl", "load_rl_policy", "RLPolicy", "bench_gym", "DiffSkillCNNExtractor"]

_LAZY = {
    "RLConfig": "diffskill_ros.rl.config",
    "train_rl": "diffskill_ros.rl.train",
    "load_rl_policy": "diffskill_ros.rl.policy",
    "RLPolicy": "diffskill_ros.rl.policy",
    "bench_gym": "diffskill_ros.rl.bench",
    "DiffSkillCNNExtractor": "diffskill_ros.rl.features",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'diffskill_ros.rl' has no attribute {name!r}")
