"""Trajectory optimisation through the differentiable simulator: demos, oracle baseline, benchmark.

- :class:`TrajOptConfig` (config.py): frozen optimiser settings, ``reference`` / ``fast`` presets.
- :class:`SkillObjective` (losses.py): Sinkhorn shape + contact + velocity terms, batched over steps.
- :func:`optimize_actions`, :func:`solve` (optimizer.py): Adam over (T, A) actions.
- :func:`reset_motion` (reset_motion.py): proportional controller back to the tools' start poses.
- :func:`trajopt_oracle` (oracle.py): the all-tools, full-state baseline for the evaluation harness.
- :func:`bench_trajopt` (bench.py): timing of one 50-step skill optimisation.
"""

from diffskill_ros._lazy import lazy_attributes

# Every name resolves on first use (PEP 562): the config alone (``EvalConfig``'s preset check,
# a CLI's ``--help``) then loads no torch, Taichi or renderer.
_WHERE = {"PRESETS": "config", "TrajOptConfig": "config", "preset": "config",
          "LossParts": "losses", "SkillObjective": "losses", "evaluated_steps": "losses",
          "TrajOptResult": "optimizer", "optimize_actions": "optimizer", "settle": "optimizer",
          "skill_mask": "optimizer", "solve": "optimizer", "reset_motion": "reset_motion",
          "trajopt_oracle": "oracle", "bench_trajopt": "bench"}
__all__ = list(_WHERE)
__getattr__ = lazy_attributes(__name__, _WHERE)
