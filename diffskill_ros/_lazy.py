"""Package attributes that import their submodule on first use (PEP 562)."""

from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_attributes(package: str, where: dict[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` resolving ``name`` from ``package.<where[name]>`` when first asked.

    A package's ``__init__`` then stays light: importing one small submodule (a config, for a
    CLI's ``--help``) does not load torch and Taichi through the package's other exports.
    """

    def __getattr__(name: str) -> Any:
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{where[name]}"), name)

    return __getattr__
