"""The simulator's Jacobi SVD (sim/svd3.py) against numpy and ti.svd, and the solver with each."""

import numpy as np
import pytest
import taichi as ti

from diffskill_ros.sim.backend import init_taichi, real_dtype
from diffskill_ros.sim.svd3 import svd3

init_taichi()
REAL = real_dtype()
NPDT = np.float64 if REAL == ti.f64 else np.float32
TOL = 1e-12 if REAL == ti.f64 else 2e-5


@ti.kernel
def _svd_batch(F: ti.types.ndarray(dtype=ti.math.mat3), V0: ti.types.ndarray(dtype=ti.math.mat3),
               U: ti.types.ndarray(dtype=ti.math.mat3), S: ti.types.ndarray(dtype=ti.math.vec3),
               V: ti.types.ndarray(dtype=ti.math.mat3), reference: ti.i32):
    for i in range(F.shape[0]):
        if reference:
            u, s, v = ti.svd(F[i], REAL)
            U[i], S[i], V[i] = u, ti.Vector([s[0, 0], s[1, 1], s[2, 2]]), v
        else:
            U[i], S[i], V[i] = svd3(F[i], V0[i], REAL)


def _svd(F, V0=None, reference=False):
    n = F.shape[0]
    V0 = np.broadcast_to(np.eye(3), F.shape) if V0 is None else V0
    U, S, V = np.zeros((n, 3, 3), NPDT), np.zeros((n, 3), NPDT), np.zeros((n, 3, 3), NPDT)
    _svd_batch(np.ascontiguousarray(F, NPDT), np.ascontiguousarray(V0, NPDT), U, S, V, int(reference))
    return U.astype(np.float64), S.astype(np.float64), V.astype(np.float64)


def _rotations(rng, n):
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).reshape(n, 3, 3)


def _cases(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    R1, R2 = _rotations(rng, n), _rotations(rng, n)
    stretch = lambda s: R1 @ (s[:, :, None] * R2)  # noqa: E731
    return {
        "gaussian": rng.normal(size=(n, 3, 3)),
        "dough": stretch(np.exp(rng.normal(scale=0.03, size=(n, 3)))),
        "inverted": stretch(np.exp(rng.normal(scale=0.3, size=(n, 3))) * np.array([1.0, 1.0, -1.0])),
        "rotation": R1,
        "identity": np.broadcast_to(np.eye(3), (n, 3, 3)),
        "two_equal": stretch(np.broadcast_to([1.2, 1.2, 0.7], (n, 3))),
        "three_nearly_equal": stretch(1.0 + 1e-7 * rng.normal(size=(n, 3))),
        "rank2": rng.normal(size=(n, 3, 2)) @ rng.normal(size=(n, 2, 3)),
        "rank1": rng.normal(size=(n, 3, 1)) @ rng.normal(size=(n, 1, 3)),
        "zero": np.zeros((n, 3, 3)),
    }


@pytest.mark.parametrize("warm", [False, True])
def test_jacobi_svd_is_a_signed_svd(warm):
    rng = np.random.default_rng(1)
    for name, F in _cases().items():
        V0 = _rotations(rng, F.shape[0]) if warm else None  # any rotation is a valid start
        U, S, V = _svd(F, V0)
        Fr = F.astype(NPDT).astype(np.float64)
        scale = max(np.abs(Fr).max(), 1e-30)
        rec = np.abs(U @ (S[:, :, None] * V.transpose(0, 2, 1)) - Fr).max() / scale
        # rank-deficient F: F^T F squares the conditioning, so its null space is less accurate.
        assert rec < (100 if name.startswith("rank") else 1) * TOL, (name, rec)
        for Q in (U, V):
            assert np.abs(Q.transpose(0, 2, 1) @ Q - np.eye(3)).max() < TOL, name
            assert np.all(np.linalg.det(Q) > 0), name
        ref = np.linalg.svd(Fr, compute_uv=False)
        assert np.abs(np.abs(S) - ref).max() / scale < TOL, name
        assert np.all(np.abs(S[:, :-1]) >= np.abs(S[:, 1:]) - TOL), name  # descending magnitude
        assert np.all(S[:, :2] >= 0), name
        if not name.startswith("rank") and name != "zero":
            assert np.array_equal(S[:, 2] < 0, np.linalg.det(Fr) < 0), name


def test_jacobi_svd_matches_ti_svd():
    for name, F in _cases().items():
        U, S, V = _svd(F)
        Ur, Sr, Vr = _svd(F, reference=True)
        # ti.svd's fixed iteration count leaves ~1e-10 of error in float64; its signed sigma is
        # the same (sorted, the sign on the last).
        tol = 1e-8 if REAL == ti.f64 else 2e-5
        assert np.abs(S - Sr).max() < tol * max(np.abs(Sr).max(), 1.0), name
        if name in ("dough", "rotation", "identity", "two_equal", "gaussian"):
            # The polar rotation U V^T is unique when F is invertible with det > 0 (the gaussian
            # case's rare near-ties of |sigma_1| and |sigma_2| with det < 0 excepted).
            dR = np.abs(U @ V.transpose(0, 2, 1) - Ur @ Vr.transpose(0, 2, 1)).max(axis=(1, 2))
            gap = np.abs(S[:, 1]) - np.abs(S[:, 2])
            ok = (np.linalg.det(F) > 0) | (gap > 1e-2)
            assert dR[ok].max() < 1e3 * tol, name


def test_solver_with_jacobi_svd_matches_ti_svd():
    from diffskill_ros.sim.env import DoughEnv
    from diffskill_ros.sim.mpm import MPMSolver
    from diffskill_ros.tasks import load_task

    task = load_task("LiftSpread")
    env = DoughEnv(task, "tiny")
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, size=(4000, 3))
    env.reset_particles(u[np.linalg.norm(u, axis=1) <= 1][:300] * 0.04 + np.array([0.65, 0.1, 0.5]))
    s = env.solver
    ref = MPMSolver(s.res, s.physics, s.colliders, s.capacity, svd="taichi")
    for a in rng.uniform(-0.5, 0.5, size=(5, env.action_dim)):
        state = s.read_frame(s.HOME)
        env.step(a)
        ref.load(*state, frame=0)
        ref.advance(s.col_pos.to_numpy()[:, : s.K], s.col_quat.to_numpy()[:, : s.K])
        # ti.svd's own float64 error (~1e-10, above) dominates the difference.
        for got, want in zip(s.read_frame(s.HOME), ref.read_frame(ref.S)):
            assert np.abs(got - want).max() < (1e-7 if REAL == ti.f64 else 1e-4) * max(1.0, np.abs(want).max())


@ti.kernel
def _svd_batch_f32(F: ti.types.ndarray(dtype=ti.types.matrix(3, 3, ti.f32)),
                   V0: ti.types.ndarray(dtype=ti.types.matrix(3, 3, ti.f32)),
                   U: ti.types.ndarray(dtype=ti.types.matrix(3, 3, ti.f32)),
                   S: ti.types.ndarray(dtype=ti.types.vector(3, ti.f32)),
                   V: ti.types.ndarray(dtype=ti.types.matrix(3, 3, ti.f32))):
    for i in range(F.shape[0]):
        U[i], S[i], V[i] = svd3(F[i], V0[i], ti.f32)


def test_float32_warm_start_small_angle_rotations():
    """The f32 path (the simulator's default) with small-angle Jacobi rotations: a warm start a
    little off the true V, as from the previous substep, still gives an SVD to f32 accuracy."""
    rng = np.random.default_rng(3)
    n = 2000
    F = _cases(n, seed=4)["dough"]
    _, _, Vt = np.linalg.svd(F)
    W = rng.normal(size=(n, 3, 3))
    V0 = np.linalg.qr(Vt.transpose(0, 2, 1) @ (np.eye(3) + 1e-3 * (W - W.transpose(0, 2, 1))))[0]
    V0[np.linalg.det(V0) < 0, :, 2] *= -1  # proper rotations
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    U, S, V = np.zeros((n, 3, 3), np.float32), np.zeros((n, 3), np.float32), np.zeros((n, 3, 3), np.float32)
    _svd_batch_f32(f32(F), f32(V0), U, S, V)
    U, S, V = (a.astype(np.float64) for a in (U, S, V))
    rec = np.abs(U @ (S[:, :, None] * V.transpose(0, 2, 1)) - F).max() / np.abs(F).max()
    assert rec < 2e-5, rec
    for Q in (U, V):
        assert np.abs(Q.transpose(0, 2, 1) @ Q - np.eye(3)).max() < 2e-5
    assert np.abs(S - np.linalg.svd(F, compute_uv=False)).max() < 2e-5
