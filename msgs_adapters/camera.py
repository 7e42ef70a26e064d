"""Pinhole intrinsics <-> ``sensor_msgs/CameraInfo`` (no distortion, ``plumb_bob``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from msgs_adapters.errors import AdapterError, msg_class


def intrinsics_to_camera_info(K: np.ndarray, width: int, height: int, header: Any = None, *,
                              msg_cls: Any = None) -> Any:
    """CameraInfo of an ideal pinhole camera.

    Args:
        K: (3, 3) intrinsic matrix in pixels (fx, fy, cx, cy).
        width, height: image size in pixels.
        header: ``std_msgs/Header`` to copy in (same stamp and frame as the images), or None.
        msg_cls: the CameraInfo class (default ``sensor_msgs.msg.CameraInfo``).

    Returns:
        A CameraInfo with D = zeros(5), R = identity, P = [K | 0].

    Raises:
        AdapterError: K is not a finite (3, 3) matrix or the size is not positive.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise AdapterError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    if int(width) <= 0 or int(height) <= 0:
        raise AdapterError(f"image size must be positive, got {width}x{height}")
    msg = msg_class(msg_cls, "sensor_msgs.msg", "CameraInfo")()
    if header is not None:
        msg.header = header
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = K.reshape(-1).tolist()
    msg.r = np.eye(3).reshape(-1).tolist()
    msg.p = np.hstack([K, np.zeros((3, 1))]).reshape(-1).tolist()
    return msg


def camera_info_to_intrinsics(msg: Any) -> tuple[np.ndarray, int, int]:
    """(K (3, 3), width, height) from a CameraInfo.

    Raises:
        AdapterError: K is all zeros (uncalibrated) or not finite.
    """
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[2, 2] == 0.0:
        raise AdapterError("CameraInfo has no valid K (uncalibrated camera?)")
    return K, int(msg.width), int(msg.height)
