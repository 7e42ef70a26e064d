"""Pose (position, quaternion w-x-y-z) <-> ``geometry_msgs/PoseStamped`` (quaternion x-y-z-w)."""

from __future__ import annotations

from typing import Any

import numpy as np

from msgs_adapters.errors import AdapterError, msg_class


def pose_to_pose_stamped(pos: np.ndarray, quat: np.ndarray, header: Any = None, *,
                         msg_cls: Any = None) -> Any:
    """PoseStamped from a position (3,) in metres and a unit quaternion (w, x, y, z).

    Raises:
        AdapterError: wrong sizes, non-finite values or a zero quaternion.
    """
    p = np.asarray(pos, dtype=np.float64).reshape(-1)
    q = np.asarray(quat, dtype=np.float64).reshape(-1)
    if p.size != 3 or q.size != 4 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise AdapterError(f"pose needs finite pos (3,) and quat (4,), got {p} {q}")
    n = np.linalg.norm(q)
    if n < 1e-9:
        raise AdapterError("zero quaternion")
    q = q / n
    msg = msg_class(msg_cls, "geometry_msgs.msg", "PoseStamped")()
    if header is not None:
        msg.header = header
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
    o = msg.pose.orientation
    o.w, o.x, o.y, o.z = (float(v) for v in q)
    return msg


def pose_stamped_to_pose(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion (w, x, y, z) normalised) from a PoseStamped or Pose.

    Raises:
        AdapterError: non-finite values or a zero quaternion.
    """
    pose = getattr(msg, "pose", msg)
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    o = pose.orientation
    q = np.array([o.w, o.x, o.y, o.z], dtype=np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or np.linalg.norm(q) < 1e-9:
        raise AdapterError(f"invalid pose {p} {q}")
    return p, q / np.linalg.norm(q)
