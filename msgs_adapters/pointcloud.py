"""numpy (N, 3) points <-> ``sensor_msgs/PointCloud2`` (xyz float32, unorganised)."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from msgs_adapters.errors import AdapterError, byte_view, msg_class

#: PointField datatype constants (sensor_msgs/PointField) -> numpy dtype.
POINTFIELD_DTYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32,
                     7: np.float32, 8: np.float64}
_FLOAT32 = 7


def points_to_pointcloud2(points: np.ndarray, header: Any = None, *, msg_cls: Any = None,
                          field_cls: Any = None) -> Any:
    """PointCloud2 with fields x, y, z (float32, offsets 0/4/8, point_step 12), height 1.

    Args:
        points: (N, 3) positions in metres (any float dtype; stored as float32).
        header: ``std_msgs/Header`` (frame of the points), or None.
        msg_cls, field_cls: PointCloud2 / PointField classes (default from sensor_msgs.msg).

    Returns:
        The message; ``is_dense`` is True iff every coordinate is finite.

    Raises:
        AdapterError: ``points`` is not (N, 3) numeric.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise AdapterError(f"points must be a numeric (N, 3) array, got {pts.dtype} {pts.shape}")
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    field = msg_class(field_cls, "sensor_msgs.msg", "PointField")
    msg = msg_class(msg_cls, "sensor_msgs.msg", "PointCloud2")()
    if header is not None:
        msg.header = header
    msg.height, msg.width = 1, int(pts.shape[0])
    msg.fields = [field(name=n, offset=4 * i, datatype=_FLOAT32, count=1) for i, n in enumerate("xyz")]
    msg.is_bigendian = sys.byteorder == "big"
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    msg.is_dense = bool(np.all(np.isfinite(pts)))
    msg.data = pts.tobytes()
    return msg


def pointcloud2_to_points(msg: Any, fields: tuple[str, ...] = ("x", "y", "z")) -> np.ndarray:
    """(height * width, len(fields)) float32 array of the named fields of a PointCloud2.

    Honours each field's offset and datatype, ``point_step``, ``row_step`` and ``is_bigendian``.

    Raises:
        AdapterError: a field is missing or has count != 1, or the layout is inconsistent.
    """
    by_name = {f.name: f for f in msg.fields}
    h, w, ps, rs = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if ps * w > rs and h > 0:
        raise AdapterError(f"row_step {rs} < point_step {ps} * width {w}")
    buf = byte_view(msg.data)
    if buf.size < rs * h:
        raise AdapterError(f"PointCloud2 data has {buf.size} bytes, needs row_step*height = {rs * h}")
    order = ">" if msg.is_bigendian else "<"
    out = np.empty((h * w, len(fields)), np.float32)
    rows = buf[: rs * h].reshape(h, rs)[:, : ps * w].reshape(h * w, ps) if h * w else np.zeros((0, ps), np.uint8)
    for j, name in enumerate(fields):
        if name not in by_name:
            raise AdapterError(f"PointCloud2 has no field {name!r}; fields: {sorted(by_name)}")
        f = by_name[name]
        if f.datatype not in POINTFIELD_DTYPES or f.count != 1:
            raise AdapterError(f"field {name}: unsupported datatype {f.datatype} / count {f.count}")
        dt = np.dtype(POINTFIELD_DTYPES[f.datatype]).newbyteorder(order)
        if f.offset + dt.itemsize > ps:
            raise AdapterError(f"field {name} (offset {f.offset}) does not fit point_step {ps}")
        col = np.ascontiguousarray(rows[:, f.offset: f.offset + dt.itemsize])
        out[:, j] = col.view(dt).reshape(-1).astype(np.float32)
    return out
