"""Shared helpers of the CLI tools: a hidden probe node, graph waits, type import, YAML dump."""

from __future__ import annotations

import importlib
import math
import os
import time
from collections import OrderedDict
from typing import Any, Callable

import rclpy
from rclpy.node import Node


def start_probe(prefix: str = "_diffskill_cli") -> Node:
    """rclpy.init (with the project's env defaults) and a hidden node named ``<prefix>_<pid>``."""
    from ros_tools import default_ros_env

    for k, v in default_ros_env().items():  # only fills unset defaults into this process
        os.environ.setdefault(k, v)
    rclpy.init()
    return rclpy.create_node(f"{prefix}_{os.getpid()}", start_parameter_services=False,
                             enable_rosout=False)


def stop_probe(node: Node) -> None:
    """Destroy the probe node and shut rclpy down."""
    node.destroy_node()
    rclpy.try_shutdown()


def other_nodes(node: Node) -> list[str]:
    """Names of the nodes in the graph other than ``node`` itself."""
    me = node.get_name()
    return [n for n in node.get_node_names() if n != me]


def spin_until_stable(node: Node, query: Callable[[], Any], max_time: float, settle: float = 0.7) -> Any:
    """Spin ``node`` until ``query()`` is non-empty and unchanged for ``settle`` s, or ``max_time``.

    Discovery is asynchronous (there is no ros2 daemon), so graph answers need a short wait.
    Settling only starts once another node has been discovered (our own node's topics alone
    would otherwise look like a stable answer).
    """
    t0 = time.monotonic()
    last, since = query(), time.monotonic()
    while time.monotonic() - t0 < max_time:
        rclpy.spin_once(node, timeout_sec=0.05)
        cur = query()
        if cur != last or not other_nodes(node):
            last, since = cur, time.monotonic()
        elif cur and time.monotonic() - since >= settle:
            break
    return last


def topic_types(node: Node, name: str, timeout: float | None) -> list[str]:
    """Types of topic ``name`` once it appears in the graph ([] after ``timeout`` s; None = wait forever)."""
    t0 = time.monotonic()
    while True:
        types = dict(node.get_topic_names_and_types()).get(name, [])
        if types:
            return list(types)
        if timeout is not None and time.monotonic() - t0 > timeout:
            return []
        rclpy.spin_once(node, timeout_sec=0.05)


def import_type(type_name: str) -> Any:
    """Message class of 'pkg/msg/Name' (or 'pkg/Name')."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ValueError(f"bad message type {type_name!r}; expected pkg/msg/Name")
    return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])


def msg_to_plain(msg: Any, truncate: int | None = 128, no_arr: bool = False) -> Any:
    """Nested OrderedDict/list/scalars of a message, like rosidl_runtime_py.message_to_ordereddict."""
    if hasattr(msg, "get_fields_and_field_types"):
        out = OrderedDict()
        for field, ftype in msg.get_fields_and_field_types().items():
            value = getattr(msg, field)
            if no_arr and ("sequence" in ftype or "[" in ftype):
                out[field] = f"<sequence type: {ftype}, length: {len(value)}>"
            else:
                out[field] = msg_to_plain(value, truncate, no_arr)
        return out
    if isinstance(msg, (bytes, bytearray)) and len(msg) == 1:
        return msg[0]
    if isinstance(msg, (list, tuple, bytes, bytearray)) or hasattr(msg, "typecode") or hasattr(msg, "tolist"):
        seq = list(msg.tolist() if hasattr(msg, "tolist") and not hasattr(msg, "typecode") else msg)
        items = [msg_to_plain(v, truncate, no_arr) for v in (seq[:truncate] if truncate else seq)]
        if truncate and len(seq) > truncate:
            items.append("...")
        return items
    if isinstance(msg, float) and not math.isfinite(msg):
        return msg
    return msg


def to_yaml(plain: Any, indent: int = 0) -> str:
    """Block-style YAML of :func:`msg_to_plain` output, shaped like ``ros2 topic echo``."""
    pad = "  " * indent
    lines = []
    if isinstance(plain, dict):
        for k, v in plain.items():
            if isinstance(v, dict):
                lines.append(f"{pad}{k}:")
                lines.append(to_yaml(v, indent + 1))
            elif isinstance(v, list):
                lines.append(f"{pad}{k}:" + (" []" if not v else ""))
                for item in v:
                    if isinstance(item, dict):
                        body = to_yaml(item, indent + 1).lstrip()
                        lines.append(f"{pad}- {body}")
                    else:
                        lines.append(f"{pad}- {_scalar(item)}")
            else:
                lines.append(f"{pad}{k}: {_scalar(v)}")
    else:
        lines.append(pad + _scalar(plain))
    return "\n".join(line for line in lines if line)


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return ".nan" if math.isnan(v) else (".inf" if v > 0 else "-.inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        if v == "" or v == "..." or any(c in v for c in ":#{}[],&*!|>'\"%@`") or v.strip() != v:
            return "'" + v.replace("'", "''") + "'"
        return v
    return str(v)
