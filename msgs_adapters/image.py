"""numpy <-> ``sensor_msgs/Image`` for rgb8, bgr8, mono8, 32FC1 and 16UC1 (cv_bridge style).

Decoding honours ``step`` (row padding) and ``is_bigendian``; encoding writes packed rows in the
machine's byte order. Depth helpers convert between the two depth encodings of the contract:
``32FC1`` metres with NaN = no return (REP 118) and ``16UC1`` millimetres with 0 = no return
(RealSense).

>>> from sensor_msgs.msg import Image  # doctest: +SKIP
>>> msg = numpy_to_image(np.zeros((2, 3, 3), np.uint8), "rgb8", msg_cls=Image)  # doctest: +SKIP
>>> image_to_numpy(msg).shape  # doctest: +SKIP
(2, 3, 3)
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from msgs_adapters.errors import AdapterError, byte_view, msg_class

#: encoding -> (numpy dtype, channels).
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "mono8": (np.dtype(np.uint8), 1),
    "32FC1": (np.dtype(np.float32), 1),
    "16UC1": (np.dtype(np.uint16), 1),
}

_BIG = sys.byteorder == "big"


def _layout(encoding: str) -> tuple[np.dtype, int]:
    if encoding not in ENCODINGS:
        raise AdapterError(f"unsupported encoding {encoding!r}; supported: {sorted(ENCODINGS)}")
    return ENCODINGS[encoding]


def numpy_to_image(arr: np.ndarray, encoding: str, header: Any = None, *, msg_cls: Any = None) -> Any:
    """Build an Image message from an array.

    Args:
        arr: (H, W, 3) uint8 for rgb8/bgr8 (already in that channel order), (H, W) or (H, W, 1)
            uint8 for mono8, float32 for 32FC1, uint16 for 16UC1.
        encoding: one of :data:`ENCODINGS`.
        header: a ``std_msgs/Header`` to copy in (the caller owns stamp and frame id), or None.
        msg_cls: the Image class (default: ``sensor_msgs.msg.Image``).

    Returns:
        A ``sensor_msgs/Image`` with packed rows (``step = width * channels * itemsize``).

    Raises:
        AdapterError: unknown encoding, or dtype / shape not matching the encoding.
    """
    dtype, channels = _layout(encoding)
    if not isinstance(arr, np.ndarray):
        raise AdapterError(f"expected a numpy array, got {type(arr).__name__}")
    if arr.dtype.newbyteorder("=") != dtype.newbyteorder("=") and arr.dtype != dtype:
        raise AdapterError(f"encoding {encoding} needs dtype {dtype}, got {arr.dtype}")
    if channels == 1 and arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    want = 2 if channels == 1 else 3
    if arr.ndim != want or (channels > 1 and arr.shape[2] != channels):
        raise AdapterError(f"encoding {encoding} needs shape (H, W{'' if channels == 1 else ', 3'}), "
                           f"got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=dtype)  # native byte order, packed
    msg = msg_class(msg_cls, "sensor_msgs.msg", "Image")()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 1 if _BIG else 0
    msg.step = int(arr.shape[1] * channels * dtype.itemsize)
    msg.data = arr.tobytes()
    return msg


def image_to_numpy(msg: Any, desired_encoding: str = "passthrough") -> np.ndarray:
    """Decode an Image message into a new native-endian array.

    Args:
        msg: a ``sensor_msgs/Image``.
        desired_encoding: 'passthrough' (the message's own encoding), or a conversion target:
            rgb8 <-> bgr8 (channel swap), 16UC1 <-> 32FC1 (see :func:`depth_image_to_metres`).

    Returns:
        (H, W, 3) for colour encodings, (H, W) otherwise; a writable copy.

    Raises:
        AdapterError: unknown encoding, inconsistent ``step``/``width``/``height``/data length,
            or an unsupported conversion.
    """
    encoding = str(msg.encoding)
    dtype, channels = _layout(encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    if step < row:
        raise AdapterError(f"{encoding} image {w}x{h}: step {step} < width*channels*itemsize = {row}")
    buf = byte_view(msg.data)
    if buf.size < step * h:
        raise AdapterError(f"{encoding} image {w}x{h}, step {step}: data has {buf.size} bytes, "
                           f"needs {step * h}")
    if h == 0 or w == 0:
        out = np.zeros((h, w, channels) if channels > 1 else (h, w), dtype)
    else:
        rows = buf[: step * h].reshape(h, step)[:, :row]
        order = ">" if msg.is_bigendian else "<"
        src = np.ascontiguousarray(rows).view(dtype.newbyteorder(order) if dtype.itemsize > 1 else dtype)
        out = src.astype(dtype).reshape((h, w, channels) if channels > 1 else (h, w))
    if desired_encoding in ("passthrough", encoding):
        return out
    return _convert(out, encoding, desired_encoding)


def _convert(arr: np.ndarray, src: str, dst: str) -> np.ndarray:
    if {src, dst} == {"rgb8", "bgr8"}:
        return np.ascontiguousarray(arr[:, :, ::-1])
    if src == "16UC1" and dst == "32FC1":
        return _mm_to_m(arr)
    if src == "32FC1" and dst == "16UC1":
        return metres_to_depth_image(arr)
    if src in ("rgb8", "bgr8") and dst == "mono8":
        rgb = arr if src == "rgb8" else arr[:, :, ::-1]
        grey = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        return np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    raise AdapterError(f"cannot convert {src} to {dst}")


def _mm_to_m(mm: np.ndarray) -> np.ndarray:
    out = mm.astype(np.float32) * np.float32(0.001)
    out[mm == 0] = np.nan
    return out


def depth_image_to_metres(msg: Any) -> np.ndarray:
    """Depth in metres (H, W) float32 with NaN = no return, from a 32FC1 or 16UC1 Image.

    Raises:
        AdapterError: the message is not a depth encoding, or its layout is inconsistent.
    """
    if msg.encoding not in ("32FC1", "16UC1"):
        raise AdapterError(f"depth image must be 32FC1 or 16UC1, got {msg.encoding!r}")
    return image_to_numpy(msg, "32FC1")


def metres_to_depth_image(depth: np.ndarray) -> np.ndarray:
    """16UC1 millimetres from metres: rounded, NaN/inf/<= 0 -> 0 (no return), clipped to 65535.

    Args:
        depth: (H, W) float depth in metres.

    Returns:
        (H, W) uint16 millimetres.
    """
    d = np.asarray(depth, dtype=np.float64) * 1000.0
    ok = np.isfinite(d) & (d > 0)
    out = np.zeros(d.shape, np.uint16)
    out[ok] = np.clip(np.rint(d[ok]), 1, 65535).astype(np.uint16)
    return out
