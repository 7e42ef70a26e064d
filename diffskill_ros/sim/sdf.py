"""Signed distance functions of the tool primitives (Taichi funcs), shared by physics and rendering.

A *collider* is one rigid SDF primitive with a pose: a tool is one collider, except the gripper,
which is two (one box per finger). Collider kinds and their 4-float ``size`` (local frame, metres):

- ``BOX``     (hx, hy, hz, 0): half-extents.
- ``CAPSULE`` (half_length, radius, 0, 0): segment along local z.
- ``KNIFE``   (hx, hy, hz, edge_half_angle): a box blade whose bottom (local -y) is cut to a wedge
  edge, i.e. the original's triangular prism intersected with a box.

Poses are position (3) + unit quaternion (w, x, y, z); ``world = R(q) local + pos``.
"""



import math

import numpy as np
import taichi as ti

from diffskill_ros.sim.geometry import BOX, CAPSULE, KIND_IDS, KNIFE  # noqa: F401 - re-exported


@ti.func
def quat_rotate(q, v):
    """Rotate vector v (3) by unit quaternion q = (w, x, y, z)."""
    u = ti.Vector([q[1], q[2], q[3]])
    w = q[0]
    t = 2.0 * u.cross(v)
    return v + w * t + u.cross(t)


@ti.func
def quat_rotate_inv(q, v):
    """Rotate vector v by the inverse (conjugate) of unit quaternion q."""
    u = ti.Vector([-q[1], -q[2], -q[3]])
    w = q[0]
    t = 2.0 * u.cross(v)
    return v + w * t + u.cross(t)


@ti.func
def sd_box(p, h):
    """Signed distance from local point p to a box of half-extents h."""
    q = ti.abs(p) - h
    outside = ti.max(q, 0.0).norm(1e-20)
    inside = ti.min(ti.max(q[0], ti.max(q[1], q[2])), 0.0)
    return outside + inside


@ti.func
def sd_capsule(p, half_len, radius):
    """Signed distance to a capsule along local z with the given half length and radius."""
    z = ti.min(ti.max(p[2], -half_len), half_len)
    d = p - ti.Vector([0.0, 0.0, z])
    return d.norm(1e-20) - radius


@ti.func
def sd_knife(p, size):
    """Box blade (size.xyz half-extents) intersected with a wedge whose edge is at local y = -hy."""
    box = sd_box(p, ti.Vector([size[0], size[1], size[2]]))
    a = size[3]
    wedge = ti.abs(p[0]) * ti.cos(a) - (p[1] + size[1]) * ti.sin(a)
    return ti.max(box, wedge)


@ti.func
def sd_local(kind, p, size):
    """SDF of collider ``kind`` at local point p."""
    d = 0.0
    if kind == BOX:
        d = sd_box(p, ti.Vector([size[0], size[1], size[2]]))
    elif kind == CAPSULE:
        d = sd_capsule(p, size[0], size[1])
    else:
        d = sd_knife(p, size)
    return d


@ti.func
def sd_world(kind, size, pos, quat, x):
    """SDF of a posed collider at world point x."""
    return sd_local(kind, quat_rotate_inv(quat, x - pos), size)


@ti.func
def normal_world(kind, size, pos, quat, x):
    """Outward unit normal at world point x by central differences of the SDF (step 1e-4 m)."""
    eps = 1e-4
    n = ti.Vector([0.0, 0.0, 0.0])
    for i in ti.static(range(3)):
        e = ti.Vector([0.0, 0.0, 0.0])
        e[i] = eps
        n[i] = sd_world(kind, size, pos, quat, x + e) - sd_world(kind, size, pos, quat, x - e)
    return n / n.norm(1e-20)


# ---------------------------------------------------------------- numpy twins (tests, generators)

def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternions q (..., 4) in (w, x, y, z) order."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def sdf_numpy(kind: int, size, pos, quat, x: np.ndarray) -> np.ndarray:
    """SDF of a posed collider at world points x (N, 3); the numpy twin of :func:`sd_world`."""
    r = quat_to_matrix(quat)
    p = (np.asarray(x, np.float64) - np.asarray(pos)) @ r  # = R^T (x - pos)
    size = np.asarray(size, np.float64)
    if kind == BOX:
        q = np.abs(p) - size[:3]
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    if kind == CAPSULE:
        z = np.clip(p[:, 2], -size[0], size[0])
        return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], -1), axis=-1) - size[1]
    q = np.abs(p) - size[:3]
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    wedge = np.abs(p[:, 0]) * np.cos(size[3]) - (p[:, 1] + size[1]) * np.sin(size[3])
    return np.maximum(box, wedge)


def bounding_radius(kind: int, size) -> float:
    """Radius (m) of a ball about the collider's origin that contains it: SDF >= |x| - radius."""
    if kind == CAPSULE:
        return float(size[0]) + float(size[1])
    return math.sqrt(sum(float(h) ** 2 for h in size[:3]))  # box and knife: the box's corner


# ---------------------------------------------------------------- static dispatch + analytic normals
# The physics kernels know each collider's kind at compile time. Dispatching statically and using
# analytic normals (instead of 6 extra SDF evaluations) keeps the autodiff of the grid update
# small: it compiled in 140 s with runtime dispatch + central differences, a few s this way.

@ti.func
def _sgn(v):
    return ti.select(v >= 0, 1.0, -1.0)


@ti.func
def _box_sdf_normal(p, h):
    q = ti.abs(p) - h
    qmax = ti.max(q[0], ti.max(q[1], q[2]))
    outside = ti.max(q, 0.0)
    d = outside.norm(1e-20) + ti.min(qmax, 0.0)
    n = ti.Vector([0.0, 0.0, 0.0])
    if qmax > 0:
        n = ti.Vector([_sgn(p[0]), _sgn(p[1]), _sgn(p[2])]) * outside / outside.norm(1e-20)
    elif q[0] >= q[1] and q[0] >= q[2]:
        n[0] = _sgn(p[0])
    elif q[1] >= q[2]:
        n[1] = _sgn(p[1])
    else:
        n[2] = _sgn(p[2])
    return d, n


@ti.func
def sdf_normal_static(kind: ti.template(), size: ti.template(), p):
    """(SDF, outward unit normal) at local point p for a compile-time kind and size."""
    d = 0.0
    n = ti.Vector([0.0, 0.0, 0.0])
    if ti.static(kind == BOX):
        d, n = _box_sdf_normal(p, ti.Vector([size[0], size[1], size[2]]))
    elif ti.static(kind == CAPSULE):
        z = ti.min(ti.max(p[2], -size[0]), size[0])
        r = p - ti.Vector([0.0, 0.0, z])
        rl = r.norm(1e-20)
        d = rl - size[1]
        n = r / rl
    else:
        db, nb = _box_sdf_normal(p, ti.Vector([size[0], size[1], size[2]]))
        ca, sa = ti.static(math.cos(size[3]), math.sin(size[3]))
        dw = ti.abs(p[0]) * ca - (p[1] + size[1]) * sa
        d = ti.max(db, dw)
        n = nb
        if dw > db:
            n = ti.Vector([_sgn(p[0]) * ca, -sa, 0.0])
    return d, n


# ---------------------------------------------------------------- normal Jacobians (hand-written adjoint)
# The grid update's hand-written adjoint (mpm.py, _collide_vjp) needs d(normal)/d(local point).
# The SDFs' gradients are their normals (``sdf_normal_static``), so these return (SDF, normal,
# Jacobian H = dn/dp); the branches are exactly those of ``sdf_normal_static``.

@ti.func
def _box_sdf_normal_jac(p, h):
    q = ti.abs(p) - h
    qmax = ti.max(q[0], ti.max(q[1], q[2]))
    outside = ti.max(q, 0.0)
    L = outside.norm(1e-20)
    d = L + ti.min(qmax, 0.0)
    n = ti.Vector([0.0, 0.0, 0.0])
    H = ti.Matrix([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    if qmax > 0:
        sg = ti.Vector([_sgn(p[0]), _sgn(p[1]), _sgn(p[2])])
        u = outside / L
        n = sg * u
        # n_i = s_i o_i / |o| with o = max(|p| - h, 0): H_ij = s_i s_j D_j (delta_ij - u_i u_j) / |o|,
        # D_j = [q_j > 0] (u_j = 0 where D_j = 0, so only the diagonal needs the mask).
        D = ti.Vector([ti.select(q[0] > 0, 1.0, 0.0), ti.select(q[1] > 0, 1.0, 0.0), ti.select(q[2] > 0, 1.0, 0.0)])
        diag = ti.Matrix([[D[0], 0.0, 0.0], [0.0, D[1], 0.0], [0.0, 0.0, D[2]]])
        H = (diag - u.outer_product(u)) * sg.outer_product(sg) / L
    elif q[0] >= q[1] and q[0] >= q[2]:
        n[0] = _sgn(p[0])
    elif q[1] >= q[2]:
        n[1] = _sgn(p[1])
    else:
        n[2] = _sgn(p[2])
    return d, n, H


@ti.func
def sdf_normal_jac_static(kind: ti.template(), size: ti.template(), p):
    """(SDF, outward unit normal, normal Jacobian dn/dp (3x3)) at local point p; see sdf_normal_static."""
    d = 0.0
    n = ti.Vector([0.0, 0.0, 0.0])
    H = ti.Matrix([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    if ti.static(kind == BOX):
        d, n, H = _box_sdf_normal_jac(p, ti.Vector([size[0], size[1], size[2]]))
    elif ti.static(kind == CAPSULE):
        z = ti.min(ti.max(p[2], -size[0]), size[0])
        r = p - ti.Vector([0.0, 0.0, z])
        rl = r.norm(1e-20)
        d = rl - size[1]
        n = r / rl
        # r = p - (0, 0, clamp(p_z)): dr/dp = diag(1, 1, [p_z clamped]).
        dz = ti.select(p[2] > -size[0] and p[2] < size[0], 0.0, 1.0)
        Dz = ti.Matrix([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, dz]])
        eye = ti.Matrix([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        H = (eye - n.outer_product(n)) @ Dz / rl
    else:
        db, nb, Hb = _box_sdf_normal_jac(p, ti.Vector([size[0], size[1], size[2]]))
        ca, sa = ti.static(math.cos(size[3]), math.sin(size[3]))
        dw = ti.abs(p[0]) * ca - (p[1] + size[1]) * sa
        d = ti.max(db, dw)
        n = nb
        H = Hb
        if dw > db:
            n = ti.Vector([_sgn(p[0]) * ca, -sa, 0.0])
            H = ti.Matrix([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return d, n, H
