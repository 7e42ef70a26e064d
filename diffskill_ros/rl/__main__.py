"""CLI: ``python -m diffskill_ros.rl --algo sac|td3 --task TASK [--tools all|TOOL] --steps N [--out DIR]``.

Defaults are :class:`~diffskill_ros.rl.config.RLConfig`'s (the reference's SAC/TD3 settings).
Prints the run summary as JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields

from diffskill_ros.rl.config import ALGOS, RLConfig


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(v) for v in s.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (every RLConfig field is an option)."""
    d = RLConfig()
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.rl",
                                description="Train a SAC or TD3 baseline (stable-baselines3) with the DiffSkill "
                                            "image encoder on a goal-conditioned RGB-D task.")
    p.add_argument("--algo", choices=ALGOS, default=d.algo)
    p.add_argument("--task", default=d.task, help="LiftSpread, GatherTransport, CutRearrange, Lift or Spread")
    p.add_argument("--tools", default=d.tools, help="'all' (default), a skill or a tool name (e.g. spatula)")
    p.add_argument("--steps", type=int, default=d.steps, help="total environment steps")
    p.add_argument("--out", default=None, help="run directory (default runs/rl/<algo>_<task>_<tools>_s<seed>)")
    p.add_argument("--profile", default=d.profile, help="simulation profile: cpu (default), tiny, paper")
    p.add_argument("--split", default=d.split)
    p.add_argument("--indices", type=_ints, default=None, help="train on these configuration indices, e.g. 0,1,2")
    p.add_argument("--config-seed", type=int, default=d.config_seed)
    p.add_argument("--obs-dtype", choices=("uint8", "float32"), default=d.obs_dtype)
    p.add_argument("--subsample", type=int, default=None, help="reward subsample size (default: the task's 500)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--n-envs", type=int, default=d.n_envs)
    p.add_argument("--lr", dest="learning_rate", type=float, default=d.learning_rate)
    p.add_argument("--gamma", type=float, default=d.gamma)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--buffer-size", type=int, default=d.buffer_size)
    p.add_argument("--learning-starts", type=int, default=d.learning_starts)
    p.add_argument("--tau", type=float, default=d.tau)
    p.add_argument("--train-freq", type=int, default=d.train_freq)
    p.add_argument("--gradient-steps", type=int, default=d.gradient_steps)
    p.add_argument("--net-arch", type=_ints, default=d.net_arch, help="MLP head sizes, e.g. 256,256")
    p.add_argument("--ent-coef", default=d.ent_coef, help="SAC: 'auto' or a number")
    p.add_argument("--action-noise", type=float, default=d.action_noise, help="TD3 exploration noise std")
    p.add_argument("--policy-delay", type=int, default=d.policy_delay)
    p.add_argument("--target-policy-noise", type=float, default=d.target_policy_noise)
    p.add_argument("--target-noise-clip", type=float, default=d.target_noise_clip)
    p.add_argument("--conv-channels", type=_ints, default=d.conv_channels)
    p.add_argument("--conv-strides", type=_ints, default=d.conv_strides, help="reference: 2,1,1,1")
    p.add_argument("--feature-dim", type=int, default=d.feature_dim)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="env steps (0 = final only)")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--eval-split", default=d.eval_split)
    p.add_argument("--threads", dest="num_threads", type=int, default=d.num_threads)
    p.add_argument("--no-tensorboard", dest="tensorboard", action="store_false")
    p.add_argument("--device", default=d.device)
    p.add_argument("--verbose", type=int, default=d.verbose)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse, train, print the summary; returns the exit code."""
    args = vars(build_parser().parse_args(argv))
    out = args.pop("out")
    names = {f.name for f in fields(RLConfig)}
    cfg = RLConfig(**{k: v for k, v in args.items() if k in names})
    if out is None:
        out = f"runs/rl/{cfg.algo}_{cfg.task}_{cfg.tools}_s{cfg.seed}"
    from diffskill_ros.rl.train import train_rl
    summary = train_rl(cfg, out)
    summary["out"] = str(out)
    json.dump({k: v for k, v in summary.items() if k != "eval"} | {"eval": {
        m: {k: v for k, v in e.items() if k != "per_config"} for m, e in summary["eval"].items()}},
        sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
