"""Evaluation harness pieces (``python -m diffskill_ros.evaluate``): config, episodes, report."""

from diffskill_ros._lazy import lazy_attributes

# Resolved on first use (PEP 562): the config alone (``evaluate --help``) loads no simulator.
_WHERE = {"ABLATION_METHODS": "config", "MAIN_METHODS": "config", "METHOD_NOTES": "config", "METHODS": "config",
          "EvalConfig": "config", "Episode": "episode", "EpisodeRunner": "episode", "plan_summary": "episode",
          "score_frames": "episode"}
__all__ = sorted(_WHERE)
__getattr__ = lazy_attributes(__name__, _WHERE)
