"""Tool kinematics: normalized actions -> collider poses at every substep (numpy, or torch: differentiable).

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
import math
from dataclasses import dataclass

import numpy as np
import torch
from array_api_compat import array_namespace

from diffskill_ros.config import TaskConfig, ToolSpec
from diffskill_ros.sim.geometry import collider_parts

UP = (0.0, 1.0, 0.0)
UNIT_Z = (0.0, 0.0, 1.0)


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


# ------------------------------------------------------------------------------ array backends
# A numpy env.step makes a few dozen array-API calls; array_namespace, numpy's broadcast_to and
# stack each cost several times the arithmetic they wrap (~5 us of Python apiece, measured), so
# the two backends used here take shortcuts with the same results.

_NUMPY = array_namespace(np.zeros(1))
_TORCH = array_namespace(torch.zeros(1))


def _namespace(*arrays):
    """``array_namespace`` of numpy arrays or torch tensors; anything else, or a mix, goes through
    it (a mix raises TypeError)."""
    if all(type(a) is np.ndarray for a in arrays):
        return _NUMPY
    if all(isinstance(a, torch.Tensor) for a in arrays):
        return _TORCH
    return array_namespace(*arrays)


def _broadcast(xp, a, shape: tuple):
    """``xp.broadcast_to(a, shape)``; for numpy a broadcasting add (a copy, not a view)."""
    return a + np.zeros(shape, a.dtype) if xp is _NUMPY else xp.broadcast_to(a, shape)


def _stack_rows(xp, arrays: list):
    """``xp.stack(arrays, axis=-2)``; for numpy one concatenate of expanded views."""
    if xp is _NUMPY:
        return np.concatenate([a[..., None, :] for a in arrays], axis=-2)
    return xp.stack(arrays, axis=-2)


# ------------------------------------------------------------------------------ quaternions
# Every function takes numpy arrays or torch tensors (the array API, via array_api_compat): the
# differentiable rollout runs them on torch tensors, ``DoughEnv.step`` on numpy arrays, where the
# same math costs ~5x less per call (torch's per-op overhead dominates at these sizes).


def _levi_civita() -> np.ndarray:
    """(9, 3) E with cross(u, v) = (u outer v).reshape(9) @ E."""
    e = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        e[i, j, k], e[j, i, k] = 1.0, -1.0
    return e.reshape(9, 3)


def _hamilton() -> np.ndarray:
    """(16, 4) H with quat_mul(a, b) = (a outer b).reshape(16) @ H."""
    h = np.zeros((4, 4, 4))
    for i in range(4):  # a_i b_j contributes sign * e_k, with e_0 the scalar part
        for j in range(4):
            if i == 0 or j == 0:
                h[i, j, i + j] = 1.0
            elif i == j:
                h[i, j, 0] = -1.0
            else:
                k = 6 - i - j
                h[i, j, k] = 1.0 if (i, j) in ((1, 2), (2, 3), (3, 1)) else -1.0
    return h.reshape(16, 4)


def _rotation() -> np.ndarray:
    """(16, 9) Q with R(q).reshape(9) = (q outer q).reshape(16) @ Q for unit q (the homogeneous
    quadratic form of the rotation matrix: R_00 = w^2 + x^2 - y^2 - z^2, R_01 = 2 (xy - wz), ...)."""
    q = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)
    for i, signs in enumerate(((1, 1, -1, -1), (1, -1, 1, -1), (1, -1, -1, 1))):
        for k, sg in enumerate(signs):
            q[k, k, i, i] = sg
    for (i, j), a, b, c, d in (((0, 1), x, y, w, z), ((1, 2), y, z, w, x), ((0, 2), x, z, w, y)):
        # R_ij = 2 (a b - c d), R_ji = 2 (a b + c d), except R_02 = 2 (xz + wy), R_20 = 2 (xz - wy)
        sgn = -1.0 if (i, j) == (0, 2) else 1.0
        for (k, m), v in (((a, b), 1.0), ((c, d), -sgn)):
            q[k, m, i, j] += v
            q[m, k, i, j] += v
        for (k, m), v in (((a, b), 1.0), ((c, d), sgn)):
            q[k, m, j, i] += v
            q[m, k, j, i] += v
    return q.reshape(16, 9)


_BILINEAR = {"cross": _levi_civita(), "quat_mul": _hamilton(), "rotation": _rotation()}
_ROTATION_EZ = np.ascontiguousarray(_BILINEAR["rotation"][:, 2::3])  # (16, 3): R_02, R_12, R_22


@functools.lru_cache(maxsize=16)
def _bilinear_matrix(name: str, xp, dtype):
    return xp.asarray(_BILINEAR[name], dtype=dtype)


def _bilinear(name: str, a, b):
    """A bilinear product of the last axes as one outer product and one matmul: two array calls
    instead of a dozen slices and a stack (numpy's own ``cross`` costs ~20 us at these sizes)."""
    xp = _namespace(a, b)
    outer = a[..., :, None] * b[..., None, :]  # (..., n, m), leading axes broadcast
    return xp.reshape(outer, tuple(outer.shape[:-2]) + (-1,)) @ _bilinear_matrix(name, xp, a.dtype)


def cross(u, v):
    """Cross product of 3-vectors (..., 3)."""
    return _bilinear("cross", u, v)


def quat_mul(a, b):
    """Hamilton product of quaternions (..., 4) in (w, x, y, z) order."""
    return _bilinear("quat_mul", a, b)


def quat_from_rotvec(w):
    """Quaternion (..., 4) of rotation vectors w (..., 3) (axis * angle, radians); smooth at 0."""
    xp = _namespace(w)
    theta2 = xp.sum(w * w, axis=-1, keepdims=True)
    theta = xp.sqrt(theta2 + 1e-24)
    half = 0.5 * theta
    # sin(half)/theta with its Taylor series near zero, so gradients are finite at w = 0.
    small = theta2 < 1e-8
    k = xp.where(small, 0.5 - theta2 / 48.0, xp.sin(half) / xp.where(small, xp.ones_like(theta), theta))
    return xp.concat([xp.cos(half), w * k], axis=-1)


def _axis_quat(angle, axis: int):
    """Quaternions (..., 4) of rotations by angle (..., 1) rad about the coordinate axis whose
    quaternion component is ``axis`` (1 = x, 2 = y, 3 = z): (cos a/2, sin a/2 e). Fewer array
    calls than quat_from_rotvec, and smooth at 0."""
    xp = _namespace(angle)
    half = 0.5 * angle
    zero = xp.zeros_like(half)
    parts = [xp.cos(half), zero, zero, zero]
    parts[axis] = xp.sin(half)
    return xp.concat(parts, axis=-1)


def quat_rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u, w = q[..., 1:], q[..., :1]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def quat_to_matrix(q):
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    xp = _namespace(q)
    r = _bilinear("rotation", q, q)
    return xp.reshape(r, tuple(r.shape[:-1]) + (3, 3))


def quat_rotate_inv(q, v):
    """Rotate vectors v by the conjugate of q."""
    xp = _namespace(q, v)
    return quat_rotate(xp.concat([q[..., :1], -q[..., 1:]], axis=-1), v)


# ------------------------------------------------------------------------------ tool motion

@functools.lru_cache(maxsize=64)
def _constants(tool: ToolSpec, xp, dtype, substeps: int) -> tuple:
    """Per-(tool, array namespace, dtype, S) constant arrays of :func:`tool_substep_poses`: built
    once, since array construction was a third of a step's kinematics time (never written to)."""
    arr = functools.partial(xp.asarray, dtype=dtype)
    return (xp.reshape(xp.arange(substeps + 1, dtype=dtype), (-1, 1)) / substeps,  # frac (S+1, 1)
            arr(tool.action.scale), arr(tool.pos_lower), arr(tool.pos_upper), arr(UP), arr(UNIT_Z))


def tool_substep_poses(tool: ToolSpec, pos, quat, aux, action, substeps: int) -> tuple:
    """Poses of one tool at substeps 0..S of one action step (numpy arrays or torch tensors).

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
    xp = _namespace(pos, quat, aux, action)
    frac, scale, lo, hi, up, ez = _constants(tool, xp, pos.dtype, substeps)
    if xp is _NUMPY and action.any():
        return _moving_poses_numpy(tool, pos, quat, aux, action * scale, frac, lo, hi)
    q0 = _broadcast(xp, quat, (substeps + 1, 4))
    if isinstance(action, np.ndarray) and not action.any():
        # A resting tool (most tools, most steps: skills move one tool), without gradients:
        # exactly what the formulas below give for a = 0, in a fifth of the time.
        p = _broadcast(xp, xp.minimum(xp.maximum(pos, lo), hi), (substeps + 1, 3))
        x = xp.clip(aux, tool.gap[1], tool.gap[2]) if tool.motion == "gripper" else aux
        return p, q0, _broadcast(xp, x, (substeps + 1, 1))
    a = action * scale  # per-step displacement, world units
    if tool.motion in ("rigid", "gripper"):
        p = xp.minimum(xp.maximum(pos + frac * a[:3], lo), hi)
        if a.shape[0] >= 6:
            rot = quat_from_rotvec(frac * a[3:6])
            q = quat_mul(q0, rot) if tool.motion == "gripper" else quat_mul(rot, q0)
        else:
            q = q0
        if tool.motion == "gripper":
            x = xp.clip(aux - frac * a[6], tool.gap[1], tool.gap[2])
        else:
            x = _broadcast(xp, aux, (substeps + 1, 1))
        return p, q, x
    if tool.motion == "rolling":
        spin, yaw, dy, slide = a[0], a[1], a[2], a[3]
        radius = tool.size[1]
        axis = quat_rotate(quat, ez)
        d = cross(axis, up)
        d = d / xp.sqrt(xp.sum(d * d) + 1e-24)
        disp = (spin * radius + slide) * d + dy * up
        p = xp.minimum(xp.maximum(pos + frac * disp, lo), hi)
        q_yaw = _axis_quat(frac * (-yaw), 2)  # about world y (up): quaternion component 2
        q_spin = _axis_quat(frac * spin, 3)  # about the pin's local z: component 3
        q = quat_mul(quat_mul(q_yaw, q0), q_spin)
        return p, q, aux + frac * spin
    raise ValueError(f"tool {tool.name} with motion {tool.motion!r} takes no action")


def _qmul(a, b) -> tuple:
    """Hamilton product of two quaternions given as 4 Python floats each (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _moving_poses_numpy(tool: ToolSpec, pos, quat, aux, a, frac, lo, hi) -> tuple:
    """:func:`tool_substep_poses` of a moving tool on float64 numpy arrays, a = action * scale.

    The same poses to rounding (``test_numpy_and_torch_rigs_agree``) in 35-40% of the time
    (rolling pin 86 -> 36 us, spatula 52 -> 22, gripper 83 -> 28 at S = 10): the generic path is
    ~25 numpy calls on 3- and 4-vectors per tool, each microseconds of Python for nanoseconds of
    arithmetic. Here the per-step algebra is on Python floats, and the
    rotation along the substeps is closed form: a rotation vector f * w (fixed axis n = w / |w|)
    is the quaternion cos(f |w| / 2) + sin(f |w| / 2) n, so q_i = cos(h_i) q_0 + sin(h_i) (n (x) q_0),
    and the rolling pin's yaw (x) q_0 (x) spin is four such terms.
    """
    q0 = tuple(quat.tolist())
    f = frac[:, 0]  # (S+1,) fraction of the step done at each substep
    if tool.motion in ("rigid", "gripper"):
        p = np.minimum(np.maximum(pos + frac * a[:3], lo), hi)
        wx, wy, wz = a[3:6].tolist() if a.shape[0] >= 6 else (0.0, 0.0, 0.0)
        theta = math.sqrt(wx * wx + wy * wy + wz * wz)
        if theta > 0.0:
            n = (0.0, wx / theta, wy / theta, wz / theta)
            nq = _qmul(q0, n) if tool.motion == "gripper" else _qmul(n, q0)  # local vs world axes
            h = (0.5 * theta) * f
            q = np.cos(h)[:, None] * quat + np.sin(h)[:, None] * np.array(nq)
        else:
            q = quat + np.zeros((f.shape[0], 4))
        if tool.motion == "gripper":
            x = np.clip(aux - frac * a[6], tool.gap[1], tool.gap[2])
        else:
            x = aux + np.zeros((f.shape[0], 1))
        return p, q, x
    if tool.motion == "rolling":
        spin, yaw, dy, slide = a[:4].tolist()
        w, qx, qy, qz = q0
        # axis = R(q0) e_z; d = axis x up = (-axis_z, 0, axis_x), normalised.
        ax_x, ax_z = 2.0 * (qx * qz + w * qy), 1.0 - 2.0 * (qx * qx + qy * qy)
        norm = math.sqrt(ax_z * ax_z + ax_x * ax_x + 1e-24)
        roll = spin * tool.size[1] + slide
        p = np.minimum(np.maximum(pos + frac * np.array((-roll * ax_z / norm, dy, roll * ax_x / norm)), lo), hi)
        # yaw(alpha_i) about world y (x) q0 (x) spin(beta_i) about local z, expanded:
        # (c_a + s_a j) q0 (c_b + s_b k) = c_a c_b q0 + c_a s_b q0 k + s_a c_b j q0 + s_a s_b j q0 k.
        q0k, jq0 = _qmul(q0, (0.0, 0.0, 0.0, 1.0)), _qmul((0.0, 0.0, 1.0, 0.0), q0)
        jq0k = _qmul(jq0, (0.0, 0.0, 0.0, 1.0))
        alpha, beta = (-0.5 * yaw) * f, (0.5 * spin) * f
        ca, sa, cb, sb = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta)
        coef = np.stack((ca * cb, ca * sb, sa * cb, sa * sb), axis=1)  # (S+1, 4)
        q = coef @ np.array((q0, q0k, jq0, jq0k))
        return p, q, aux + frac * spin
    raise ValueError(f"tool {tool.name} with motion {tool.motion!r} takes no action")


def finger_poses(pos, quat, gap) -> tuple:
    """Centres (..., 2, 3) of the two gripper fingers at -+gap/2 along the local z axis."""
    xp = _namespace(pos, quat, gap)
    if xp is _NUMPY:  # R(q) e_z as the third column of the rotation's quadratic form: 3 calls, not ~10
        outer = quat[..., :, None] * quat[..., None, :]
        ez = outer.reshape(outer.shape[:-2] + (16,)) @ _ROTATION_EZ
    else:
        ez = quat_rotate(quat, xp.asarray(UNIT_Z, dtype=pos.dtype))
    a = pos - 0.5 * gap * ez
    b = pos + 0.5 * gap * ez
    return _stack_rows(xp, [a, b]), _stack_rows(xp, [quat, quat])


def box_sample_points(half: tuple[float, ...], n: int = 5) -> np.ndarray:
    """Points on the surface of a box of half-extents ``half`` (local frame): an n^3 grid's shell."""
    g = np.linspace(-1.0, 1.0, n)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[np.abs(pts).max(-1) > 0.999]
    return pts * np.asarray(half[:3])


def box_penetration_shift(world_pts, box_pos, box_half):
    """Translation (S, 3) that moves the deepest of the points (S, P, 3) out of a static box.

    The box is axis-aligned (the cutting board). The deepest point inside is moved to the box
    surface along the face normal of least penetration; if no point is inside the shift is 0.
    """
    xp = _namespace(world_pts, box_pos, box_half)
    rel = world_pts - box_pos
    q = xp.abs(rel) - box_half  # (S, P, 3); a point is inside iff all three are < 0
    depth_pp = xp.max(q, axis=-1)  # (S, P), negative inside
    idx = xp.argmin(depth_pp, axis=-1, keepdims=True)  # (S, 1)
    depth = xp.take_along_axis(depth_pp, idx, axis=-1)  # (S, 1)
    qd = xp.take_along_axis(q, idx[..., None], axis=1)[:, 0]  # (S, 3)
    rd = xp.take_along_axis(rel, idx[..., None], axis=1)[:, 0]
    axis_mask = xp.astype(xp.arange(3) == xp.argmax(qd, axis=-1, keepdims=True), rd.dtype)
    # sign(0) = 0 would leave a sample exactly on the board's mid-plane inside: take +1 there.
    normal = axis_mask * xp.where(rd >= 0, 1.0, -1.0)
    return xp.where(depth < 0, -depth * normal, xp.zeros_like(rd))


ToolTensors = tuple  # one tool's state: pos (3,), quat (4,), aux (1,), all numpy or all torch


class ToolRig:
    """All tools of a task: start states and the collider poses of one action step.

    Args:
        task: the task config.
        substeps: S, substeps per action step.
        dtype: torch dtype of poses (float64 keeps tool motion exact over long episodes); the
            numpy path is always float64.
    """

    def __init__(self, task: TaskConfig, substeps: int, dtype: torch.dtype = torch.float64):
        self.task, self.S, self.dtype = task, substeps, dtype
        self.colliders = colliders_of(task)
        self.slices = task.action_slices()
        samples: dict[str, np.ndarray] = {}
        for t in task.tools:
            if not t.collides_with:
                continue
            if t.shape not in ("box", "gripper"):
                raise ValueError(f"tool {t.name}: tool-board collision is implemented for box and gripper tools")
            for other in t.collides_with:
                if task.tool(other).shape != "box" or task.tool(other).actuated:
                    raise ValueError(f"tool {t.name} may only collide with static boxes, not {other!r}")
            samples[t.name] = box_sample_points(t.size)
        # Per sampled tool: its surface samples (P, 3), the (centre, half-extents) of the static
        # boxes it must stay out of, and how far a sample can be from its box's centre (m; the
        # tool's pose, or for a gripper each finger's centre); numpy here, converted once per
        # array namespace in _geometry.
        self._collision_np = {}
        for name, pts in samples.items():
            t = task.tool(name)
            reach = float(np.linalg.norm(pts, axis=-1).max())
            boards = [(np.asarray(task.tool(o).init_pos, np.float64), np.asarray(task.tool(o).size[:3], np.float64))
                      for o in t.collides_with]
            self._collision_np[name] = (pts, boards, reach + 1e-9)
        self._collision: dict = {}

    def _geometry(self, xp, dtype) -> dict:
        key = (xp.__name__, dtype)
        if key not in self._collision:
            self._collision[key] = {name: (xp.asarray(pts, dtype=dtype),
                                           [(xp.asarray(c, dtype=dtype), xp.asarray(h, dtype=dtype)) for c, h in boards],
                                           reach)
                                    for name, (pts, boards, reach) in self._collision_np.items()}
        return self._collision[key]

    def _push_out_of_boards(self, tool: ToolSpec, geometry: tuple, p, q, x) -> tuple:
        """Positions p (S+1, 3) shifted so that the tool's surface samples leave every board.

        Returns (p, fingers): a gripper's finger poses (centres (S+1, 2, 3), quats (S+1, 2, 4)),
        computed here anyway, when no board needed a shift (p unchanged); else None.
        """
        xp = _namespace(p, q, x)
        pts, boards, reach = geometry
        world = None  # (S+1, P, 3) samples in the world frame, once needed
        # Every sample lies within `reach` of its box's centre: the tool's pose, or each finger's.
        centres, quats = finger_poses(p, q, x) if tool.shape == "gripper" else (p[:, None], None)  # (S+1, F, 3)
        for b_pos, b_half in boards:
            # A tool that far from the board at every substep cannot touch it (most steps), and
            # the samples are not needed. Exact: no sample is inside, so the shift would be 0.
            gap = xp.maximum(xp.abs(centres - b_pos) - b_half, 0.0)
            if bool(xp.all(xp.sum(gap * gap, axis=-1) > reach * reach)):
                continue
            if world is None and tool.shape == "gripper":
                world = xp.matmul(pts[None, None], xp.matrix_transpose(quat_to_matrix(quats))) + centres[:, :, None]
                world = xp.reshape(world, (world.shape[0], -1, 3))
            elif world is None:
                world = xp.matmul(pts[None], xp.matrix_transpose(quat_to_matrix(q))) + p[:, None]
            shift = box_penetration_shift(world, b_pos, b_half)
            p = p + shift
            world = world + shift[:, None]
            centres = centres + shift[:, None]
        return p, ((centres, quats) if world is None and tool.shape == "gripper" else None)

    def _still_poses(self, t: ToolSpec, pos, quat, aux, dtype) -> tuple:
        """(S+1)-substep poses of a tool at rest, computed in numpy, as torch tensors of ``dtype``."""
        pn, qn, xn = (v.detach().cpu().numpy() for v in (pos, quat, aux))
        if t.actuated:
            pn, qn, xn = tool_substep_poses(t, pn, qn, xn, np.zeros(t.action.dim), self.S)
        else:
            pn, qn, xn = (_broadcast(_NUMPY, pn, (self.S + 1, 3)), _broadcast(_NUMPY, qn, (self.S + 1, 4)),
                          _broadcast(_NUMPY, xn, (self.S + 1, 1)))
        geometry = self._geometry(np, np.float64)
        if t.name in geometry:
            pn = self._push_out_of_boards(t, geometry[t.name], pn, qn, xn)[0]
        return tuple(torch.from_numpy(np.ascontiguousarray(v)).to(dtype) for v in (pn, qn, xn))

    def initial_states(self, overrides: dict[str, np.ndarray] | None = None, numpy: bool = False
                       ) -> dict[str, ToolTensors]:
        """Start state of every tool; ``overrides`` maps tool name -> start position (3,).

        Torch tensors of ``dtype`` by default; float64 numpy arrays with ``numpy=True``.
        """
        out = {}
        for t in self.task.tools:
            pos = np.asarray((overrides or {}).get(t.name, t.init_pos), dtype=np.float64)
            aux = t.gap[0] if t.motion == "gripper" else 0.0
            arrs = (pos, np.asarray(t.init_quat, np.float64), np.asarray([aux], np.float64))
            out[t.name] = arrs if numpy else tuple(torch.tensor(a, dtype=self.dtype) for a in arrs)
        return out

    def step(self, states: dict[str, ToolTensors], action, still: frozenset[str] = frozenset()) -> tuple:
        """Collider poses over one action step and the tools' states at its end.

        Args:
            states: tool name -> (pos (3,), quat (4,), aux (1,)) at the start of the step, numpy
                arrays or torch tensors (gradients flow through torch ones).
            action: (A,) full normalized action vector, already clipped to [-1, 1], of the same
                array type.
            still: tools whose action this step is zero and needs no gradient (a skill moves one
                tool). With torch inputs that need no gradient either, such a tool's poses are
                computed in numpy: the same values, without ~1 ms of torch ops and their backward
                per step. Their action entries are then ignored.

        Returns:
            col_pos (S+1, K, 3), col_quat (S+1, K, 4) in collider order, and the new states, in
            the input's array type.
        """
        S = self.S
        xp = _namespace(action)
        geometry = self._geometry(xp, action.dtype)
        poses: dict[str, ToolTensors] = {}
        fingers: dict[str, tuple] = {}  # gripper finger poses, from the push-out when it made them
        for t in self.task.tools:
            pos, quat, aux = states[t.name]
            if t.name in still and isinstance(pos, torch.Tensor) and \
                    not any(v.requires_grad for v in (pos, quat, aux)):
                poses[t.name] = self._still_poses(t, pos, quat, aux, action.dtype)  # pushed out too
                continue
            if t.actuated:
                p, q, x = tool_substep_poses(t, pos, quat, aux, action[self.slices[t.name]], S)
            else:
                p, q, x = (_broadcast(xp, pos, (S + 1, 3)), _broadcast(xp, quat, (S + 1, 4)),
                           _broadcast(xp, aux, (S + 1, 1)))
            if t.name in geometry:
                p, finger = self._push_out_of_boards(t, geometry[t.name], p, q, x)
                if finger is not None:
                    fingers[t.name] = finger
            poses[t.name] = (p, q, x)
        col_pos, col_quat = [], []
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
        return _stack_rows(xp, col_pos), _stack_rows(xp, col_quat), new_states
