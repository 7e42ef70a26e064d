"""Frozen settings of an RL baseline run (SAC or TD3), with the reference's defaults (section 6)."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["RLConfig", "ALGOS"]

ALGOS = ("sac", "td3")


@dataclass(frozen=True)
class RLConfig:
    """One SAC/TD3 run: environment, algorithm hyper-parameters, encoder, logging.

    Defaults follow the reference's SAC/TD3 (PlasticineLab's, reference section 6) where they
    apply: lr 3e-4, gamma 0.99, batch 256, tau 0.005, 2500 warm-up steps, MLP heads 256-256, TD3
    exploration noise 0.1, target noise 0.2 clipped at 0.5, policy delay 2. Two deliberate changes:

    * ``buffer_size`` 10 000 transitions instead of 1e6: the reference stored 3624-float states;
      one transition here holds four 64 x 64 x 4 images (observation, goal, next observation,
      next goal) = 64 KiB as uint8 (256 KiB as float32), so 1e6 would need 61 GiB. 10 000 uint8
      transitions are 0.6 GiB, affordable on a shared 24 GiB machine; the buffer then holds the
      last 200 episodes.
    * ``obs_dtype`` 'uint8' for the same reason (see :mod:`diffskill_ros.rl.envs`).

    Args:
        algo: 'sac' or 'td3'.
        task: task name.
        tools: 'all', a skill or a tool name (the action space).
        profile: simulation profile ('cpu', 'tiny', 'paper').
        split: configuration split trained on.
        indices: configuration indices trained on (None = the whole split).
        config_seed: dataset seed of the configurations.
        obs_dtype: 'uint8' or 'float32'.
        subsample: reward/metric subsample size (None = the task's, 500).
        steps: total environment steps (over all envs).
        seed: RNG seed of the algorithm and the episodes.
        n_envs: environments stepped together (DummyVecEnv).
        learning_rate: Adam learning rate of actor and critics.
        gamma: discount.
        batch_size: minibatch size.
        buffer_size: replay buffer capacity, transitions.
        learning_starts: random-action warm-up steps before learning.
        tau: target network soft-update rate.
        train_freq: environment steps between updates.
        gradient_steps: gradient steps per update.
        net_arch: hidden sizes of the actor and critic MLP heads.
        ent_coef: SAC entropy coefficient ('auto' = learned, or a number as a string).
        action_noise: TD3 Gaussian exploration noise std (actions in [-1, 1]).
        policy_delay: TD3 actor update delay.
        target_policy_noise: TD3 target smoothing noise std.
        target_noise_clip: TD3 target noise clip.
        conv_channels: encoder conv channels.
        conv_strides: encoder conv strides (reference 2, 1, 1, 1; default 2, 2, 2, 1, ~6x cheaper).
        feature_dim: encoder output features.
        checkpoint_every: environment steps between checkpoints (0 = only the final model).
        eval_episodes: deterministic evaluation episodes at the end (0 = none).
        eval_split: split of the evaluation configurations (indices 0..eval_episodes-1).
        num_threads: torch threads.
        tensorboard: write TensorBoard logs when the tensorboard package is installed.
        device: torch device ('cpu' or 'cuda').
        verbose: SB3 verbosity (0 quiet, 1 progress table on stdout).
    """

    algo: str = "sac"
    task: str = "LiftSpread"
    tools: str = "all"
    profile: str = "cpu"
    split: str = "train"
    indices: tuple[int, ...] | None = None
    config_seed: int = 0
    obs_dtype: str = "uint8"
    subsample: int | None = None
    steps: int = 10_000
    seed: int = 0
    n_envs: int = 1
    learning_rate: float = 3e-4
    gamma: float = 0.99
    batch_size: int = 256
    buffer_size: int = 10_000
    learning_starts: int = 2500
    tau: float = 0.005
    train_freq: int = 1
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (256, 256)
    ent_coef: str = "auto"
    action_noise: float = 0.1
    policy_delay: int = 2
    target_policy_noise: float = 0.2
    target_noise_clip: float = 0.5
    conv_channels: tuple[int, ...] = (32, 32, 32, 32)
    conv_strides: tuple[int, ...] = (2, 2, 2, 1)
    feature_dim: int = 64
    checkpoint_every: int = 1000
    eval_episodes: int = 5
    eval_split: str = "val"
    num_threads: int = 1
    tensorboard: bool = True
    device: str = "cpu"
    verbose: int = 0

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.obs_dtype not in ("uint8", "float32"):
            raise ValueError(f"obs_dtype must be 'uint8' or 'float32', got {self.obs_dtype!r}")
        for name in ("steps", "n_envs", "batch_size", "buffer_size", "train_freq", "feature_dim", "num_threads",
                     "policy_delay"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("learning_starts", "checkpoint_every", "eval_episodes", "gradient_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (0.0 < self.gamma <= 1.0 and 0.0 < self.tau <= 1.0 and self.learning_rate > 0):
            raise ValueError("need 0 < gamma <= 1, 0 < tau <= 1 and learning_rate > 0")
        if self.ent_coef != "auto" and not self.ent_coef.startswith("auto_"):
            float(self.ent_coef)  # raises on nonsense

    def env_kwargs(self, split: str | None = None, indices: tuple[int, ...] | None = None) -> dict[str, Any]:
        """Keyword arguments of :class:`~diffskill_ros.rl.envs.DiffSkillEnv` for this run."""
        return {"task": self.task, "tools": self.tools, "split": split or self.split, "profile": self.profile,
                "config_seed": self.config_seed, "indices": self.indices if split is None else indices,
                "obs_dtype": self.obs_dtype, "subsample": self.subsample}

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RLConfig":
        """Inverse of :meth:`to_dict`; unknown keys are rejected, lists become tuples."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown RLConfig keys {sorted(unknown)}")
        hints = typing.get_type_hints(cls)
        out = {}
        for k, v in d.items():
            out[k] = tuple(v) if isinstance(v, list) else v
            if hints[k] is float and isinstance(v, int):
                out[k] = float(v)
        return cls(**out)
