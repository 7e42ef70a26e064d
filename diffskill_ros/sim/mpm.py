"""3D MLS-MPM (APIC, quadratic B-splines) with fixed-corotated elasticity and von Mises plasticity.

One :class:`MPMSolver` simulates one *action step* of S substeps on frame-indexed fields
(``x[s, p]`` for s = 0..S). The differentiable path keeps only the action-step checkpoints
outside (in torch, see ``differentiable.py``) and recomputes the S substeps in backward:
memory O(T), not O(T x S).

Per substep (forward):  F_tmp -> SVD -> plasticity + stress -> P2G -> grid update (gravity,
tool contact, floor, walls) -> G2P + advection.

Gradients: hand-written adjoints of every phase: the 27-node stencils (P2G, G2P), the
per-particle phases (F_tmp, SVD, plasticity/stress) and the grid update (tool contact, floor,
walls). Unrolled stencils under Taichi autodiff take minutes to compile, runtime-loop stencils
give wrong gradients in Taichi 1.7.4, and the grid update's autodiff ran ~10x its forward; our
adjoints are gathers (no atomics) except G2P's grid scatter and the collider pose gradients.
Taichi's autodiff of ``grid_op`` stays the reference in tests/sim/test_grid_adjoint.py. The
backward runs two kernels per substep (see :meth:`MPMSolver.run_grad`).

Units: metres, seconds, simulator frame (y up). ``p_mass = density * p_vol``.
"""



import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from diffskill_ros.config import PhysicsConfig, Resolution
from diffskill_ros.sim.backend import init_taichi, real_dtype
from diffskill_ros.sim.fast_launch import FastLaunch
from diffskill_ros.sim.sdf import (BOX, KNIFE, bounding_radius, quat_rotate, quat_rotate_inv, sdf_normal_jac_static,
                                  sdf_normal_static)
from diffskill_ros.sim.svd3 import svd3



@ti.func
def _rot_vjp_u(w, u, v, g):
    """Adjoint of r = v + 2w (u x v) + 2 u x (u x v) (quat_rotate with q = (w, u)): (g_w, g_u, g_v)."""
    g_w = 2.0 * g.dot(u.cross(v))
    g_u = 2.0 * w * v.cross(g) + 2.0 * (g * u.dot(v) + v * g.dot(u) - 2.0 * u * g.dot(v))
    g_v = g + 2.0 * w * g.cross(u) + 2.0 * (u * g.dot(u) - g * u.dot(u))
    return g_w, g_u, g_v


@ti.func
def _rot_vjp(q, v, g):
    """Adjoint of quat_rotate(q, v) for cotangent g: (dL/dq (4), dL/dv (3)); q need not be unit."""
    g_w, g_u, g_v = _rot_vjp_u(q[0], ti.Vector([q[1], q[2], q[3]]), v, g)
    return ti.Vector([g_w, g_u[0], g_u[1], g_u[2]]), g_v


@ti.func
def _rot_inv_vjp(q, v, g):
    """Adjoint of quat_rotate_inv(q, v) (quat_rotate with u -> -u)."""
    g_w, g_u, g_v = _rot_vjp_u(q[0], -ti.Vector([q[1], q[2], q[3]]), v, g)
    return ti.Vector([g_w, -g_u[0], -g_u[1], -g_u[2]]), g_v


@dataclass
class _Launchers:
    """The solver's per-step kernels, each a :class:`FastLaunch` (see ``MPMSolver.__init__``)."""

    get_state: FastLaunch
    put_state: FastLaunch
    get_grad: FastLaunch
    put_grad: FastLaunch
    collider_grads: FastLaunch
    advance: FastLaunch
    copy: FastLaunch
    zero_grads: FastLaunch
    grid_grad: FastLaunch
    particle_grad: FastLaunch
    phases: list[FastLaunch]  # the parallel path's substep phases, in order


class SimulationDiverged(RuntimeError):
    """Particles became non-finite or ran away; the episode must be reset."""


@dataclass(frozen=True)
class ColliderParams:
    """Static parameters of one collider: kind (BOX/CAPSULE/KNIFE), size (4 floats), friction."""

    kind: int
    size: tuple[float, float, float, float]
    friction: float


@ti.func
def _bspline(fx):
    """Quadratic B-spline weights (3 nodes per axis) and their derivatives, fx in cell units."""
    w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
    dw = [fx - 1.5, -2.0 * (fx - 1.0), fx - 0.5]
    return w, dw


@ti.func
def _xyz(v):
    """The first three components of a 4-vector (a grid node's momentum, without its mass)."""
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _columns(A):
    """The three columns of a 3x3 matrix, as vectors."""
    return (ti.Vector([A[0, 0], A[1, 0], A[2, 0]]), ti.Vector([A[0, 1], A[1, 1], A[2, 1]]),
            ti.Vector([A[0, 2], A[1, 2], A[2, 2]]))


@ti.func
def _scale_columns(A, d):
    """A @ diag(d) for a 3x3 A and a 3-vector d."""
    return ti.Matrix([[A[0, 0] * d[0], A[0, 1] * d[1], A[0, 2] * d[2]],
                      [A[1, 0] * d[0], A[1, 1] * d[1], A[1, 2] * d[2]],
                      [A[2, 0] * d[0], A[2, 1] * d[1], A[2, 2] * d[2]]])


@ti.data_oriented
class MPMSolver:
    """Fields and kernels for one action step of S substeps.

    Args:
        res: derived resolution (dx, dt, substeps, grid origin/shape, p_vol).
        physics: task physics (material, gravity, floor, softness).
        colliders: static parameters of each collider, in pose-array order.
        capacity: particle capacity; ``load`` of more particles raises ValueError.
        serial: run every loop on one thread (no dispatch overhead); False for large scenes/GPUs.
        svd: 'jacobi' (default: warm-started Jacobi, ``sim/svd3.py``) or 'taichi' (``ti.svd``, the
            reference; the same decomposition up to rounding, ~2x slower).
    """

    def __init__(self, res: Resolution, physics: PhysicsConfig, colliders: list[ColliderParams], capacity: int,
                 serial: bool = True, svd: str = "jacobi"):
        init_taichi()
        if svd not in ("jacobi", "taichi"):
            raise ValueError(f"svd must be 'jacobi' or 'taichi', got {svd!r}")
        self._svd = svd
        self.res, self.physics, self.capacity = res, physics, int(capacity)
        self.S = res.substeps
        #: Frame that holds the env's persistent state; frames 0..S are the substep tape that
        #: differentiable rollouts overwrite freely.
        self.HOME = self.S + 1
        self.K = len(colliders)
        self.colliders = list(colliders)
        self.n = 0
        self.owner = None  # weakref to the DoughEnv whose state the HOME frame holds
        # Taichi's CPU thread-pool dispatch costs ~70-90 us per parallel loop here, more than a
        # whole loop over a few thousand particles; serial kernels win at the CPU profile's sizes.
        self._serial = bool(serial)
        real = real_dtype()
        self.real = real
        S, cap, K = self.S, self.capacity, max(1, self.K)
        gshape = res.grid_shape
        mat = physics.material
        # Compile-time constants (Python floats baked into the kernels).
        self._dx, self._inv_dx, self._dt = res.dx, 1.0 / res.dx, res.dt
        self._p_vol = res.p_vol
        self._p_mass = mat.density * res.p_vol
        self._mu, self._lam, self._yield = mat.mu, mat.lam, mat.yield_stress
        self._min_sig = mat.min_singular_value
        self._gravity = physics.effective_gravity
        self._ground_mu = physics.ground_friction
        self._floor = physics.floor_height
        self._margin = physics.wall_margin
        self._softness = physics.contact_softness
        # Largest SDF value at which a node still feels a tool: phi <= 0, or influence
        # exp(-softness phi) > 0.1 (see _collide).
        self._contact_reach = math.log(10.0) / self._softness if self._softness > 0 else 0.0
        self._origin = res.grid_origin
        self._shape = gshape
        self._hi = tuple(o + (n - 1) * res.dx for o, n in zip(res.grid_origin, gshape))
        # Particles stay where their whole 3x3x3 stencil is on the grid: index space [1, n-2].
        lo_clamp = [o + res.dx for o in res.grid_origin]
        lo_clamp[1] = max(lo_clamp[1], physics.particle_lower_bound_cells * res.dx)
        self._lo_clamp = tuple(lo_clamp)
        self._hi_clamp = tuple(o + (n - 2) * res.dx - 1e-6 for o, n in zip(res.grid_origin, gshape))

        vec, mat3 = ti.Vector.field, ti.Matrix.field
        self.x = vec(3, real, shape=(S + 2, cap), needs_grad=True)      # positions, m
        self.v = vec(3, real, shape=(S + 2, cap), needs_grad=True)      # velocities, m/s
        self.C = mat3(3, 3, real, shape=(S + 2, cap), needs_grad=True)  # APIC affine velocity, 1/s
        self.F = mat3(3, 3, real, shape=(S + 2, cap), needs_grad=True)  # deformation gradient
        self.F_tmp = mat3(3, 3, real, shape=(S, cap), needs_grad=True)  # trial F
        self.U = mat3(3, 3, real, shape=(S, cap), needs_grad=True)
        self.V = mat3(3, 3, real, shape=(S, cap), needs_grad=True)
        self.sig = vec(3, real, shape=(S, cap), needs_grad=True)
        self.affine = mat3(3, 3, real, shape=(S, cap), needs_grad=True)  # stress + m C
        # Momentum (kg m/s, components 0-2) and mass (kg, component 3) in one 4-vector per node:
        # P2G's 27 read-modify-writes per particle then touch one 16-byte slot, not two arrays
        # (the scatter alone measured 55 -> 33 ns per particle).
        self.grid_mm = vec(4, real, shape=(S,) + gshape, needs_grad=True)
        self.grid_v = vec(3, real, shape=(S,) + gshape, needs_grad=True)   # updated velocity
        # Per substep, the node box [lo, hi) that P2G touches. Grid work (clear, update, zeroing
        # grads) is restricted to it: the dough covers a few percent of the scene grid.
        self.box = ti.Vector.field(3, ti.i32, shape=(S, 2))
        self.col_pos = vec(3, real, shape=(S + 1, K), needs_grad=True)
        self.col_quat = vec(4, real, shape=(S + 1, K), needs_grad=True)
        self.col_size = vec(4, real, shape=K)
        self.col_kind = ti.field(ti.i32, shape=K)
        self.col_mu = ti.field(real, shape=K)
        self.diag = ti.field(real, shape=2)  # [non-finite count, max speed]
        for i, c in enumerate(colliders):
            self.col_kind[i] = c.kind
            self.col_size[i] = c.size
            self.col_mu[i] = c.friction
        self._npdt = np.float64 if real == ti.f64 else np.float32
        # Every kernel the per-step paths launch, through FastLaunch (sim/fast_launch.py): Taichi's
        # Python side costs more per launch than most of these kernels' work.
        fl = FastLaunch
        self._launch = _Launchers(
            get_state=fl(self._fields_to_arrays, self.x, self.v, self.C, self.F),
            put_state=fl(self._arrays_to_fields, self.x, self.v, self.C, self.F),
            get_grad=fl(self._fields_to_arrays, self.x.grad, self.v.grad, self.C.grad, self.F.grad),
            put_grad=fl(self._arrays_to_fields, self.x.grad, self.v.grad, self.C.grad, self.F.grad),
            collider_grads=fl(self._collider_grads_to), advance=fl(self._advance_fused), copy=fl(self.copy_frame),
            zero_grads=fl(self._zero_grads), grid_grad=fl(self.grid_grad), particle_grad=fl(self.particle_grad),
            phases=[fl(getattr(self, k)) for k in ("compute_F_tmp", "svd", "plasticity_stress", "clear_grid",
                                                  "compute_box", "p2g", "grid_op", "g2p")])

    @property
    def speed_limit(self) -> float:
        """Fastest healthy particle, m/s: one cell per substep (beyond it MPM is unstable)."""
        return self._dx / self._dt

    # ------------------------------------------------------------------ host I/O

    def load(self, x: np.ndarray, v: np.ndarray | None = None, C: np.ndarray | None = None,
             F: np.ndarray | None = None, frame: int = 0) -> None:
        """Set the particle state at ``frame``; missing v, C default to 0 and F to I."""
        n = x.shape[0]
        if n > self.capacity:
            raise ValueError(f"{n} particles exceed the simulator capacity {self.capacity}")
        self.n = n
        full = lambda a, shape: np.concatenate([a, np.zeros((self.capacity - n,) + shape)])  # noqa: E731
        eye = np.broadcast_to(np.eye(3), (n, 3, 3))
        # The whole capacity: unused slots get zeros (never read, but never stale NaN either).
        self._launch.put_state(frame, self.capacity, *self._host((
            full(x, (3,)), full(np.zeros((n, 3)) if v is None else v, (3,)),
            full(np.zeros((n, 3, 3)) if C is None else C, (3, 3)), full(eye if F is None else F, (3, 3)))))

    @ti.kernel
    def _fields_to_arrays(self, X: ti.template(), V: ti.template(), Cf: ti.template(), Ff: ti.template(),
                          f: ti.i32, n: ti.i32, x: ti.types.ndarray(), v: ti.types.ndarray(),
                          C: ti.types.ndarray(), F: ti.types.ndarray()):
        # X..Ff are the state fields (self.x, ...) or their gradients (self.x.grad, ...).
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            for i in ti.static(range(3)):
                x[p, i] = X[f, p][i]
                v[p, i] = V[f, p][i]
                for j in ti.static(range(3)):
                    C[p, i, j] = Cf[f, p][i, j]
                    F[p, i, j] = Ff[f, p][i, j]

    @ti.kernel
    def _arrays_to_fields(self, X: ti.template(), V: ti.template(), Cf: ti.template(), Ff: ti.template(),
                          f: ti.i32, n: ti.i32, x: ti.types.ndarray(), v: ti.types.ndarray(),
                          C: ti.types.ndarray(), F: ti.types.ndarray()):
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            for i in ti.static(range(3)):
                X[f, p][i] = x[p, i]
                V[f, p][i] = v[p, i]
                for j in ti.static(range(3)):
                    Cf[f, p][i, j] = C[p, i, j]
                    Ff[f, p][i, j] = F[p, i, j]

    def _buffers(self):
        n, npdt = self.n, self._npdt
        return (np.empty((n, 3), npdt), np.empty((n, 3), npdt), np.empty((n, 3, 3), npdt), np.empty((n, 3, 3), npdt))

    def _host(self, arrays) -> tuple[np.ndarray, ...]:
        # In the solver's precision: one compiled transfer kernel (and its fast launch) for every
        # caller; the kernel would round to it anyway, so the values are the same.
        return tuple(np.ascontiguousarray(a, dtype=self._npdt) for a in arrays)

    def read_frame(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x (n,3), v (n,3), C (n,3,3), F (n,3,3)) at ``frame`` as fresh numpy arrays."""
        bufs = self._buffers()
        self._launch.get_state(frame, self.n, *bufs)
        return bufs

    def write_frame(self, frame: int, x, v, C, F) -> None:
        """Set the state of the current n particles at ``frame`` (numpy arrays or CPU tensors)."""
        self._launch.put_state(frame, self.n, *self._host((x, v, C, F)))

    def read_grad(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Gradients of x, v, C, F at ``frame``."""
        bufs = self._buffers()
        self._launch.get_grad(frame, self.n, *bufs)
        return bufs

    def write_grad(self, frame: int, gx, gv, gC, gF) -> None:
        """Seed the gradients of x, v, C, F at ``frame``."""
        self._launch.put_grad(frame, self.n, *self._host((gx, gv, gC, gF)))

    def collider_grads(self) -> tuple[np.ndarray, np.ndarray]:
        """Gradients w.r.t. collider poses: pos (S+1, K, 3), quat (S+1, K, 4), float64."""
        gpos, gquat = np.zeros((self.S + 1, self.K, 3)), np.zeros((self.S + 1, self.K, 4))
        if self.K:
            self._launch.collider_grads(gpos, gquat)  # one launch; Field.to_numpy costs ~150 us each
        return gpos, gquat

    @ti.kernel
    def _collider_grads_to(self, gpos: ti.types.ndarray(dtype=ti.f64, ndim=3),
                           gquat: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        ti.loop_config(serialize=True)
        for t in range(self.S + 1):
            for c in range(self.K):
                for d in ti.static(range(3)):
                    gpos[t, c, d] = self.col_pos.grad[t, c][d]
                for d in ti.static(range(4)):
                    gquat[t, c, d] = self.col_quat.grad[t, c][d]


    def set_collider_poses(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Collider poses for substeps 0..S: pos (S+1, K, 3), quat (S+1, K, 4) (w, x, y, z)."""
        if self.K == 0:
            return
        self.col_pos.from_numpy(np.ascontiguousarray(pos, dtype=self._npdt))
        self.col_quat.from_numpy(np.ascontiguousarray(quat, dtype=self._npdt))

    @ti.kernel
    def copy_frame(self, src: ti.i32, dst: ti.i32, n: ti.i32):
        """Copy the particle state of frame ``src`` to frame ``dst`` (start the next action step)."""
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._copy_at(src, dst, p)

    # ------------------------------------------------------------------ forward kernels

    @ti.func
    def _compute_F_tmp_at(self, s, p):
        self.F_tmp[s, p] = (ti.Matrix.identity(self.real, 3) + self._dt * self.C[s, p]) @ self.F[s, p]

    @ti.kernel
    def compute_F_tmp(self, s: ti.i32, n: ti.i32):
        """F_tmp = (I + dt C) F."""
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._compute_F_tmp_at(s, p)

    @ti.func
    def _svd_at(self, s, p):
        if ti.static(self._svd == "taichi"):
            U, S, V = ti.svd(self.F_tmp[s, p], self.real)
            self.U[s, p] = U
            self.V[s, p] = V
            self.sig[s, p] = ti.Vector([S[0, 0], S[1, 1], S[2, 2]])
        else:
            # Warm start from the previous substep's V; substep 0 starts cold so that a step's
            # result depends only on its input state (forward and backward recompute agree).
            V0 = ti.Matrix.identity(self.real, 3)
            if s > 0:
                V0 = self.V[s - 1, p]
            U, sig, V = svd3(self.F_tmp[s, p], V0, self.real)
            self.U[s, p] = U
            self.V[s, p] = V
            self.sig[s, p] = sig

    @ti.kernel
    def svd(self, s: ti.i32, n: ti.i32):
        """F_tmp = U diag(sig) V^T (forward only; its adjoint is :meth:`svd_grad`)."""
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._svd_at(s, p)

    @ti.func
    def _plasticity_stress_at(self, s, p):
        sig = self.sig[s, p]
        sig_c = ti.max(sig, self._min_sig)
        # Elastic particles keep sig (clamped), exp(log(m)) = m: no exp for them. The adjoint
        # (_pointwise_grad_at) recomputes the general formula, equal to rounding.
        sig_new = sig_c
        # Most particles are elastic most substeps, and that needs no log: with m = min(sig_c),
        # |eps_hat|^2 = 1/3 sum_{i<j} log(c_i / c_j)^2 <= 1/3 sum_{i<j} (c_i - c_j)^2 / m^2, so
        # below the yield radius r = tau_Y / (2 mu) when sum (c_i - c_j)^2 <= 3 r^2 m^2. The bound
        # is 1-3% above |eps_hat| near r, far more than rounding: the result is bitwise the same.
        d01, d02, d12 = sig_c[0] - sig_c[1], sig_c[0] - sig_c[2], sig_c[1] - sig_c[2]
        m = ti.min(sig_c[0], sig_c[1], sig_c[2])
        r = self._yield / (2.0 * self._mu)
        if d01 * d01 + d02 * d02 + d12 * d12 > (3.0 * r * r) * (m * m):
            eps = ti.log(sig_c)
            eps_hat = eps - (eps[0] + eps[1] + eps[2]) / 3.0
            nrm = eps_hat.norm(1e-20)
            # Return mapping: shrink the deviator by max(dgamma, 0).
            dgamma = nrm - r
            if dgamma > 0:
                sig_new = ti.exp(eps - (dgamma / nrm) * eps_hat)
        U = self.U[s, p]
        V = self.V[s, p]
        US = _scale_columns(U, sig_new)
        self.F[s + 1, p] = US @ V.transpose()
        J = sig_new[0] * sig_new[1] * sig_new[2]
        # (F_new - R) F_new^T = U (D - I) V^T V D U^T = U (D - I) D U^T (V orthonormal): no V.
        tau = (2.0 * self._mu) * _scale_columns(U, (sig_new - 1.0) * sig_new) @ U.transpose() + \
            ti.Matrix.identity(self.real, 3) * self._lam * J * (J - 1.0)
        self.affine[s, p] = (-self._dt * self._p_vol * 4.0 * self._inv_dx * self._inv_dx) * tau + \
            self._p_mass * self.C[s, p]

    @ti.kernel
    def plasticity_stress(self, s: ti.i32, n: ti.i32):
        """Von Mises return mapping on Hencky strain, then fixed-corotated Kirchhoff stress.

        eps = log(max(sig, min_sig)); eps_hat = eps - mean(eps); dgamma = |eps_hat| - tau_Y/(2 mu);
        if dgamma > 0, eps -= dgamma * eps_hat / |eps_hat|. F_new = U diag(exp eps) V^T.
        tau = 2 mu (F - R) F^T + lam J (J - 1) I with R = U V^T; the P2G affine term is
        -dt p_vol 4/dx^2 tau + p_mass C.
        """
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._plasticity_stress_at(s, p)

    @ti.func
    def _clear_grid_at(self, s, I):
        self.grid_mm[s, I] = ti.Vector([0.0, 0.0, 0.0, 0.0])

    @ti.kernel
    def clear_grid(self, s: ti.i32):
        """Zero the grid of substep s."""
        ti.loop_config(serialize=self._serial)
        for I in ti.grouped(ti.ndrange(*self._shape)):
            self._clear_grid_at(s, I)

    @ti.func
    def _stencil(self, xp):
        Xp = (xp - ti.Vector(self._origin)) * self._inv_dx
        base = ti.cast(ti.floor(Xp - 0.5), ti.i32)
        fx = Xp - ti.cast(base, self.real)
        return base, fx

    @ti.func
    def _p2g_at(self, s, p):
        base, fx = self._stencil(self.x[s, p])
        w, _ = _bspline(fx)
        # Node (i, j, k) gets weight * (mv + A (off - fx) dx). The part that does not depend on
        # the node and A's columns are hoisted, and the sums are built up along the stencil's
        # axes: ~12 flops a node instead of ~25 (P2G was ~25% of the forward).
        Ad = self.affine[s, p] * self._dx
        b = self._p_mass * self.v[s, p] - Ad @ fx
        a0, a1, a2 = _columns(Ad)
        for i in ti.static(range(3)):
            bi = b + ti.static(float(i)) * a0
            for j in ti.static(range(3)):
                bij = bi + ti.static(float(j)) * a1
                wij = w[i][0] * w[j][1]
                for k in ti.static(range(3)):
                    weight = wij * w[k][2]
                    node = base + ti.Vector([i, j, k])
                    dmv = weight * (bij + ti.static(float(k)) * a2)
                    self.grid_mm[s, node] += ti.Vector([dmv[0], dmv[1], dmv[2], weight * self._p_mass])

    @ti.kernel
    def p2g(self, s: ti.i32, n: ti.i32):
        """Scatter mass and APIC momentum of substep s to the grid (27 nodes per particle)."""
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._p2g_at(s, p)

    @ti.func
    def _collide(self, s, c: ti.template(), xw, v, grad_m):
        kind = ti.static(self.colliders[c].kind)
        size = ti.static(self.colliders[c].size)
        mu = ti.static(self.colliders[c].friction)
        pos1 = self.col_pos[s + 1, c]
        q1 = self.col_quat[s + 1, c]
        # Contact acts where phi < reach; phi >= |xw - pos1| - bounding radius, so nodes outside
        # the bounding sphere grown by the reach skip the SDF (most of the dough's nodes, most
        # substeps). Exact: those nodes are inactive either way.
        near_r = ti.static(bounding_radius(kind, size) + self._contact_reach + 1e-6)
        phi = 1.0
        n_local = ti.Vector([0.0, 0.0, 1.0])
        rel = xw - pos1
        if rel.norm_sqr() < near_r * near_r:
            phi, n_local = sdf_normal_static(kind, size, quat_rotate_inv(q1, rel))
        influence = ti.min(ti.exp(-phi * self._softness), 1.0)
        out = v
        active = 0
        if phi <= 0:
            active = 1
        if ti.static(self._softness > 0):
            if influence > 0.1:
                active = 1
        if active:
            pos0 = self.col_pos[s, c]
            q0 = self.col_quat[s, c]
            # Rigid-motion velocity of the tool at this node over the substep.
            local = quat_rotate_inv(q0, xw - pos0)
            vc = (quat_rotate(q1, local) + pos1 - xw) / self._dt
            nrm = quat_rotate(q1, n_local)
            if ti.static(kind == BOX):
                # In or near a box thinner than the B-spline support the face normal may point away from
                # the dough; the grid-mass gradient says which side the dough is on. Without this
                # flip a lifting spatula scoops the dough below it (measured at dx = 1/32, 1/48).
                if nrm.dot(grad_m) < 0:
                    nrm = -nrm
            vr = v - vc
            vn = vr.dot(nrm)
            vt = vr - ti.min(vn, 0.0) * nrm
            if vn < 0:
                vt_norm = vt.norm(1e-20)
                vt = vt * (ti.max(0.0, vt_norm + mu * vn) / vt_norm)
            # Grid contact lets particles between nodes slip into a fast tool (a knife passing the
            # dough's floor layer); expel them at penetration_rate x depth (<= dx): a rate, so the
            # correction per action step does not depend on the substep count. Measured on a
            # CutRearrange cut: 66 particles left inside the blade's path without, 7 with.
            # (One assignment, no nested branch: Taichi 1.7 autodiff mishandles nested local stores.)
            # Knife only: for pressing tools the original contact already matches (press test).
            k_push = ti.static(self.physics.penetration_rate if kind == KNIFE else 0.0)
            push = k_push * ti.min(ti.max(-phi, 0.0), self._dx)
            out = vc + (1.0 - influence) * vr + influence * vt + push * nrm
        return out

    @ti.func
    def _mass_diff(self, s, I, d: ti.template()):
        """Central difference of grid mass along axis d (clamped at the grid border), unscaled."""
        e = ti.Vector.unit(3, d, ti.i32)
        return self.grid_mm[s, ti.min(I + e, ti.Vector(self._shape) - 1)][3] - self.grid_mm[s, ti.max(I - e, 0)][3]

    @ti.func
    def _grid_op_at(self, s, I):
        mm = self.grid_mm[s, I]
        m = mm[3]
        v_out = ti.Vector([0.0, 0.0, 0.0])
        if m > 1e-12:
            v = _xyz(mm) / m + self._dt * ti.Vector(self._gravity)
            xw = ti.Vector(self._origin) + ti.cast(I, self.real) * self._dx
            grad_m = ti.Vector([self._mass_diff(s, I, 0), self._mass_diff(s, I, 1), self._mass_diff(s, I, 2)])
            for c in ti.static(range(self.K)):
                v = self._collide(s, c, xw, v, grad_m)
            # Floor: Coulomb friction on the tangential velocity, no penetration.
            if xw[1] < self._floor and v[1] < 0:
                if ti.static(self._ground_mu >= 10.0):
                    v = ti.Vector([0.0, 0.0, 0.0])
                else:
                    vn = v[1]
                    vt = ti.Vector([v[0], 0.0, v[2]])
                    vt_norm = vt.norm(1e-20)
                    v = vt * (ti.max(0.0, vt_norm + self._ground_mu * vn) / vt_norm)
            # Slip walls on the grid's x/z faces and top: zero the outward component.
            for d in ti.static((0, 2)):
                if xw[d] < self._origin[d] + self._margin and v[d] < 0:
                    v[d] = 0.0
                if xw[d] > self._hi[d] - self._margin and v[d] > 0:
                    v[d] = 0.0
            if xw[1] > self._hi[1] - self._margin and v[1] > 0:
                v[1] = 0.0
            v_out = v
        self.grid_v[s, I] = v_out

    @ti.kernel
    def grid_op(self, s: ti.i32):
        """Grid update over substep s's node box: momentum -> velocity, gravity, tool contact, floor, walls.

        The box comes from the ``box`` field, not from arguments: Taichi's Python side spends
        ~35 us marshalling two vector arguments per launch, and the backward launches this
        kernel's adjoint every substep.
        """
        ti.loop_config(serialize=self._serial)
        for I in ti.grouped(ti.ndrange((self.box[s, 0][0], self.box[s, 1][0]), (self.box[s, 0][1], self.box[s, 1][1]),
                                       (self.box[s, 0][2], self.box[s, 1][2]))):
            self._grid_op_at(s, I)

    @ti.func
    def _box_at(self, s, n):
        self.box[s, 0] = ti.Vector(self._shape, ti.i32)
        self.box[s, 1] = ti.Vector([0, 0, 0])
        for p in range(n):
            base, _ = self._stencil(self.x[s, p])
            for d in ti.static(range(3)):
                ti.atomic_min(self.box[s, 0][d], base[d])
                ti.atomic_max(self.box[s, 1][d], base[d] + 3)
        for d in ti.static(range(3)):  # an empty box when there are no particles
            self.box[s, 1][d] = ti.max(self.box[s, 1][d], self.box[s, 0][d])

    @ti.func
    def _box_serial(self, s, n):
        """:meth:`_box_at` for serial loops: min/max in locals, not atomics on the field."""
        lo = ti.Vector(self._shape, ti.i32)
        hi = ti.Vector([0, 0, 0])
        for p in range(n):
            base, _ = self._stencil(self.x[s, p])
            lo = ti.min(lo, base)
            hi = ti.max(hi, base + 3)
        self.box[s, 0] = lo
        self.box[s, 1] = ti.max(hi, lo)  # an empty box when there are no particles

    @ti.kernel
    def compute_box(self, s: ti.i32, n: ti.i32):
        """Node box [lo, hi) of substep s's P2G stencils."""
        self._box_at(s, n)

    def grid_box(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) node box of substep s, as numpy int vectors."""
        b = self.box.to_numpy()[s]
        return b[0], b[1]

    @ti.func
    def _clear_box(self, s):
        # One node more on each side: the contact-normal mass gradient reads the neighbours.
        lo = ti.max(self.box[s, 0] - 1, 0)
        hi = ti.min(self.box[s, 1] + 1, ti.Vector(self._shape, ti.i32))
        # Nested loops, not ti.grouped(ndrange): a serial ndrange recovers each index with integer
        # division and modulo, which cost as much as the stores here.
        for i in range(lo[0], hi[0]):
            for j in range(lo[1], hi[1]):
                for k in range(lo[2], hi[2]):
                    self._clear_grid_at(s, ti.Vector([i, j, k]))

    @ti.func
    def _g2p_at(self, s, p):
        base, fx = self._stencil(self.x[s, p])
        w, _ = _bspline(fx)
        # v = sum_n w_n g_n and C = 4/dx sum_n w_n g_n (off_n - fx)^T = 4/dx (M - v fx^T), where
        # column d of M is sum_n w_n g_n off_n[d]: partial sums along the stencil's axes build v
        # and M with ~10 flops a node instead of ~20.
        new_v = ti.Vector([0.0, 0.0, 0.0])
        m0 = ti.Vector([0.0, 0.0, 0.0])
        m1 = ti.Vector([0.0, 0.0, 0.0])
        m2 = ti.Vector([0.0, 0.0, 0.0])
        for i in ti.static(range(3)):
            si = ti.Vector([0.0, 0.0, 0.0])
            for j in ti.static(range(3)):
                wij = w[i][0] * w[j][1]
                sij = ti.Vector([0.0, 0.0, 0.0])
                for k in ti.static(range(3)):
                    wg = (wij * w[k][2]) * self.grid_v[s, base + ti.Vector([i, j, k])]
                    sij += wg
                    if ti.static(k > 0):
                        m2 += ti.static(float(k)) * wg
                si += sij
                if ti.static(j > 0):
                    m1 += ti.static(float(j)) * sij
            new_v += si
            if ti.static(i > 0):
                m0 += ti.static(float(i)) * si
        self.v[s + 1, p] = new_v
        self.C[s + 1, p] = (4.0 * self._inv_dx) * (ti.Matrix.cols([m0, m1, m2]) - new_v.outer_product(fx))
        xn = self.x[s, p] + self._dt * new_v
        self.x[s + 1, p] = ti.min(ti.max(xn, ti.Vector(self._lo_clamp)), ti.Vector(self._hi_clamp))

    @ti.kernel
    def g2p(self, s: ti.i32, n: ti.i32):
        """Gather velocity and APIC C from the grid; advect; clamp to the grid interior."""
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            self._g2p_at(s, p)

    @ti.func
    def _copy_at(self, src, dst, p):
        self.x[dst, p] = self.x[src, p]
        self.v[dst, p] = self.v[src, p]
        self.C[dst, p] = self.C[src, p]
        self.F[dst, p] = self.F[src, p]

    @ti.func
    def _health_at(self, f, p):
        """(1, 0) for a non-finite particle of frame f, else (0, its speed)."""
        bad = 0
        for i in ti.static(range(3)):
            xi, vi = self.x[f, p][i], self.v[f, p][i]
            if ti.math.isnan(xi) or ti.math.isnan(vi) or ti.abs(vi) > 1e30 or ti.abs(xi) > 1e30:
                bad = 1
        speed = 0.0
        if not bad:
            speed = self.v[f, p].norm()
        return bad, speed

    @ti.kernel
    def _advance_fused(self, n: ti.i32, pose: ti.types.ndarray(dtype=ti.f64, ndim=3), src: ti.i32, dst: ti.i32,
                       max_speed: ti.f64) -> ti.types.vector(2, ti.f64):
        # One launch per action step (Taichi's launch costs ~25 us here, each numpy argument
        # ~25 us more): pose upload (pose = pos | quat, (S+1, K, 7)), frame copy, the S substeps,
        # the health check and the conditional copy back.
        # One serial outer loop, so the phases run in order and locals carry between them.
        ti.loop_config(serialize=True)
        for _ in range(1):
            for t in range(self.S + 1):
                for c in range(self.K):
                    self.col_pos[t, c] = ti.Vector([pose[t, c, 0], pose[t, c, 1], pose[t, c, 2]], self.real)
                    self.col_quat[t, c] = ti.Vector([pose[t, c, 3], pose[t, c, 4], pose[t, c, 5], pose[t, c, 6]],
                                                    self.real)
            if src != 0:
                for p in range(n):
                    self._copy_at(src, 0, p)
            for s in range(self.S):
                for p in range(n):
                    self._compute_F_tmp_at(s, p)
                    self._svd_at(s, p)
                    self._plasticity_stress_at(s, p)
                self._box_serial(s, n)
                self._clear_box(s)
                for p in range(n):
                    self._p2g_at(s, p)
                lo, hi = self.box[s, 0], self.box[s, 1]
                for i in range(lo[0], hi[0]):  # nested, see _clear_box
                    for j in range(lo[1], hi[1]):
                        for k in range(lo[2], hi[2]):
                            self._grid_op_at(s, ti.Vector([i, j, k]))
                for p in range(n):
                    self._g2p_at(s, p)
            n_bad, vmax = 0, 0.0
            for p in range(n):
                bad, speed = self._health_at(self.S, p)
                n_bad += bad
                vmax = ti.max(vmax, speed)
            self.diag[0] = n_bad
            self.diag[1] = vmax
            if dst >= 0 and n_bad == 0 and vmax <= max_speed:
                for p in range(n):
                    self._copy_at(self.S, dst, p)
        return ti.Vector([self.diag[0], self.diag[1]], ti.f64)

    def substep(self, s: int) -> None:
        """Advance frame s -> s+1."""
        n = self.n
        F_tmp, svd, stress, clear, box, p2g, grid_op, g2p = self._launch.phases
        F_tmp(s, n)
        svd(s, n)
        stress(s, n)
        clear(s)
        box(s, n)
        p2g(s, n)
        grid_op(s)
        g2p(s, n)

    def advance(self, col_pos: np.ndarray, col_quat: np.ndarray, src: int = 0, dst: int = -1,
                max_speed: float = math.inf) -> tuple[int, float]:
        """One action step: frame ``src`` -> frames 0..S, then frame S -> ``dst`` if healthy.

        Args:
            col_pos: (S+1, K, 3) collider positions at substeps 0..S, metres.
            col_quat: (S+1, K, 4) collider orientations (w, x, y, z).
            src: frame the step starts from (copied to frame 0 unless it is 0).
            dst: frame that receives the result if no particle is non-finite and none is faster
                than ``max_speed`` (m/s); -1 keeps it in frame S only.

        Returns:
            (number of non-finite particles, max speed in m/s) at frame S.

        Serial solvers run it all in one fused kernel (the same funcs as the per-phase kernels
        that the backward pass replays); parallel ones launch each phase.
        """
        pos = np.ascontiguousarray(col_pos, dtype=np.float64)
        quat = np.ascontiguousarray(col_quat, dtype=np.float64)
        if pos.shape != (self.S + 1, self.K, 3) or quat.shape != (self.S + 1, self.K, 4):
            raise ValueError(f"expected poses (S+1, K, 3|4) = ({self.S + 1}, {self.K}, 3|4), got "
                             f"{pos.shape}, {quat.shape}")
        if self._serial:
            # an empty array has no data to pass; with K = 0 the kernel reads none of it
            pose = np.concatenate([pos, quat], -1) if self.K else np.zeros((self.S + 1, 1, 7))
            bad, vmax = self._launch.advance(self.n, pose, src, dst, float(max_speed))
            return int(bad), float(vmax)
        self.set_collider_poses(pos, quat)
        if src != 0:
            self._launch.copy(src, 0, self.n)
        for s in range(self.S):
            self.substep(s)
        bad, vmax = self.health(self.S)
        if dst >= 0 and bad == 0 and vmax <= max_speed:
            self._launch.copy(self.S, dst, self.n)
        return bad, vmax

    @ti.kernel
    def _check(self, f: ti.i32, n: ti.i32):
        self.diag[0] = 0.0
        self.diag[1] = 0.0
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            bad, speed = self._health_at(f, p)
            if bad:
                self.diag[0] += 1.0
            else:
                ti.atomic_max(self.diag[1], speed)

    def health(self, frame: int) -> tuple[int, float]:
        """(number of non-finite particles, max speed in m/s) at ``frame``."""
        self._check(frame, self.n)
        d = self.diag.to_numpy()
        return int(d[0]), float(d[1])

    # ------------------------------------------------------------------ adjoints

    @ti.func
    def _g2p_grad_at(self, s, p):
        """Adjoint of g2p: x/v/C grads of frame s+1 -> grid_v.grad[s] (scatter) and x.grad[s]."""
        xs = self.x[s, p]
        base, fx = self._stencil(xs)
        w, dw = _bspline(fx)
        # Re-evaluate the advection clamp: clamped axes pass no gradient.
        gx1 = self.x.grad[s + 1, p]
        new_v = self.v[s + 1, p]
        xn = xs + self._dt * new_v
        for d in ti.static(range(3)):
            if xn[d] < self._lo_clamp[d] or xn[d] > self._hi_clamp[d]:
                gx1[d] = 0.0
        gv = self.v.grad[s + 1, p] + self._dt * gx1
        gC = self.C.grad[s + 1, p]
        # Node n gets w_n h_n with h_n = gv + c (off_n - fx), c = 4/dx gC; built up along the
        # stencil's axes from h0 = gv - c fx and c's columns. d/dfx of the weights contracts with
        # q_n = g_n . h_n; grad_w_n = (dw_i w_j w_k, w_i dw_j w_k, w_i w_j dw_k) is factored into
        # partial sums over k, then j, so each node costs ~15 flops instead of ~35.
        c = (4.0 * self._inv_dx) * gC
        c0, c1, c2 = _columns(c)
        h0 = gv - c @ fx
        gfx = ti.Vector([0.0, 0.0, 0.0])
        for i in ti.static(range(3)):
            hi = h0 + ti.static(float(i)) * c0
            aw_i = 0.0  # sum_j w_j sum_k w_k q
            ad_i = 0.0  # sum_j dw_j sum_k w_k q
            bd_i = 0.0  # sum_j w_j sum_k dw_k q
            for j in ti.static(range(3)):
                hij = hi + ti.static(float(j)) * c1
                wij = w[i][0] * w[j][1]
                qw = 0.0
                qd = 0.0
                for k in ti.static(range(3)):
                    node = base + ti.Vector([i, j, k])
                    h = hij + ti.static(float(k)) * c2
                    q = self.grid_v[s, node].dot(h)
                    self.grid_v.grad[s, node] += (wij * w[k][2]) * h
                    qw += w[k][2] * q
                    qd += dw[k][2] * q
                aw_i += w[j][1] * qw
                ad_i += dw[j][1] * qw
                bd_i += w[j][1] * qd
            gfx += ti.Vector([dw[i][0] * aw_i, w[i][0] * ad_i, w[i][0] * bd_i])
        # The explicit -fx in (off - fx): sum_n w_n (-c^T g_n) = -c^T new_v.
        gfx -= c.transpose() @ new_v
        self.x.grad[s, p] = gx1 + self._inv_dx * gfx  # the first write to x.grad[s] (see run_grad)

    @ti.func
    def _p2g_grad_at(self, s, p):
        """Adjoint of p2g: grid grads of substep s -> v.grad[s], affine.grad[s], x.grad[s] (gathers)."""
        base, fx = self._stencil(self.x[s, p])
        w, dw = _bspline(fx)
        # Runtime stencil loop (this is a hand-written adjoint, not Taichi autodiff, so runtime
        # loops are safe): it compiles in ~2 s instead of ~14 s unrolled and runs faster here
        # (a gather). G2P's adjoint stays unrolled: its atomic scatter is slower as a loop.
        W = ti.Matrix.rows([w[0], w[1], w[2]])
        dW = ti.Matrix.rows([dw[0], dw[1], dw[2]])
        A = self.affine[s, p]
        # Forward: node n gets w_n u_n, u_n = mv + A (off_n - fx) dx = b + i a0 + j a1 + k a2, and
        # w_n p_mass. With q_n = gmv_n . u_n + gm_n p_mass: d/dv = p_mass sw (sw = sum w_n gmv_n),
        # d/dA = dx (M - sw fx^T) with M[:, d] = sum_n w_n gmv_n off_n[d], and d/dfx = sum_n q_n
        # grad_w_n - dx A^T sw. Partial sums over k, then j, as in _g2p_grad_at.
        Ad = A * self._dx
        b0 = self._p_mass * self.v[s, p] - Ad @ fx
        a0, a1, a2 = _columns(Ad)
        sw = ti.Vector([0.0, 0.0, 0.0])
        m0 = ti.Vector([0.0, 0.0, 0.0])
        m1 = ti.Vector([0.0, 0.0, 0.0])
        m2 = ti.Vector([0.0, 0.0, 0.0])
        gfx = ti.Vector([0.0, 0.0, 0.0])
        # Nested loops rather than ndrange(3, 3, 3): see _clear_box.
        for i in range(3):
            fi = ti.cast(i, self.real)
            ui = b0 + fi * a0
            si = ti.Vector([0.0, 0.0, 0.0])
            aw_i = 0.0
            ad_i = 0.0
            bd_i = 0.0
            for j in range(3):
                fj = ti.cast(j, self.real)
                uij = ui + fj * a1
                wij = W[i, 0] * W[j, 1]
                sij = ti.Vector([0.0, 0.0, 0.0])
                qw = 0.0
                qd = 0.0
                for k in range(3):
                    fk = ti.cast(k, self.real)
                    node = base + ti.Vector([i, j, k])
                    gmm = self.grid_mm.grad[s, node]
                    gmv = _xyz(gmm)
                    wg = (wij * W[k, 2]) * gmv
                    sij += wg
                    m2 += fk * wg
                    q = gmv.dot(uij + fk * a2) + gmm[3] * self._p_mass
                    qw += W[k, 2] * q
                    qd += dW[k, 2] * q
                si += sij
                m1 += fj * sij
                aw_i += W[j, 1] * qw
                ad_i += dW[j, 1] * qw
                bd_i += W[j, 1] * qd
            sw += si
            m0 += fi * si
            gfx += ti.Vector([dW[i, 0] * aw_i, W[i, 0] * ad_i, W[i, 0] * bd_i])
        gA = self._dx * (ti.Matrix.cols([m0, m1, m2]) - sw.outer_product(fx))
        gv = self._p_mass * sw
        gfx -= Ad.transpose() @ sw
        self.v.grad[s, p] = gv  # first writes (see run_grad)
        self.affine.grad[s, p] = gA
        self.x.grad[s, p] += self._inv_dx * gfx

    @ti.func
    def _svd_adjoint(self, U, sg, V, J, K, gs):
        """Adjoint of F = U diag(sig) V^T given J = U^T gU, K = V^T gV and g_sig, in the split form
        that is exact at F = I.

        gF = U (diag(g_sig) + M) V^T, with a = J - J^T, b = K - K^T and
        M_ij = 0.5 (a_ij + b_ij) / (s_j - s_i) + 0.5 (a_ij - b_ij) / (s_i + s_j) for i != j
        (gaps clamped to |s_j - s_i| >= 1e-6). Only the skew parts of J and K matter, so any
        extension of the loss off the rotations gives the same gF.
        """
        a = J - J.transpose()
        b = K - K.transpose()
        M = ti.Matrix.zero(self.real, 3, 3)
        for i, j in ti.static(ti.ndrange(3, 3)):
            if ti.static(i == j):
                M[i, j] = gs[i]
            else:
                gap = sg[j] - sg[i]
                if ti.abs(gap) < 1e-6:
                    gap = 1e-6 if gap >= 0 else -1e-6
                tot = sg[i] + sg[j]
                if ti.abs(tot) < 1e-6:
                    tot = 1e-6
                M[i, j] = 0.5 * (a[i, j] + b[i, j]) / gap + 0.5 * (a[i, j] - b[i, j]) / tot
        return U @ M @ V.transpose()

    @ti.func
    def _pointwise_grad_at(self, s, p):
        """Adjoint of F_tmp, SVD, return mapping and stress of substep s for particle p.

        affine.grad[s] and F.grad[s+1] -> C.grad[s], F.grad[s] (+=). Hand-written like the stencil
        adjoints so that one kernel per substep holds all particle adjoints (each Taichi launch
        costs ~25 us of Python here, several times the work of a pointwise loop). Recomputes the
        forward of :meth:`_plasticity_stress_at` from the tape (U, sig, V).

        In terms of U, D = diag(sn) and V, as the forward computes them: F_new = U D V^T and
        tau = 2 mu U (D - I) D U^T + lam J (J - 1) I. Then with G = gF_new V, P = U^T G and
        Q = U^T (g_tau + g_tau^T) U: U^T gU = P D + 2 mu Q (D - I) D, V^T gV = P^T D and
        g_sn = diag(P) + mu diag(Q) (2 sn - 1) + g_J dJ/dsn (~270 flops instead of ~560).
        """
        U = self.U[s, p]
        V = self.V[s, p]
        sig = self.sig[s, p]
        m = ti.max(sig, self._min_sig)
        eps = ti.log(m)
        eh = eps - (eps[0] + eps[1] + eps[2]) / 3.0
        nrm = eh.norm(1e-20)
        dgamma = nrm - self._yield / (2.0 * self._mu)
        k = ti.max(dgamma, 0.0) / nrm
        sn = ti.exp(eps - k * eh)
        J = sn[0] * sn[1] * sn[2]
        gA = self.affine.grad[s, p]
        g_tau = (-self._dt * self._p_vol * 4.0 * self._inv_dx * self._inv_dx) * gA
        P = U.transpose() @ (self.F.grad[s + 1, p] @ V)
        Q = U.transpose() @ (g_tau + g_tau.transpose()) @ U
        e = (sn - 1.0) * sn
        Jm = _scale_columns(P, sn) + (2.0 * self._mu) * _scale_columns(Q, e)
        Km = _scale_columns(P.transpose(), sn)
        gJ = self._lam * (2.0 * J - 1.0) * g_tau.trace()
        g_sn = ti.Vector([P[0, 0] + self._mu * Q[0, 0] * (2.0 * sn[0] - 1.0) + gJ * sn[1] * sn[2],
                          P[1, 1] + self._mu * Q[1, 1] * (2.0 * sn[1] - 1.0) + gJ * sn[0] * sn[2],
                          P[2, 2] + self._mu * Q[2, 2] * (2.0 * sn[2] - 1.0) + gJ * sn[0] * sn[1]])
        # sn = exp(eps - k eh), k = max(nrm - tau_Y / (2 mu), 0) / nrm.
        g_e = g_sn * sn
        g_k = -eh.dot(g_e)
        g_eh = -k * g_e
        if dgamma > 0:
            g_eh += (g_k * self._yield / (2.0 * self._mu) / (nrm * nrm * nrm)) * eh
        g_eps = g_e + g_eh - (g_eh[0] + g_eh[1] + g_eh[2]) / 3.0
        g_sig = ti.Vector([0.0, 0.0, 0.0])
        for d in ti.static(range(3)):
            if sig[d] > self._min_sig:
                g_sig[d] = g_eps[d] / m[d]
        gF_tmp = self._svd_adjoint(U, sig, V, Jm, Km, g_sig)
        # F_tmp = (I + dt C) F.
        C = self.C[s, p]
        self.C.grad[s, p] = self._p_mass * gA + self._dt * gF_tmp @ self.F[s, p].transpose()  # first writes
        self.F.grad[s, p] = (ti.Matrix.identity(self.real, 3) + self._dt * C).transpose() @ gF_tmp

    @ti.func
    def _collide_vjp(self, s, c: ti.template(), xw, v, grad_m, g_out):
        """Adjoint of :meth:`_collide` for collider c at node xw: returns dL/dv for dL/d(out) = g_out.

        Adds the pose gradients (positions and quaternions at substeps s and s+1) into
        ``col_pos.grad`` / ``col_quat.grad``. Replays the forward with the same branches, so it is
        the exact derivative of the piecewise-smooth forward (what Taichi's autodiff gave).
        """
        kind = ti.static(self.colliders[c].kind)
        size = ti.static(self.colliders[c].size)
        mu = ti.static(self.colliders[c].friction)
        pos1 = self.col_pos[s + 1, c]
        q1 = self.col_quat[s + 1, c]
        near_r = ti.static(bounding_radius(kind, size) + self._contact_reach + 1e-6)
        phi = 1.0
        n_local = ti.Vector([0.0, 0.0, 1.0])
        H = ti.Matrix([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        rel = xw - pos1
        if rel.norm_sqr() < near_r * near_r:
            phi, n_local, H = sdf_normal_jac_static(kind, size, quat_rotate_inv(q1, rel))
        influence = ti.min(ti.exp(-phi * self._softness), 1.0)
        active = 0
        if phi <= 0:
            active = 1
        if ti.static(self._softness > 0):
            if influence > 0.1:
                active = 1
        g_v = g_out
        if active:
            pos0 = self.col_pos[s, c]
            q0 = self.col_quat[s, c]
            rel0 = xw - pos0
            local = quat_rotate_inv(q0, rel0)
            vc = (quat_rotate(q1, local) + pos1 - xw) / self._dt
            nrm = quat_rotate(q1, n_local)
            sf = 1.0
            if ti.static(kind == BOX):
                if nrm.dot(grad_m) < 0:
                    sf = -1.0
            nrm = sf * nrm
            vr = v - vc
            vn = vr.dot(nrm)
            vt0 = vr - ti.min(vn, 0.0) * nrm
            vt = vt0
            a = 1.0
            scale = 1.0
            if vn < 0:
                a = vt0.norm(1e-20)
                scale = ti.max(0.0, a + mu * vn) / a
                vt = vt0 * scale
            k_push = ti.static(self.physics.penetration_rate if kind == KNIFE else 0.0)
            depth = ti.max(-phi, 0.0)
            push = k_push * ti.min(depth, self._dx)
            # out = vc + (1 - influence) vr + influence vt + push nrm, backwards.
            g_vc = g_out
            g_vr = (1.0 - influence) * g_out
            g_vt = influence * g_out
            g_infl = g_out.dot(vt - vr)
            g_push = g_out.dot(nrm)
            g_nrm = push * g_out
            g_vn = 0.0
            g_vt0 = g_vt
            if vn < 0:
                g_vt0 = scale * g_vt
                if a + mu * vn > 0:
                    # scale = 1 + mu vn / |vt0|
                    g_scale = g_vt.dot(vt0)
                    g_vt0 += (-g_scale * mu * vn / (a * a * a)) * vt0
                    g_vn += g_scale * mu / a
                # vt0 = vr - vn nrm
                g_vn -= g_vt0.dot(nrm)
                g_nrm -= vn * g_vt0
            g_vr += g_vt0 + g_vn * nrm
            g_nrm += g_vn * vr
            g_v = g_vr
            g_vc -= g_vr
            g_phi = 0.0
            if ti.static(self._softness > 0):
                if phi > 0:  # influence = min(exp(-softness phi), 1)
                    g_phi -= g_infl * self._softness * influence
            if ti.static(k_push > 0):
                if depth > 0 and depth < self._dx:
                    g_phi -= g_push * k_push
            # nrm = sf R(q1) n_local; vc = (R(q1) R(q0)^T (xw - pos0) + pos1 - xw) / dt;
            # (phi, n_local) = sdf(R(q1)^T (xw - pos1)), with d phi / dp = n_local.
            gq1, g_nl = _rot_vjp(q1, n_local, sf * g_nrm)
            g_w1 = g_vc / self._dt
            gq1b, g_local = _rot_vjp(q1, local, g_w1)
            gq0, g_rel0 = _rot_inv_vjp(q0, rel0, g_local)
            gq1c, g_rel = _rot_inv_vjp(q1, rel, g_phi * n_local + H.transpose() @ g_nl)
            self.col_pos.grad[s, c] += -g_rel0
            self.col_pos.grad[s + 1, c] += g_w1 - g_rel
            self.col_quat.grad[s, c] += gq0
            self.col_quat.grad[s + 1, c] += gq1 + gq1b + gq1c
        return g_v

    @ti.func
    def _grid_op_grad_at(self, s, I):
        """Adjoint of :meth:`_grid_op_at`: grid_v.grad[s, I] -> grid_mm.grad, collider grads.

        Hand-written (it was Taichi autodiff): the autodiff kernel cost ~10x its forward and a
        large part of the backward compile. The contact normal's mass-gradient flip is a
        branch (no gradient), as in the forward.
        """
        mm = self.grid_mm[s, I]
        m = mm[3]
        g = self.grid_v.grad[s, I]
        if m > 1e-12 and g.norm_sqr() > 0:  # nothing flows back from a zero cotangent
            mv = _xyz(mm)
            v = mv / m + self._dt * ti.Vector(self._gravity)
            xw = ti.Vector(self._origin) + ti.cast(I, self.real) * self._dx
            grad_m = ti.Vector([self._mass_diff(s, I, 0), self._mass_diff(s, I, 1), self._mass_diff(s, I, 2)])
            # Forward replay, keeping each collider's input velocity (row c).
            vin = ti.Matrix.zero(self.real, max(1, self.K), 3)
            for c in ti.static(range(self.K)):
                for d in ti.static(range(3)):
                    vin[c, d] = v[d]
                v = self._collide(s, c, xw, v, grad_m)
            vf = v  # floor input
            floor_on = xw[1] < self._floor and v[1] < 0
            if floor_on:
                if ti.static(self._ground_mu >= 10.0):
                    v = ti.Vector([0.0, 0.0, 0.0])
                else:
                    vt = ti.Vector([v[0], 0.0, v[2]])
                    vt_norm = vt.norm(1e-20)
                    v = vt * (ti.max(0.0, vt_norm + self._ground_mu * v[1]) / vt_norm)
            # Walls zero a component (constant): no gradient through it.
            for d in ti.static((0, 2)):
                if xw[d] < self._origin[d] + self._margin and v[d] < 0:
                    v[d] = 0.0
                    g[d] = 0.0
                if xw[d] > self._hi[d] - self._margin and v[d] > 0:
                    v[d] = 0.0
                    g[d] = 0.0
            if xw[1] > self._hi[1] - self._margin and v[1] > 0:
                g[1] = 0.0
            if floor_on:
                if ti.static(self._ground_mu >= 10.0):
                    g = ti.Vector([0.0, 0.0, 0.0])
                else:
                    vt = ti.Vector([vf[0], 0.0, vf[2]])
                    a = vt.norm(1e-20)
                    if a + self._ground_mu * vf[1] > 0:
                        scale = (a + self._ground_mu * vf[1]) / a  # out = vt scale
                        g_scale = g.dot(vt)
                        g_vt = scale * g - (g_scale * self._ground_mu * vf[1] / (a * a * a)) * vt
                        g = ti.Vector([g_vt[0], g_scale * self._ground_mu / a, g_vt[2]])
                    else:
                        g = ti.Vector([0.0, 0.0, 0.0])
            for cc in ti.static(range(self.K)):
                c = ti.static(self.K - 1 - cc)
                g = self._collide_vjp(s, c, xw, ti.Vector([vin[c, 0], vin[c, 1], vin[c, 2]]), grad_m, g)
            # v = mv / m + dt gravity
            g_mv = g / m
            self.grid_mm.grad[s, I] += ti.Vector([g_mv[0], g_mv[1], g_mv[2], -g.dot(mv) / (m * m)])

    @ti.kernel
    def grid_grad(self, s: ti.i32):
        """Adjoint of :meth:`grid_op` over substep s's node box (hand-written, see _grid_op_grad_at)."""
        ti.loop_config(serialize=self._serial)
        for i in range(self.box[s, 0][0], self.box[s, 1][0]):
            for j in range(self.box[s, 0][1], self.box[s, 1][1]):
                for k in range(self.box[s, 0][2], self.box[s, 1][2]):
                    self._grid_op_grad_at(s, ti.Vector([i, j, k]))

    @ti.kernel
    def particle_grad(self, s: ti.i32, n: ti.i32):
        """Adjoints of p2g and of the pointwise phases of substep s (if s < S), then of g2p of s-1.

        Per particle these only touch that particle's grads (plus g2p's grid scatter), and frame
        s's x/v/C grads are complete once the first two have run, so one loop does all. s = S runs
        only g2p's adjoint of the last substep (one compiled copy of its unrolled stencil).
        """
        ti.loop_config(serialize=self._serial)
        for p in range(n):
            if s < self.S:
                self._p2g_grad_at(s, p)
                self._pointwise_grad_at(s, p)
            if s > 0:
                self._g2p_grad_at(s - 1, p)

    @ti.kernel
    def _zero_grads(self):
        # Only what the backward accumulates into: each substep's grid box and the collider
        # poses. Particle grads need no zeroing: each is first assigned, then accumulated (run_grad).
        ti.loop_config(serialize=self._serial)
        for s in range(self.S):
            lo = ti.max(self.box[s, 0] - 1, 0)
            hi = ti.min(self.box[s, 1] + 1, ti.Vector(self._shape, ti.i32))
            for i in range(lo[0], hi[0]):
                for j in range(lo[1], hi[1]):
                    for k in range(lo[2], hi[2]):
                        I = ti.Vector([i, j, k])
                        self.grid_mm.grad[s, I] = ti.Vector([0.0, 0.0, 0.0, 0.0])
                        self.grid_v.grad[s, I] = ti.Vector([0.0, 0.0, 0.0])
        ti.loop_config(serialize=self._serial)
        for f, c in ti.ndrange(self.S + 1, self.col_pos.shape[1]):
            self.col_pos.grad[f, c] = ti.Vector([0.0, 0.0, 0.0])
            self.col_quat.grad[f, c] = ti.Vector([0.0, 0.0, 0.0, 0.0])

    def zero_grads(self) -> None:
        """Zero the gradients the backward pass accumulates into (after the forward recompute)."""
        self._launch.zero_grads()

    def run_grad(self) -> None:
        """Backward of a whole action step: grads at frame S -> grads at frame 0 and collider poses.

        Two launches per substep: the grid update's adjoint, then all particle adjoints. Fewer
        launches compile slower: LLVM's cost grows faster than linearly with a kernel's size.
        Measured on LiftSpread (cpu profile, cold cache): these two kernels 25 + 72 s; both loops
        in one kernel per substep 180 s; the whole step in one kernel 238 s, to save ~0.5-0.9 ms
        of launches per step.

        Particle grads are written before they are accumulated into, so they need no zeroing:
        g2p's adjoint of substep s assigns x.grad[s] (in particle_grad(s + 1)); p2g's and the
        pointwise adjoints of s assign v/affine.grad[s] and C/F.grad[s], then add to x.grad[s];
        frame S's grads come from write_grad.
        """
        n, S, launch = self.n, self.S, self._launch
        particle_grad, grid_grad = launch.particle_grad, launch.grid_grad
        particle_grad(S, n)
        for s in reversed(range(S)):
            grid_grad(s)
            particle_grad(s, n)
