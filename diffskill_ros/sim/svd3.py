"""3x3 SVD by cyclic Jacobi on F^T F, optionally warm-started from a previous V.

``ti.svd`` (Sifakis: a fixed 5 (f32) / 8 (f64) sweeps of approximate Givens rotations plus a
Givens QR) cost ~500 ns per particle here, about 60% of the MPM forward. The dough's F changes
little per substep, so Jacobi on V0^T F^T F V0 with V0 the previous substep's V starts nearly
diagonal; threshold Jacobi (skip a rotation whose off-diagonal entry is already negligible) then
does one or two cheap sweeps. From V0 = I (a cold start) it converges too, in a few more sweeps.

Convention (the same as ``ti.svd``): F = U diag(sig) V^T with U, V proper rotations
(det +1), |sig_0| >= |sig_1| >= |sig_2|, sig_0, sig_1 >= 0, and sig_2 < 0 iff det F < 0.
U comes from a Gram-Schmidt QR of B = F V (so it is orthonormal to rounding even for
degenerate F) and sig from B's columns, not from eigenvalues of F^T F (no squared conditioning).
"""

import taichi as ti

#: Sweep cap. Threshold Jacobi converges quadratically; from a cold start on random matrices f64
#: needs up to ~6 sweeps, a warm start in the simulator usually 1.
MAX_SWEEPS = 10

#: f32 only: a rotation with d^2 > SMALL_ANGLE apq^2 (|tan theta| < ~0.016) takes the small-angle
#: formulas of :func:`_rotate` (2/3 of the rotations in LiftSpread and GatherTransport steps).
SMALL_ANGLE = 4000.0


@ti.func
def _rotate(A, V, p: ti.template(), q: ti.template(), r: ti.template(), tol2, tiny, dt: ti.template()):
    """One Jacobi rotation zeroing A[p, q] of the symmetric A; V accumulates it (V <- V J)."""
    apq = A[p, q]
    done = 1
    if apq * apq > tol2 * ti.abs(A[p, p] * A[q, q]) + tiny:
        done = 0
        d = A[q, q] - A[p, p]
        t = 0.0
        c = 1.0
        small = 0
        if ti.static(dt == ti.f32):
            small = SMALL_ANGLE * apq * apq < d * d
        if small:
            # Small angle (most rotations of a warm start, F changes little per substep): with
            # r = 4 apq^2 / d^2 < 4 / SMALL_ANGLE, t = (apq / d)(1 - r / 4) and c = 1 - t^2 / 2 are
            # within r^2 / 16 and 3 t^4 / 8 of the exact values: below f32 rounding, without the
            # two square roots and a division.
            t = apq / d
            t *= 1.0 - t * t
            c = 1.0 - 0.5 * t * t
        else:
            sgn = 1.0 if d >= 0 else -1.0
            # t = tan(theta) of the rotation that zeroes A[p, q], the smaller of the two roots.
            t = 2.0 * apq * sgn / (ti.abs(d) + ti.sqrt(d * d + 4.0 * apq * apq))
            c = 1.0 / ti.sqrt(1.0 + t * t)
        sn = t * c
        arp, arq = A[r, p], A[r, q]
        A[p, p] -= t * apq
        A[q, q] += t * apq
        A[p, q] = 0.0
        A[q, p] = 0.0
        A[r, p] = c * arp - sn * arq
        A[p, r] = A[r, p]
        A[r, q] = sn * arp + c * arq
        A[q, r] = A[r, q]
        for i in ti.static(range(3)):
            vp, vq = V[i, p], V[i, q]
            V[i, p] = c * vp - sn * vq
            V[i, q] = sn * vp + c * vq
    return A, V, done


@ti.func
def _sort_pair(A, V, i: ti.template(), j: ti.template()):
    """Order eigenpairs i < j by descending eigenvalue; swapping negates one column (det V stays +1)."""
    if A[i, i] < A[j, j]:
        a = A[i, i]
        A[i, i] = A[j, j]
        A[j, j] = a
        for k in ti.static(range(3)):
            v = V[k, i]
            V[k, i] = V[k, j]
            V[k, j] = -v
    return A, V


@ti.func
def _unit_orthogonal(u):
    """A unit vector orthogonal to the unit vector u (degenerate-F fallback)."""
    e = ti.Vector([1.0, 0.0, 0.0])
    if ti.abs(u[1]) < ti.abs(u[0]) and ti.abs(u[1]) <= ti.abs(u[2]):
        e = ti.Vector([0.0, 1.0, 0.0])
    elif ti.abs(u[2]) < ti.abs(u[0]):
        e = ti.Vector([0.0, 0.0, 1.0])
    w = u.cross(e)
    return w / w.norm()


@ti.func
def svd3(F, V0, dt: ti.template()):
    """SVD of a 3x3 matrix F starting the Jacobi iteration from the rotation V0.

    Args:
        F: 3x3 matrix.
        V0: a proper rotation close to F's V (the previous substep's), or the identity.
        dt: ti.f32 or ti.f64; sets the convergence tolerance.

    Returns:
        (U, sig, V): rotations U, V and the 3-vector sig with F = U diag(sig) V^T (see the module
        docstring for the ordering and sign convention).
    """
    # Squared relative off-diagonal tolerance. f32: 1e-6 relative, about f32's rounding
    # accumulated over a sweep (at 1e-7 the sweeps went on rotating rounding noise: the whole
    # forward ran 4% slower; the decomposition tests pass at the same 2e-5); f64: 3e-16.
    tol2 = ti.static(1e-12 if dt == ti.f32 else 1e-31)
    tiny = ti.static(1e-36 if dt == ti.f32 else 1e-100)  # ignore absolutely negligible entries
    B0 = F @ V0
    A = B0.transpose() @ B0
    V = V0
    for _ in range(MAX_SWEEPS):
        A, V, d0 = _rotate(A, V, 0, 1, 2, tol2, tiny, dt)
        A, V, d1 = _rotate(A, V, 0, 2, 1, tol2, tiny, dt)
        A, V, d2 = _rotate(A, V, 1, 2, 0, tol2, tiny, dt)
        if d0 + d1 + d2 == 3:
            break
    A, V = _sort_pair(A, V, 0, 1)
    A, V = _sort_pair(A, V, 0, 2)
    A, V = _sort_pair(A, V, 1, 2)
    B = F @ V
    b0 = ti.Vector([B[0, 0], B[1, 0], B[2, 0]])
    b1 = ti.Vector([B[0, 1], B[1, 1], B[2, 1]])
    b2 = ti.Vector([B[0, 2], B[1, 2], B[2, 2]])
    s0 = b0.norm()
    u0 = ti.Vector([1.0, 0.0, 0.0])
    if s0 > tiny:
        u0 = b0 / s0
    w1 = b1 - u0.dot(b1) * u0
    s1 = w1.norm()
    if s1 < 1e-3 * s0:  # nearly rank 1: w1 is mostly rounding, orthogonalize once more
        w1 -= u0.dot(w1) * u0
        s1 = w1.norm()
    u1 = ti.Vector([0.0, 0.0, 0.0])
    if s1 > tiny:
        u1 = w1 / s1
    else:
        u1 = _unit_orthogonal(u0)
    u2 = u0.cross(u1)
    s2 = u2.dot(b2)
    U = ti.Matrix.cols([u0, u1, u2])
    return U, ti.Vector([s0, s1, s2]), V
