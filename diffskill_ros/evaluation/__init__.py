"""Evaluation harness pieces (``python -m diffskill_ros.evaluate``): config, episodes, report."""

from diffskill_ros.evaluation.config import ABLATION_METHODS, MAIN_METHODS, METHOD_NOTES, METHODS, EvalConfig
from diffskill_ros.evaluation.episode import Episode, EpisodeRunner, plan_summary, score_frames

__all__ = ["ABLATION_METHODS", "MAIN_METHODS", "METHODS", "METHOD_NOTES", "EvalConfig", "Episode", "EpisodeRunner",
           "plan_summary", "score_frames"]
