"""Seconds / nanoseconds <-> ``builtin_interfaces/Time``."""

from __future__ import annotations

from typing import Any

from msgs_adapters.errors import AdapterError, msg_class


def nanoseconds_to_time(ns: int, *, msg_cls: Any = None) -> Any:
    """Time message from integer nanoseconds (>= 0).

    Raises:
        AdapterError: negative time.
    """
    ns = int(ns)
    if ns < 0:
        raise AdapterError(f"negative time {ns} ns")
    t = msg_class(msg_cls, "builtin_interfaces.msg", "Time")()
    t.sec, t.nanosec = divmod(ns, 1_000_000_000)
    return t


def time_to_nanoseconds(t: Any) -> int:
    """Integer nanoseconds of a Time message."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def seconds_to_time(s: float, *, msg_cls: Any = None) -> Any:
    """Time message from float seconds (rounded to the nanosecond)."""
    return nanoseconds_to_time(round(float(s) * 1e9), msg_cls=msg_cls)


def time_to_seconds(t: Any) -> float:
    """Float seconds of a Time message."""
    return time_to_nanoseconds(t) * 1e-9
