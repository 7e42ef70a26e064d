"""Config dataclasses <-> flat ROS parameter names and values (no rclpy needed).

Nested dataclass fields flatten to dotted names (``planner.n_seeds``), which a params YAML can
write nested. Tuples become lists. Nodes declare one parameter per flattened field with
:func:`dataclass_to_parameters` and rebuild the frozen config with :func:`parameters_to_dataclass`,
so the dataclass stays the one source of defaults and checks.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Mapping

from msgs_adapters.errors import AdapterError


def _fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls)]


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    raise AdapterError(f"field {f.name} has no default; every node parameter needs one")


def dataclass_to_parameters(obj: Any, prefix: str = "") -> dict[str, Any]:
    """{dotted name: value} of a dataclass instance or class (its defaults); tuples -> lists.

    Optional fields whose value is None are skipped (ROS parameters need a type).
    """
    out: dict[str, Any] = {}
    for f, hint in _fields(obj if isinstance(obj, type) else type(obj)):
        v = _default(f) if isinstance(obj, type) else getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            out.update(dataclass_to_parameters(v, name + "."))
        elif v is not None:
            out[name] = list(v) if isinstance(v, tuple) else v
    return out


def _coerce(name: str, value: Any, default: Any) -> Any:
    want = type(default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if want is tuple:
        return tuple(value)
    if default is not None and type(value) is not want:
        raise AdapterError(f"parameter {name} must be {want.__name__}, got {value!r}")
    return value


def parameters_to_dataclass(cls: type, values: Mapping[str, Any], prefix: str = "", _base: Any = None) -> Any:
    """Build ``cls`` from {dotted name: value} (missing names keep their defaults, including a
    nested field's own default instance, e.g. ``PlannerConfig(objective="auto")``).

    Raises:
        AdapterError: a value of the wrong type.
        ValueError: the dataclass's own checks reject the values.
    """
    kw: dict[str, Any] = {}
    for f, _hint in _fields(cls):
        name = f"{prefix}{f.name}"
        default = getattr(_base, f.name) if _base is not None else _default(f)
        if dataclasses.is_dataclass(default):
            kw[f.name] = parameters_to_dataclass(type(default), values, name + ".", default)
        elif name in values:
            kw[f.name] = _coerce(name, values[name], default)
        elif _base is not None:
            kw[f.name] = default
    return cls(**kw)


def declare_dataclass(node: Any, cls: type, prefix: str = "") -> Any:
    """Declare every field of ``cls`` as a parameter on ``node`` and return the built config.

    Args:
        node: an rclpy Node (duck-typed: ``declare_parameter`` and ``get_parameter``).
        cls: the config dataclass (defaults = parameter defaults).
        prefix: name prefix.

    Raises:
        AdapterError, ValueError: as :func:`parameters_to_dataclass`.
    """
    from rcl_interfaces.msg import ParameterDescriptor

    names = dataclass_to_parameters(cls, prefix)
    docs = field_docs(cls, prefix)
    for name, default in names.items():
        node.declare_parameter(name, default, ParameterDescriptor(
            description=docs.get(name, ""), dynamic_typing=isinstance(default, float)))
    return parameters_to_dataclass(cls, {n: node.get_parameter(n).value for n in names}, prefix)


def field_docs(cls: type, prefix: str = "") -> dict[str, str]:
    """{dotted parameter name: description} from the ``Args:`` sections of ``cls``'s docstrings.

    Nested dataclass fields are described from their own class's docstring (``planner.lr``).
    A field without an ``Args:`` entry gets ''.
    """
    own: dict[str, str] = {}
    key = None
    doc = cls.__doc__ or ""
    for line in (doc.split("Args:", 1)[1] if "Args:" in doc else "").splitlines():
        s = line.strip()
        head = s.split(":", 1)
        if len(head) == 2 and head[0].isidentifier() and line.startswith(" " * 8) and not line.startswith(" " * 12):
            key = head[0]
            own[key] = head[1].strip()
        elif key and s:
            own[key] += " " + s
        elif not s:
            key = None
    out: dict[str, str] = {}
    for f, _hint in _fields(cls):
        default = _default(f)
        if dataclasses.is_dataclass(default):
            out.update(field_docs(type(default), f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = own.get(f.name, "")
    return out


def parameters_help(cls: type, width: int = 100) -> str:
    """Text listing every parameter of ``cls`` with its default and description (a ``--help``)."""
    import textwrap

    docs = field_docs(cls)
    lines = []
    for name, value in dataclass_to_parameters(cls).items():
        lines.append(f"  {name} (default {value!r})")
        if docs.get(name):
            lines += textwrap.wrap(docs[name], width, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)
