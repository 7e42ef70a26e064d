"""Load a trained SAC/TD3 run as a plain policy for the evaluation harness (methods 'sac', 'td3')."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from diffskill_ros.data.normalize import Normalization
from diffskill_ros.rl.config import RLConfig
from diffskill_ros.rl.envs import observation_from_images, resolve_tools

__all__ = ["RLPolicy", "load_rl_policy", "find_model"]


def find_model(checkpoint_dir: str | os.PathLike) -> Path:
    """The model file of a run: ``model.zip``, else the checkpoint with the most steps.

    ``checkpoint_dir`` may also be a ``.zip`` file itself (its run directory is then its parent
    or grandparent, where ``config.json`` lives).
    """
    p = Path(checkpoint_dir)
    if p.is_file():
        return p
    if (p / "model.zip").is_file():
        return p / "model.zip"
    ckpts = list((p / "checkpoints").glob("model_*_steps.zip")) + list(p.glob("model_*_steps.zip"))
    if not ckpts:
        raise FileNotFoundError(f"no model.zip or checkpoints/model_<N>_steps.zip in {p}")
    return max(ckpts, key=lambda f: int(re.search(r"model_(\d+)_steps", f.name).group(1)))


class RLPolicy:
    """A trained SB3 actor as ``callable(obs) -> full simulator action (A,)``.

    Args:
        model: the loaded SB3 model.
        config: the run's RLConfig.

    Attributes:
        algo: 'sac' or 'td3'.
        task: the task name; ``tools``: the actuated tools; ``action_index``: their dims in the
            full action vector.
    """

    def __init__(self, model: Any, config: RLConfig) -> None:
        from diffskill_ros.tasks import load_task
        self.model, self.config = model, config
        self.algo, self.task_name = config.algo, config.task
        self.task = load_task(config.task)
        self.tools, _ = resolve_tools(self.task, config.tools)
        sl = self.task.action_slices()
        self.action_index = np.concatenate([np.arange(sl[t].start, sl[t].stop) for t in self.tools])
        self.norm = Normalization()

    def _prepare(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for k in ("observation", "desired_goal"):
            a = np.asarray(obs[k])
            want = self.config.obs_dtype
            if want == "uint8" and a.dtype != np.uint8:
                a = np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
            elif want == "float32" and a.dtype == np.uint8:
                a = a.astype(np.float32) / 255.0
            out[k] = a
        return out

    def predict(self, obs: Mapping[str, np.ndarray], deterministic: bool = True) -> np.ndarray:
        """Env action (k,) (or (B, k) for batched obs) in [-1, 1] for the run's tools.

        Args:
            obs: {'observation', 'desired_goal'}: (H, W, 4) or (B, H, W, 4), float32 in [0, 1] or
                uint8 (converted to what the model was trained on).
            deterministic: the actor's mean action (SAC) / no exploration noise (TD3).
        """
        a, _ = self.model.predict(self._prepare(obs), deterministic=deterministic)
        return np.asarray(a, np.float32)

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Full simulator action (A,) float32: the run's tools' dims from the actor, zeros elsewhere."""
        a = self.predict(obs)
        full = np.zeros(a.shape[:-1] + (self.task.action_dim,), np.float32)
        full[..., self.action_index] = a
        return full

    def observation(self, rgb: np.ndarray, depth: np.ndarray, goal_rgb: np.ndarray,
                    goal_depth: np.ndarray) -> dict[str, np.ndarray]:
        """Build the obs dict from DoughEnv renders (uint8 (H, W, 3), metric depth (H, W) metres)."""
        return {"observation": observation_from_images(rgb, depth, self.norm, self.config.obs_dtype),
                "desired_goal": observation_from_images(goal_rgb, goal_depth, self.norm, self.config.obs_dtype)}

    def make_env(self, **overrides: Any):
        """A :class:`~diffskill_ros.rl.envs.DiffSkillEnv` configured like the training run."""
        from diffskill_ros.rl.envs import DiffSkillEnv
        return DiffSkillEnv(**{**self.config.env_kwargs(), **overrides})


def load_rl_policy(checkpoint_dir: str | os.PathLike, device: str = "cpu") -> RLPolicy:
    """Load a run written by ``python -m diffskill_ros.rl`` (or :func:`~diffskill_ros.rl.train.train_rl`).

    Args:
        checkpoint_dir: the run directory (uses ``model.zip``, else the latest checkpoint), or a
            model ``.zip`` inside it.
        device: torch device.

    Returns:
        An :class:`RLPolicy`: ``policy(obs) -> full action (A,)``; ``policy.predict(obs)`` gives the
        env action; ``policy.algo`` is 'sac' or 'td3'.

    Raises:
        FileNotFoundError: no model or no ``config.json``.
    """
    from stable_baselines3 import SAC, TD3

    model_path = find_model(checkpoint_dir)
    run = next((d for d in (model_path.parent, model_path.parent.parent) if (d / "config.json").is_file()), None)
    if run is None:
        raise FileNotFoundError(f"no config.json next to {model_path} (or one folder up)")
    cfg = RLConfig.from_dict(json.loads((run / "config.json").read_text())["config"])
    cls = SAC if cfg.algo == "sac" else TD3
    # Inference only: the saved schedules are not needed (and may not unpickle across versions).
    model = cls.load(str(model_path), device=device,
                     custom_objects={"learning_rate": 0.0, "lr_schedule": lambda _: 0.0})
    return RLPolicy(model, cfg)
