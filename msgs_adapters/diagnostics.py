"""Building ``diagnostic_msgs/DiagnosticStatus`` and ``DiagnosticArray`` from plain values."""

from __future__ import annotations

from typing import Any, Mapping

from msgs_adapters.errors import AdapterError, msg_class

#: DiagnosticStatus levels by name.
LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}


def diagnostic_status(name: str, level: str, message: str, values: Mapping[str, Any] | None = None,
                      hardware_id: str = "", *, msg_cls: Any = None, kv_cls: Any = None) -> Any:
    """One DiagnosticStatus; ``values`` become KeyValue pairs (``str`` of each value, floats %.6g).

    Raises:
        AdapterError: unknown level.
    """
    if level not in LEVELS:
        raise AdapterError(f"unknown diagnostic level {level!r}; one of {list(LEVELS)}")
    kv = msg_class(kv_cls, "diagnostic_msgs.msg", "KeyValue")
    st = msg_class(msg_cls, "diagnostic_msgs.msg", "DiagnosticStatus")()
    st.level = bytes([LEVELS[level]])
    st.name, st.message, st.hardware_id = str(name), str(message), str(hardware_id)
    st.values = [kv(key=str(k), value=f"{v:.6g}" if isinstance(v, float) else str(v))
                 for k, v in (values or {}).items()]
    return st


def diagnostic_array(statuses: list[Any], header: Any = None, *, msg_cls: Any = None) -> Any:
    """A DiagnosticArray holding ``statuses``."""
    arr = msg_class(msg_cls, "diagnostic_msgs.msg", "DiagnosticArray")()
    if header is not None:
        arr.header = header
    arr.status = list(statuses)
    return arr
