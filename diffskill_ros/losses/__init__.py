"""Losses and metrics (torch): Sinkhorn shape distance, tool-to-dough contact term, normalized improvement."""

from diffskill_ros.losses.contact import (TorchPose, collider_sdf, contact_loss, contact_mask, contact_weights,
                                          min_sdf_per_tool, start_pose, tool_colliders)
from diffskill_ros.losses.metrics import ShapeMetric, normalized_improvement, success
from diffskill_ros.losses.sinkhorn import loss_kwargs, sinkhorn_distance, subsample_indices

__all__ = ["sinkhorn_distance", "subsample_indices", "loss_kwargs", "contact_loss", "contact_mask", "contact_weights",
           "min_sdf_per_tool", "collider_sdf", "tool_colliders", "start_pose", "TorchPose",
           "normalized_improvement", "success", "ShapeMetric"]
