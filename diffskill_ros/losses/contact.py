"""Tool-to-dough contact term (torch, differentiable), with torch twins of ``sim/sdf.py``.

The contact term pulls each masked tool towards the dough (the paper's lambda term):

    L_contact = weight * sum_k mask_k * max(d_k, 0)^power,    d_k = min_p phi_k(p)

``phi_k`` is tool k's signed distance (metres, negative inside) and the minimum runs over the
particles. For the gripper ``d_k`` is the sum over its two fingers of ``max(min_p phi_f(p), 0)``,
so the term is zero only when *both* fingers touch the dough (our reading of the original's
"sum of the two fingers' SDFs"). ``power`` is 2 in the original's non-cut tasks (weight 1e-3);
its CutRearrange knife term was unsquared (power 1, weight 1): ``LossConfig.contact_terms``
gives a tool its own weight and power.

Collider kinds and sizes follow ``sim/sdf.py`` (BOX (hx, hy, hz), CAPSULE (half_length, radius)
along local z, KNIFE (hx, hy, hz, edge_half_angle) with the wedge edge at local y = -hy);
poses are position (3,) + unit quaternion (w, x, y, z), ``world = R(q) local + pos``.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import torch

from diffskill_ros.config import DEFAULT_CONTACT_POWER, LossConfig, TaskConfig, ToolSpec

from diffskill_ros.sim.geometry import BOX, CAPSULE, KNIFE, collider_parts  # noqa: F401 - BOX.. re-exported
_EPS = 1e-20


class TorchPose(NamedTuple):
    """A tool pose as tensors: pos (B?, 3) metres, quat (B?, 4) wxyz, gap (B?,) metres (grippers)."""

    pos: torch.Tensor
    quat: torch.Tensor
    gap: torch.Tensor | None = None


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (w, x, y, z) order (normalised here)."""
    q = q / torch.sqrt((q * q).sum(-1, keepdim=True) + _EPS)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _norm(v: torch.Tensor) -> torch.Tensor:
    # sqrt(|v|^2 + 1e-20), like Taichi's norm(1e-20): finite gradient at v = 0.
    return torch.sqrt((v * v).sum(-1) + _EPS)


def sdf_box_local(p: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """SDF (...,) of a box with half-extents ``half`` (3,) at local points p (..., 3)."""
    q = p.abs() - half
    return _norm(q.clamp_min(0.0)) + q.max(-1).values.clamp_max(0.0)


def sdf_capsule_local(p: torch.Tensor, half_len: float | torch.Tensor, radius: float | torch.Tensor) -> torch.Tensor:
    """SDF (...,) of a capsule along local z (segment half length, radius) at local points p (..., 3)."""
    z = torch.clamp(p[..., 2], -half_len, half_len)
    d = torch.stack([p[..., 0], p[..., 1], p[..., 2] - z], -1)
    return _norm(d) - radius


def sdf_knife_local(p: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """SDF (...,) of the knife: box ``size[:3]`` intersected with a wedge whose edge is at y = -hy."""
    box = sdf_box_local(p, size[:3])
    a = size[3]
    wedge = p[..., 0].abs() * torch.cos(a) - (p[..., 1] + size[1]) * torch.sin(a)
    return torch.maximum(box, wedge)


def collider_sdf(kind: int, size, pos: torch.Tensor, quat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """SDF of a posed collider at world points; the torch twin of ``sdf.sdf_numpy``.

    Args:
        kind: BOX, CAPSULE or KNIFE.
        size: 4 floats (see module docstring), sequence or tensor.
        pos: (3,) or (B, 3) collider position, metres.
        quat: (4,) or (B, 4) orientation (w, x, y, z).
        x: (N, 3) or (B, N, 3) world points, metres.

    Returns:
        (N,) or (B, N) signed distances, metres.
    """
    size = torch.as_tensor(size, dtype=x.dtype, device=x.device)
    r = quat_to_matrix(quat.to(x.dtype))                       # (B?, 3, 3)
    p = (x - pos.to(x.dtype).unsqueeze(-2)) @ r                # R^T (x - pos), row-vector form
    if kind == BOX:
        return sdf_box_local(p, size[:3])
    if kind == CAPSULE:
        return sdf_capsule_local(p, size[0], size[1])
    if kind == KNIFE:
        return sdf_knife_local(p, size)
    raise ValueError(f"unknown collider kind {kind}")


def tool_colliders(tool: ToolSpec, pose: TorchPose) -> list[tuple[int, tuple[float, ...], torch.Tensor, torch.Tensor]]:
    """The colliders (kind, size4, pos, quat) of a tool at a torch pose; the gripper gives two fingers.

    Gripper fingers sit at ``pos +- R(quat) (0, 0, gap / 2)`` (gap defaults to the spec's initial gap).
    """
    parts = collider_parts(tool)
    if tool.shape != "gripper":
        return [(c.kind, c.size, pose.pos, pose.quat) for c in parts]
    gap = pose.gap if pose.gap is not None else torch.tensor(tool.gap[0], dtype=pose.pos.dtype)
    gap = torch.as_tensor(gap, dtype=pose.pos.dtype)
    axis = quat_to_matrix(pose.quat)[..., :, 2]            # local z in world, (B?, 3)
    off = 0.5 * gap.unsqueeze(-1) * axis
    return [(c.kind, c.size, pose.pos + c.finger * off, pose.quat) for c in parts]


def start_pose(tool: ToolSpec, pos=None, dtype: torch.dtype = torch.float32) -> TorchPose:
    """A tool's start pose as a :class:`TorchPose` (``pos`` overrides ``init_pos``, e.g. a configuration's)."""
    p = torch.as_tensor(tool.init_pos if pos is None else pos, dtype=dtype)
    return TorchPose(p, torch.as_tensor(tool.init_quat, dtype=dtype),
                     torch.as_tensor(tool.gap[0], dtype=dtype) if tool.shape == "gripper" else None)


def min_sdf_per_tool(x: torch.Tensor, tools: Sequence[ToolSpec], poses: Mapping[str, TorchPose]) -> torch.Tensor:
    """d_k = min over particles of each tool's SDF (gripper: sum of clamped per-finger minima).

    Args:
        x: (N, 3) or (B, N, 3) particles, metres.
        tools: the K tools, in the order of the output columns.
        poses: tool name -> TorchPose (batched poses need a batched x).

    Returns:
        (K,) or (B, K) distances, metres (differentiable in x and the poses).
    """
    cols = []
    for tool in tools:
        per = [collider_sdf(k, s, p, q, x).min(-1).values for k, s, p, q in tool_colliders(tool, poses[tool.name])]
        cols.append(per[0] if len(per) == 1 else sum(d.clamp_min(0.0) for d in per))
    return torch.stack(cols, -1)


def contact_loss(sdf_min_per_tool: torch.Tensor, mask, weight, power=DEFAULT_CONTACT_POWER) -> torch.Tensor:
    """sum_k weight_k * mask_k * max(d_k, 0)^power_k.

    Args:
        sdf_min_per_tool: (..., K) distances d_k, metres (:func:`min_sdf_per_tool`).
        mask: (K,) 0/1 (or real) weights per tool (:func:`contact_mask`).
        weight: a float or (K,) per-tool weights (LossConfig.contact_weight, 1e-3;
            :func:`contact_weights` for the per-tool ones).
        power: a float or (K,): 2 (original non-cut tasks) or 1 (original CutRearrange knife).

    Returns:
        (...) loss.
    """
    d = sdf_min_per_tool
    m = torch.as_tensor(mask, dtype=d.dtype, device=d.device)
    w = torch.as_tensor(weight, dtype=d.dtype, device=d.device)
    p = torch.as_tensor(power, dtype=d.dtype, device=d.device)
    return (w * m * d.clamp_min(0.0) ** p).sum(-1)


def contact_weights(loss: LossConfig, tools: Sequence[ToolSpec]) -> tuple[torch.Tensor, torch.Tensor]:
    """(K,) weights and (K,) powers of the tools' contact terms (``LossConfig.contact_term``)."""
    wp = [loss.contact_term(t.name) for t in tools]
    return torch.tensor([w for w, _ in wp]), torch.tensor([p for _, p in wp])


def contact_mask(task: TaskConfig, skill: str, tools: Sequence[ToolSpec] | None = None) -> torch.Tensor:
    """(K,) float mask: 1 for the tools in ``task.skill(skill).contact`` (K = actuated tools by default)."""
    tools = task.actuated_tools if tools is None else tools
    active = set(task.skill(skill).contact)
    return torch.tensor([1.0 if t.name in active else 0.0 for t in tools])
