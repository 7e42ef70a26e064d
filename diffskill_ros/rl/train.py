"""Train a SAC or TD3 baseline (stable-baselines3) on a DiffSkill task.

Run directory layout (``out``)::

    config.json            RLConfig (+ package versions)
    checkpoints/model_<steps>_steps.zip   every ``checkpoint_every`` env steps
    checkpoints/replay_buffer.pkl         the replay buffer at the latest checkpoint
    checkpoints/latest.json               which checkpoint is complete (written last)
    model.zip              the final model (what :func:`~diffskill_ros.rl.policy.load_rl_policy` loads)
    monitor/*.monitor.csv  one row per training episode: return r, length l, wall time t,
                           final normalized_improvement, is_success, diverged (SB3 Monitor)
    logs/progress.csv      SB3's training scalars (losses, entropy coefficient, fps, success rate,
                           rollout/normalized_improvement, ...)
    logs/events.out.tfevents.*   the same as TensorBoard events (only when tensorboard is installed)
    learning_curve.png     training episode return and final normalized improvement vs env steps
    summary.json           wall time, steps/s, deterministic evaluation vs a zero-action baseline

Resuming: every file is written atomically (temporary name, then ``os.replace``), and
``latest.json`` names a checkpoint only after its model and replay buffer are both on disk. Run
the same command again after a kill and training continues from that checkpoint, with the
model's weights, optimiser states, entropy coefficient, step count and replay buffer (the steps
after it are redone; the random streams restart, so a resumed run is not bitwise the uninterrupted
one). A larger ``steps`` extends a finished run the same way; any other change of settings is an
error (use a new ``out``). Monitor files of a resumed segment are ``<rank>-r<k>.monitor.csv``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from diffskill_ros.data.trajectory import atomic_write_bytes
from diffskill_ros.rl.config import RLConfig
from diffskill_ros.rl.envs import DiffSkillEnv

__all__ = ["train_rl", "make_model", "evaluate_policy", "read_monitor", "plot_learning_curve", "versions"]


def versions() -> dict[str, str]:
    """Versions of the packages a run depends on."""
    import gymnasium
    import stable_baselines3
    return {"gymnasium": gymnasium.__version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "numpy": np.__version__}


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, lambda f: f.write(json.dumps(obj, indent=2).encode()))


def _latest_checkpoint(out: Path) -> dict[str, Any] | None:
    """``checkpoints/latest.json`` when it names files that exist, else None."""
    f = out / "checkpoints" / "latest.json"
    if not f.is_file():
        return None
    try:
        latest = json.loads(f.read_text())
        ok = all((out / "checkpoints" / latest[k]).is_file() for k in ("model", "replay_buffer"))
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{f} is corrupt ({e}); delete it to start the run over") from e
    return latest if ok else None


def _check_same_run(out: Path, cfg: RLConfig) -> None:
    """A resume must use the saved settings (``steps`` may grow); raise ValueError otherwise."""
    saved = RLConfig.from_dict(json.loads((out / "config.json").read_text())["config"])
    a, b = saved.to_dict(), cfg.to_dict()
    diff = sorted(k for k in a if k != "steps" and a[k] != b[k])
    if diff:
        raise ValueError(f"{out} holds a run with other settings ({', '.join(f'{k}: {a[k]!r} -> {b[k]!r}' for k in diff)}); "
                         "use a new --out, or delete the directory to start over")


def _env_factory(cfg: RLConfig, rank: int, monitor_dir: Path | None, segment: int = 0) -> Callable[[], Any]:
    name = f"{rank}" if segment == 0 else f"{rank}-r{segment}"

    def make():
        from stable_baselines3.common.monitor import Monitor
        env = DiffSkillEnv(**cfg.env_kwargs())
        env.reset(seed=cfg.seed + rank)
        if monitor_dir is None:
            return Monitor(env, info_keywords=("normalized_improvement", "is_success", "diverged"))
        return Monitor(env, str(monitor_dir / name), info_keywords=("normalized_improvement", "is_success",
                                                                        "diverged"))
    return make


def _load_checkpoint(cfg: RLConfig, env, folder: Path, latest: dict[str, Any]):
    """The SB3 model of ``latest`` (weights, optimisers, step count) with its replay buffer, on ``env``."""
    from stable_baselines3 import SAC, TD3

    cls = SAC if cfg.algo == "sac" else TD3
    model = cls.load(str(folder / latest["model"]), env=env, device=cfg.device)
    model.load_replay_buffer(str(folder / latest["replay_buffer"]))
    if cfg.algo == "td3" and model.action_noise is None:
        model.action_noise = _action_noise(cfg, env.action_space.shape[0])
    return model


def _action_noise(cfg: RLConfig, n: int):
    """TD3's Gaussian exploration noise on n action dims (None when ``cfg.action_noise`` is 0)."""
    from stable_baselines3.common.noise import NormalActionNoise
    return NormalActionNoise(np.zeros(n), cfg.action_noise * np.ones(n)) if cfg.action_noise > 0 else None


def make_model(cfg: RLConfig, env, tensorboard_log: str | None = None):
    """The SB3 SAC/TD3 model of ``cfg`` on a (vectorised) env, with :class:`DiffSkillCNNExtractor`."""
    from stable_baselines3 import SAC, TD3

    from diffskill_ros.rl.features import DiffSkillCNNExtractor

    policy_kwargs = {
        "features_extractor_class": DiffSkillCNNExtractor,
        "features_extractor_kwargs": {"conv_channels": tuple(cfg.conv_channels),
                                      "conv_strides": tuple(cfg.conv_strides), "feature_dim": cfg.feature_dim},
        "net_arch": list(cfg.net_arch),
        "normalize_images": True,
    }
    common = dict(learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts,
                  batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma, train_freq=cfg.train_freq,
                  gradient_steps=cfg.gradient_steps, policy_kwargs=policy_kwargs, seed=cfg.seed, device=cfg.device,
                  verbose=cfg.verbose, tensorboard_log=tensorboard_log,
                  replay_buffer_kwargs={"handle_timeout_termination": True})
    if cfg.algo == "sac":
        ent = cfg.ent_coef if cfg.ent_coef.startswith("auto") else float(cfg.ent_coef)
        return SAC("MultiInputPolicy", env, ent_coef=ent, **common)
    return TD3("MultiInputPolicy", env, action_noise=_action_noise(cfg, env.action_space.shape[0]), policy_delay=cfg.policy_delay,
               target_policy_noise=cfg.target_policy_noise, target_noise_clip=cfg.target_noise_clip, **common)


def evaluate_policy(policy: Callable[[dict], np.ndarray] | None, env: DiffSkillEnv, indices: list[int],
                    seed: int = 0) -> dict[str, Any]:
    """Run one episode per configuration index.

    Args:
        policy: obs dict -> env action (k,); None = zero actions (the do-nothing baseline).
        env: the environment (its split is used).
        indices: configuration indices of the split.
        seed: episode seed (fixes the metric subsample).

    Returns:
        ``{"normalized_improvement_mean", "..._std", "success_rate", "return_mean", "per_config": [...]}``.
    """
    rows = []
    for i in indices:
        obs, info = env.reset(seed=seed, options={"index": int(i)})
        ret, done = 0.0, False
        while not done:
            a = np.zeros(env.action_space.shape, np.float32) if policy is None else policy(obs)
            obs, r, term, trunc, info = env.step(a)
            ret += r
            done = term or trunc
        rows.append({"index": int(i), "stage": info["stage"], "return": float(ret),
                     "normalized_improvement": info["normalized_improvement"], "is_success": info["is_success"],
                     "diverged": info["diverged"], "steps": info["step"]})
    ni = np.array([r["normalized_improvement"] for r in rows])
    return {"normalized_improvement_mean": float(ni.mean()) if len(ni) else float("nan"),
            "normalized_improvement_std": float(ni.std()) if len(ni) else float("nan"),
            "success_rate": float(np.mean([r["is_success"] for r in rows])) if rows else float("nan"),
            "return_mean": float(np.mean([r["return"] for r in rows])) if rows else float("nan"),
            "per_config": rows}


def read_monitor(monitor_dir: str | os.PathLike) -> list[dict[str, float]]:
    """Episodes from SB3 Monitor CSVs (resumed segments included), in wall-clock order, with
    cumulative ``timesteps``; ``t`` stays seconds since its own file's start."""
    rows: list[dict[str, float]] = []
    for f in sorted(Path(monitor_dir).glob("*.monitor.csv")):
        lines = f.read_text().splitlines()
        if len(lines) < 2:
            continue
        try:
            t_start = float(json.loads(lines[0].lstrip("#")).get("t_start", 0.0))
        except (ValueError, AttributeError):
            t_start = 0.0
        header = lines[1].split(",")
        for line in lines[2:]:
            vals = line.split(",")
            if len(vals) != len(header):
                continue
            row = {k: (1.0 if v == "True" else 0.0 if v == "False" else float(v)) for k, v in zip(header, vals)}
            row["_wall"] = t_start + row.get("t", 0.0)
            rows.append(row)
    rows.sort(key=lambda r: r["_wall"])
    total = 0.0
    for r in rows:
        del r["_wall"]
        total += r["l"]
        r["timesteps"] = total
    return rows


def plot_learning_curve(episodes: list[dict[str, float]], out_png: str | os.PathLike, title: str = "",
                        evals: dict[str, dict[str, Any]] | None = None, learning_starts: int | None = None) -> None:
    """Two panels vs env steps: episode return and final normalized improvement (dots + moving mean).

    ``evals`` (name -> :func:`evaluate_policy` result) are drawn as horizontal lines on the
    normalized-improvement panel; ``learning_starts`` as a vertical line (end of random warm-up).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.array([e["timesteps"] for e in episodes])
    for ax, key, label in ((axes[0], "r", "episode return"), (axes[1], "normalized_improvement",
                                                             "final normalized improvement")):
        y = np.array([e.get(key, np.nan) for e in episodes])
        if len(y):
            ax.plot(x, y, ".", alpha=0.4, label="episodes")
            k = min(10, len(y) // 5)
            if k > 1:
                ax.plot(x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid"), "-", label=f"mean of {k}")
        if learning_starts:
            ax.axvline(learning_starts, color="grey", lw=0.8, ls=":", label="learning starts")
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for name, ev in (evals or {}).items():
        axes[1].axhline(ev["normalized_improvement_mean"], ls="--", color="k" if name == "zero_action" else "C3",
                        label=f"eval {name}: {ev['normalized_improvement_mean']:.3f}")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(title or "learning curve")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def train_rl(cfg: RLConfig, out: str | os.PathLike) -> dict[str, Any]:
    """Train, checkpoint, evaluate and plot one run (see the module docstring for the layout).

    Args:
        cfg: the run settings.
        out: run directory (created).

    Returns:
        The summary written to ``summary.json``.
    """
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(cfg.num_threads)
    out = Path(out)
    for sub in ("checkpoints", "monitor", "logs"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    latest = _latest_checkpoint(out)
    if latest is not None:
        _check_same_run(out, cfg)
    segment = len(list((out / "monitor").glob("0*.monitor.csv"))) if latest is not None else 0
    _write_json(out / "config.json", {"config": cfg.to_dict(), "versions": versions()})

    env = DummyVecEnv([_env_factory(cfg, r, out / "monitor", segment) for r in range(cfg.n_envs)])
    use_tb = cfg.tensorboard and importlib.util.find_spec("tensorboard") is not None
    if latest is None:
        model = make_model(cfg, env)
    else:
        model = _load_checkpoint(cfg, env, out / "checkpoints", latest)
        if (out / "logs" / "progress.csv").is_file():  # SB3's csv logger truncates; keep the earlier segment
            os.replace(out / "logs" / "progress.csv", out / "logs" / f"progress.{segment - 1}.csv")
    resumed_from = model.num_timesteps
    model.set_logger(configure(str(out / "logs"), (["stdout"] if cfg.verbose else []) + ["csv"]
                               + (["tensorboard"] if use_tb else [])))

    class _NICallback(BaseCallback):
        """Logs the final normalized improvement of finished episodes (rollout/normalized_improvement)."""

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"]):
                if done and "normalized_improvement" in info:
                    self.logger.record_mean("rollout/normalized_improvement", info["normalized_improvement"])
            return True

    class _Checkpoint(BaseCallback):
        """Model + replay buffer every ``checkpoint_every`` env steps, atomically, then latest.json."""

        def __init__(self, every: int, folder: Path):
            super().__init__()
            self.every, self.folder = every, folder

        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if n % self.every < cfg.n_envs and n > resumed_from:
                name = f"model_{n}_steps.zip"
                atomic_write_bytes(self.folder / name, self.model.save)  # SB3 savers take a file object
                atomic_write_bytes(self.folder / "replay_buffer.pkl", self.model.save_replay_buffer)
                _write_json(self.folder / "latest.json", {"steps": int(n), "model": name,
                                                          "replay_buffer": "replay_buffer.pkl"})
            return True

    callbacks: list[BaseCallback] = [_NICallback()]
    if cfg.checkpoint_every:
        callbacks.append(_Checkpoint(cfg.checkpoint_every, out / "checkpoints"))
    t0 = time.perf_counter()
    if cfg.steps > resumed_from:
        model.learn(total_timesteps=cfg.steps - resumed_from, callback=CallbackList(callbacks),
                    reset_num_timesteps=latest is None, progress_bar=False)
    train_s = time.perf_counter() - t0
    atomic_write_bytes(out / "model.zip", model.save)
    timings = {k: sum(e.get_wrapper_attr("timings")[k] for e in env.envs) for k in ("sim", "render", "reward")}
    env.close()

    evals: dict[str, dict[str, Any]] = {}
    eval_s = 0.0
    if cfg.eval_episodes:
        t0 = time.perf_counter()
        ev_env = DiffSkillEnv(**cfg.env_kwargs(split=cfg.eval_split))
        idx = list(range(min(cfg.eval_episodes, len(ev_env.indices))))
        evals[cfg.algo] = evaluate_policy(lambda o: model.predict(o, deterministic=True)[0], ev_env, idx, cfg.seed)
        evals["zero_action"] = evaluate_policy(None, ev_env, idx, cfg.seed)
        ev_env.close()
        eval_s = time.perf_counter() - t0

    episodes = read_monitor(out / "monitor")
    plot_learning_curve(episodes, out / "learning_curve.png",
                        f"{cfg.algo.upper()} {cfg.task} tools={cfg.tools} profile={cfg.profile}", evals,
                        cfg.learning_starts)
    last = episodes[-10:]
    summary = {
        "algo": cfg.algo, "task": cfg.task, "tools": cfg.tools, "profile": cfg.profile, "steps": cfg.steps,
        "resumed_from_steps": int(resumed_from), "segments": segment + 1, "train_wall_s": train_s,
        "env_steps_per_s": (cfg.steps - resumed_from) / train_s if train_s > 0 else float("nan"),
        "env_time_s": timings, "eval_wall_s": eval_s, "episodes": len(episodes),
        "last10_train_return_mean": float(np.mean([e["r"] for e in last])) if last else None,
        "last10_train_normalized_improvement_mean":
            float(np.mean([e["normalized_improvement"] for e in last])) if last else None,
        "eval": evals, "tensorboard": use_tb, "versions": versions(),
    }
    _write_json(out / "summary.json", summary)
    return summary
