"""Trajectory optimisation through the differentiable simulator: demos, oracle baseline, benchmark.

- :class:`TrajOptConfig` (config.py): frozen optimiser settings, ``reference`` / ``fast`` presets.
- :class:`SkillObjective` (losses.py): Sinkhorn shape + contact + velocity terms, batched over steps.
- :func:`optimize_actions`, :func:`solve` (optimizer.py): Adam over (T, A) actions.
- :func:`reset_motion` (reset_motion.py): proportional controller back to the tools' start poses.
- :func:`trajopt_oracle` (oracle.py): the all-tools, full-state baseline for the evaluation harness.
- :func:`bench_trajopt` (bench.py): timing of one 50-step skill optimisation.
"""

from diffskill_ros.trajopt.config import PRESETS, TrajOptConfig, preset
from diffskill_ros.trajopt.losses import LossParts, SkillObjective, evaluated_steps
from diffskill_ros.trajopt.optimizer import TrajOptResult, optimize_actions, settle, skill_mask, solve

__all__ = ["PRESETS", "TrajOptConfig", "preset", "LossParts", "SkillObjective", "evaluated_steps",
           "TrajOptResult", "optimize_actions", "settle", "skill_mask", "solve", "reset_motion",
           "trajopt_oracle", "bench_trajopt"]


def __getattr__(name):  # lazy: these pull in the renderer / tqdm only when used
    if name == "reset_motion":
        from diffskill_ros.trajopt.reset_motion import reset_motion
        return reset_motion
    if name == "trajopt_oracle":
        from diffskill_ros.trajopt.oracle import trajopt_oracle
        return trajopt_oracle
    if name == "bench_trajopt":
        from diffskill_ros.trajopt.bench import bench_trajopt
        return bench_trajopt
    raise AttributeError(name)
