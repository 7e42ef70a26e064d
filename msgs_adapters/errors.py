"""The one error type of msgs_adapters, and the lazy message-class loader."""

from __future__ import annotations

import importlib
from typing import Any


class AdapterError(TypeError):
    """A message or array does not fit the requested conversion (like ``CvBridgeError``)."""


def msg_class(cls: Any, module: str, name: str) -> Any:
    """Return ``cls`` if given, else import ``module.name`` (e.g. 'sensor_msgs.msg', 'Image').

    Args:
        cls: an explicit message class, or None.
        module: Python module of the ROS interface package, e.g. ``'sensor_msgs.msg'``.
        name: class name in that module.

    Returns:
        The message class.

    Raises:
        AdapterError: the package is not installed.
    """
    if cls is not None:
        return cls
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:  # pragma: no cover - depends on the install
        raise AdapterError(f"cannot import {module}.{name} (install the 'ros' extra): {exc}") from exc


def byte_view(data: Any) -> Any:
    """A uint8 numpy view of a message's byte field (array.array, bytes, or a list of ints)."""
    import numpy as np

    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8)
