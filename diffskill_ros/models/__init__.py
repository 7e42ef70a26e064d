"""Learned models of DiffSkill: RGB-D VAE, goal-conditioned policies, feasibility and reward heads.

Shared by offline training (:mod:`diffskill_ros.train`) and the planner / policy nodes, which load a
trained run with :func:`load_skill_models`.
"""

from diffskill_ros.models.checkpoint import CheckpointError, load_skill_models, read_checkpoint_info, save_checkpoint
from diffskill_ros.models.heads import FeasibilityEnsemble, FeasibilityPredictor, HeadConfig, RewardPredictor
from diffskill_ros.models.policy import GoalConditionedPolicy, PolicyConfig
from diffskill_ros.models.skill_set import SkillModels, SkillModelsConfig
from diffskill_ros.models.vae import RGBDVAE, VAEConfig

__all__ = [
    "CheckpointError", "FeasibilityEnsemble", "FeasibilityPredictor", "GoalConditionedPolicy", "HeadConfig", "PolicyConfig", "RGBDVAE",
    "RewardPredictor", "SkillModels", "SkillModelsConfig", "VAEConfig", "load_skill_models", "read_checkpoint_info",
    "save_checkpoint",
]
