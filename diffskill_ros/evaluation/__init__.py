"""Evaluation harness pieces (``python -m diffskill_ros.evaluate``): config, episodes, report."""

import importlib

# Resolved on first use (PEP 562): the config alone (``evaluate --help``) loads no simulator.
_WHERE = {"ABLATION_METHODS": "config", "MAIN_METHODS": "config", "METHOD_NOTES": "config", "METHODS": "config",
          "EvalConfig": "config", "Episode": "episode", "EpisodeRunner": "episode", "plan_summary": "episode",
          "score_frames": "episode"}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
