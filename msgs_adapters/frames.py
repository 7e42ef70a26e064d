"""Fixed rotation between the simulator frame (y up) and the ROS ``world`` frame (z up, REP 103).

``world = R_WS @ sim``: sim x -> world x, sim y (up) -> world z, sim z -> world -y. Both frames
share the origin (the table origin), so only a rotation is involved. Quaternions here are
(w, x, y, z), as in the core library; ROS messages use (x, y, z, w) and are handled in
:mod:`msgs_adapters.pose`.
"""

from __future__ import annotations

import math

import numpy as np

#: Rotation matrix world <- sim (a +90 degree rotation about x).
R_WS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: The same rotation as a unit quaternion (w, x, y, z).
Q_WS = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions (w, x, y, z); shape (4,)."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z); normalises ``q`` first."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a rotation quaternion: {q}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3) (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def sim_to_world_points(p: np.ndarray) -> np.ndarray:
    """Points or vectors (..., 3) from the simulator frame to ``world`` (dtype kept for floats)."""
    p = np.asarray(p)
    out = p @ R_WS.T
    return out.astype(p.dtype) if np.issubdtype(p.dtype, np.floating) else out


def world_to_sim_points(p: np.ndarray) -> np.ndarray:
    """Points or vectors (..., 3) from ``world`` to the simulator frame (dtype kept for floats)."""
    p = np.asarray(p)
    out = p @ R_WS
    return out.astype(p.dtype) if np.issubdtype(p.dtype, np.floating) else out


def sim_to_world_quat(q: np.ndarray) -> np.ndarray:
    """Orientation (w, x, y, z) of a body in the simulator frame -> in ``world``."""
    return quat_multiply(Q_WS, q)


def world_to_sim_quat(q: np.ndarray) -> np.ndarray:
    """Orientation (w, x, y, z) of a body in ``world`` -> in the simulator frame."""
    conj = Q_WS * np.array([1.0, -1.0, -1.0, -1.0])
    return quat_multiply(conj, q)


def sim_to_world_pose(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose (position (3,) metres, quaternion (w, x, y, z)) from sim to ``world``."""
    return sim_to_world_points(np.asarray(pos, dtype=np.float64)), sim_to_world_quat(quat)


def world_to_sim_pose(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose (position (3,) metres, quaternion (w, x, y, z)) from ``world`` to sim."""
    return world_to_sim_points(np.asarray(pos, dtype=np.float64)), world_to_sim_quat(quat)
