"""Tool kinematics in torch: normalized actions -> collider poses at every substep (differentiable).

Each actuated tool has a state ``(pos (3,), quat (4,) wxyz, aux (1,))`` where ``aux`` is the
finger gap (gripper, metres) or the accumulated spin angle (rolling pin, radians). One action
step of S substeps moves the tool by at most ``ActionSpec.scale`` per dimension; the motion is
spread evenly over the substeps, so substep poses are closed-form (no Python loop over substeps):

- 'rigid':   pos_i = clamp(pos_0 + i/S * a[:3] * s[:3]);  q_i = quat(i/S * a[3:6] * s[3:6]) (x) q_0
             (rotation about world axes; 3-dim tools translate only).
- 'gripper': as rigid, but the rotation is in the local frame (q_0 (x) quat(.)); the gap is
             clamp(gap_0 - i/S * a[6] * s[6], min, max): a positive gap action closes.
- 'rolling': a = (spin, yaw, dy, slide). Rolling without slip: the centre travels
             (spin * radius + slide) along d = axis x up, where axis = R(q) e_z is the pin axis
             (a positive spin about +axis rolls toward d), plus dy along up; the orientation is
             yaw(-yaw about world y) (x) q (x) spin(about local z).

Tool-board collision: after the motion, a tool listed with ``collides_with`` is pushed out of
the static box along its surface normal by the deepest penetration of a set of sample points on
the tool (box targets only, like the original).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from diffskill_ros.config import TaskConfig, ToolSpec
from diffskill_ros.sim.geometry import collider_parts

UP = (0.0, 1.0, 0.0)


@dataclass(frozen=True)
class Collider:
    """A rigid SDF primitive that the grid collides with.

    Args:
        name: 'spatula', 'rolling_pin', 'gripper_a', 'gripper_b', 'knife' or 'board'.
        tool: the tool it belongs to.
        kind: BOX, CAPSULE or KNIFE.
        size: 4 shape floats (see sdf.py).
        friction: Coulomb coefficient with dough.
        finger: 0 for non-grippers, -1 / +1 for the finger at -gap/2 / +gap/2 along local z.
    """

    name: str
    tool: str
    kind: int
    size: tuple[float, float, float, float]
    friction: float
    finger: int = 0


def colliders_of(task: TaskConfig) -> list[Collider]:
    """Colliders of a task in a fixed order: actuated tools (gripper as two fingers), then static."""
    return [Collider(t.name + c.suffix, t.name, c.kind, c.size, t.friction, c.finger)
            for t in task.tools for c in collider_parts(t)]


# ------------------------------------------------------------------------------ quaternions

def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4) in (w, x, y, z) order."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def quat_from_rotvec(w: torch.Tensor) -> torch.Tensor:
    """Quaternion (..., 4) of rotation vectors w (..., 3) (axis * angle, radians); smooth at 0."""
    theta2 = (w * w).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-24)
    half = 0.5 * theta
    # sin(half)/theta with its Taylor series near zero, so gradients are finite at w = 0.
    small = theta2 < 1e-8
    k = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(half) / torch.where(small, torch.ones_like(theta), theta))
    return torch.cat([torch.cos(half), w * k], -1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u, w = q[..., 1:], q[..., :1]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_rotate_inv(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v by the conjugate of q."""
    return quat_rotate(torch.cat([q[..., :1], -q[..., 1:]], -1), v)


# ------------------------------------------------------------------------------ tool motion

@functools.lru_cache(maxsize=4)
def _unit_z(dtype: torch.dtype) -> torch.Tensor:
    return torch.tensor([0.0, 0.0, 1.0], dtype=dtype)


@functools.lru_cache(maxsize=64)
def _constants(tool: ToolSpec, dtype: torch.dtype, substeps: int) -> tuple[torch.Tensor, ...]:
    """Per-(tool, dtype, S) constant tensors of :func:`tool_substep_poses`: built once, since
    tensor construction was a third of a step's kinematics time (never written to)."""
    return (torch.arange(substeps + 1, dtype=dtype).unsqueeze(-1) / substeps,  # frac (S+1, 1)
            torch.tensor(tool.action.scale, dtype=dtype), torch.tensor(tool.pos_lower, dtype=dtype),
            torch.tensor(tool.pos_upper, dtype=dtype), torch.tensor(UP, dtype=dtype), _unit_z(dtype))


def tool_substep_poses(tool: ToolSpec, pos: torch.Tensor, quat: torch.Tensor, aux: torch.Tensor,
                       action: torch.Tensor, substeps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses of one tool at substeps 0..S of one action step.

    Args:
        tool: the tool's spec.
        pos: (3,) position at the start of the step, metres.
        quat: (4,) orientation at the start (w, x, y, z).
        aux: (1,) gap (gripper, m) or spin angle (rolling pin, rad); unused otherwise.
        action: (tool.action.dim,) normalized action, already clipped to [-1, 1].
        substeps: S.

    Returns:
        pos (S+1, 3), quat (S+1, 4), aux (S+1, 1).
    """
    dtype = pos.dtype
    frac, scale, lo, hi, up, ez = _constants(tool, dtype, substeps)
    a = action * scale  # per-step displacement, world units
    if tool.motion in ("rigid", "gripper"):
        d = a[:3]
        p = torch.minimum(torch.maximum(pos + frac * d, lo), hi)
        if a.shape[0] >= 6:
            rot = quat_from_rotvec(frac * a[3:6])
            q = quat_mul(quat.expand_as(rot), rot) if tool.motion == "gripper" else quat_mul(rot, quat.expand_as(rot))
        else:
            q = quat.expand(substeps + 1, 4)
        if tool.motion == "gripper":
            gmin, gmax = tool.gap[1], tool.gap[2]
            x = torch.clamp(aux - frac * a[6], gmin, gmax)
        else:
            x = aux.expand(substeps + 1, 1)
        return p, q, x
    if tool.motion == "rolling":
        spin, yaw, dy, slide = a[0], a[1], a[2], a[3]
        radius = tool.size[1]
        axis = quat_rotate(quat, ez)
        d = torch.cross(axis, up, dim=-1)
        d = d / torch.sqrt((d * d).sum() + 1e-24)
        disp = (spin * radius + slide) * d + dy * up
        p = torch.minimum(torch.maximum(pos + frac * disp, lo), hi)
        q_yaw = quat_from_rotvec(frac * (-yaw) * up)
        q_spin = quat_from_rotvec(frac * spin * ez)
        q = quat_mul(quat_mul(q_yaw, quat.expand(substeps + 1, 4)), q_spin)
        return p, q, aux + frac * spin
    raise ValueError(f"tool {tool.name} with motion {tool.motion!r} takes no action")


def finger_poses(pos: torch.Tensor, quat: torch.Tensor, gap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (..., 2, 3) of the two gripper fingers at -+gap/2 along the local z axis."""
    ez = quat_rotate(quat, _unit_z(pos.dtype).expand_as(pos))
    a = pos - 0.5 * gap * ez
    b = pos + 0.5 * gap * ez
    return torch.stack([a, b], -2), torch.stack([quat, quat], -2)


def box_sample_points(half: tuple[float, ...], n: int = 5) -> np.ndarray:
    """Points on the surface of a box of half-extents ``half`` (local frame): an n^3 grid's shell."""
    g = np.linspace(-1.0, 1.0, n)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[np.abs(pts).max(-1) > 0.999]
    return pts * np.asarray(half[:3])


def box_penetration_shift(world_pts: torch.Tensor, box_pos: torch.Tensor, box_half: torch.Tensor) -> torch.Tensor:
    """Translation (S, 3) that moves the deepest of the points (S, P, 3) out of a static box.

    The box is axis-aligned (the cutting board). The deepest point inside is moved to the box
    surface along the face normal of least penetration; if no point is inside the shift is 0.
    """
    rel = world_pts - box_pos
    q = rel.abs() - box_half  # (S, P, 3); a point is inside iff all three are < 0
    depth_pp = q.max(-1).values  # (S, P), negative inside
    depth, idx = depth_pp.min(-1)
    qd = q.gather(1, idx.view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)
    rd = rel.gather(1, idx.view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)
    normal = torch.nn.functional.one_hot(qd.argmax(-1), 3).to(world_pts.dtype) * torch.sign(rd)
    return torch.where(depth.unsqueeze(-1) < 0, -depth.unsqueeze(-1) * normal, torch.zeros_like(rd))


ToolTensors = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # pos (3,), quat (4,), aux (1,)


class ToolRig:
    """All tools of a task: start states and the collider poses of one action step.

    Args:
        task: the task config.
        substeps: S, substeps per action step.
        dtype: torch dtype of poses (float64 keeps tool motion exact over long episodes).
    """

    def __init__(self, task: TaskConfig, substeps: int, dtype: torch.dtype = torch.float64):
        self.task, self.S, self.dtype = task, substeps, dtype
        self.colliders = colliders_of(task)
        self.slices = task.action_slices()
        self._samples: dict[str, torch.Tensor] = {}
        for t in task.tools:
            if not t.collides_with:
                continue
            if t.shape not in ("box", "gripper"):
                raise ValueError(f"tool {t.name}: tool-board collision is implemented for box and gripper tools")
            for other in t.collides_with:
                if task.tool(other).shape != "box" or task.tool(other).actuated:
                    raise ValueError(f"tool {t.name} may only collide with static boxes, not {other!r}")
            self._samples[t.name] = torch.tensor(box_sample_points(t.size), dtype=dtype)
        # (centre, half-extents) of the static boxes each sampled tool must stay out of
        self._boards = {t.name: [(torch.tensor(task.tool(o).init_pos, dtype=dtype),
                                  torch.tensor(task.tool(o).size, dtype=dtype)) for o in t.collides_with]
                        for t in task.tools if t.name in self._samples}

    def initial_states(self, overrides: dict[str, np.ndarray] | None = None) -> dict[str, ToolTensors]:
        """Start state of every tool; ``overrides`` maps tool name -> start position (3,)."""
        out = {}
        for t in self.task.tools:
            pos = np.asarray((overrides or {}).get(t.name, t.init_pos), dtype=np.float64)
            aux = t.gap[0] if t.motion == "gripper" else 0.0
            out[t.name] = (torch.tensor(pos, dtype=self.dtype), torch.tensor(t.init_quat, dtype=self.dtype),
                           torch.tensor([aux], dtype=self.dtype))
        return out

    def step(self, states: dict[str, ToolTensors], action: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, dict[str, ToolTensors]]:
        """Collider poses over one action step and the tools' states at its end.

        Args:
            states: tool name -> (pos (3,), quat (4,), aux (1,)) at the start of the step.
            action: (A,) full normalized action vector, already clipped to [-1, 1].

        Returns:
            col_pos (S+1, K, 3), col_quat (S+1, K, 4) in collider order, and the new states.
        """
        S = self.S
        poses: dict[str, ToolTensors] = {}
        for t in self.task.tools:
            pos, quat, aux = states[t.name]
            if t.actuated:
                p, q, x = tool_substep_poses(t, pos, quat, aux, action[self.slices[t.name]], S)
            else:
                p, q, x = pos.expand(S + 1, 3), quat.expand(S + 1, 4), aux.expand(S + 1, 1)
            if t.name in self._samples:
                pts = self._samples[t.name]
                if t.shape == "gripper":
                    centres, quats = finger_poses(p, q, x)
                    world = torch.cat([quat_rotate(quats[:, i:i + 1], pts.unsqueeze(0)) + centres[:, i:i + 1]
                                       for i in range(2)], 1)
                else:
                    world = quat_rotate(q.unsqueeze(1), pts.unsqueeze(0)) + p.unsqueeze(1)
                for b_pos, b_half in self._boards[t.name]:
                    shift = box_penetration_shift(world, b_pos, b_half)
                    p = p + shift
                    world = world + shift.unsqueeze(1)
            poses[t.name] = (p, q, x)
        col_pos, col_quat, fingers = [], [], {}
        for c in self.colliders:
            p, q, x = poses[c.tool]
            if c.finger:
                if c.tool not in fingers:
                    fingers[c.tool] = finger_poses(p, q, x)
                centres, quats = fingers[c.tool]
                i = 0 if c.finger < 0 else 1
                col_pos.append(centres[:, i])
                col_quat.append(quats[:, i])
            else:
                col_pos.append(p)
                col_quat.append(q)
        new_states = {name: (p[-1], q[-1], x[-1]) for name, (p, q, x) in poses.items()}
        return torch.stack(col_pos, 1), torch.stack(col_quat, 1), new_states
