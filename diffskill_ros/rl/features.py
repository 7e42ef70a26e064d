"""Stable-Baselines3 features extractor with the DiffSkill policy's image encoder.

The encoder is the models package's own (:class:`~diffskill_ros.models.policy.GoalConditionedPolicy`
``.encoder``, the reference ``CNNActor`` trunk): the current and goal RGB-D images are concatenated
to 8 channels, go through 3 x 3 convolutions (32 filters; strides 2, 2, 2, 1 by default, the
reference's 2, 1, 1, 1 on request), a linear layer to ``feature_dim`` (64), LayerNorm and tanh.
SAC/TD3 put their MLP heads (256-256, reference section 6) on these features.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from diffskill_ros.models.policy import GoalConditionedPolicy, PolicyConfig

__all__ = ["DiffSkillCNNExtractor"]


class DiffSkillCNNExtractor(BaseFeaturesExtractor):
    """(observation (B, 4, H, W) or (B, H, W, 4), desired_goal likewise) -> features (B, feature_dim).

    Inputs arrive in [0, 1]: float32 observations are already normalised, uint8 ones are divided by
    255 by SB3's ``preprocess_obs`` (which also transposes them channels-first, VecTransposeImage).

    Args:
        observation_space: the env's Dict space with 'observation' and 'desired_goal'.
        conv_channels: channels of the 3 x 3 convolutions.
        conv_strides: their strides.
        feature_dim: output features (reference 64).
    """

    def __init__(self, observation_space: gym.spaces.Dict, conv_channels: tuple[int, ...] = (32, 32, 32, 32),
                 conv_strides: tuple[int, ...] = (2, 2, 2, 1), feature_dim: int = 64) -> None:
        super().__init__(observation_space, features_dim=int(feature_dim))
        shape = observation_space["observation"].shape
        if observation_space["desired_goal"].shape != shape or len(shape) != 3:
            raise ValueError(f"need matching (H, W, C) / (C, H, W) image spaces, got {observation_space}")
        self.channels_last = shape[-1] in (3, 4) and shape[0] not in (3, 4)
        c, h, w = (shape[2], shape[0], shape[1]) if self.channels_last else shape
        if h != w:
            raise ValueError(f"square images expected, got {shape}")
        cfg = PolicyConfig(action_dim=1, image_size=int(h), in_channels=2 * int(c),
                           conv_channels=tuple(int(v) for v in conv_channels),
                           conv_strides=tuple(int(v) for v in conv_strides), feature_dim=int(feature_dim))
        # The encoder trunk of the DiffSkill policy, not a copy of its code (its heads are dropped).
        self.encoder = GoalConditionedPolicy(cfg).encoder

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """Encode the (observation, goal) pair; see the class docstring for shapes."""
        o, g = observations["observation"], observations["desired_goal"]
        if self.channels_last:
            o, g = o.permute(0, 3, 1, 2), g.permute(0, 3, 1, 2)
        return self.encoder(torch.cat([o, g], dim=1).float())
