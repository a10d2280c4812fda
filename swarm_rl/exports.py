"""Lazy package exports: a package's public names imported on first access.

``swarm_rl`` and ``swarm_rl.envs`` export names whose modules load torch; importing the packages
(e.g. for the torch-free physics engine or configs) must not, so their ``__getattr__`` and
``__dir__`` come from :func:`lazy_exports`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping


def lazy_exports(namespace: dict, table: Mapping[str, str]) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for the package whose ``globals()`` is ``namespace``: a name in
    ``table`` (name -> module) is imported from its module on first access and cached in the
    namespace; any other missing name is an AttributeError."""
    package = namespace["__name__"]

    def __getattr__(name: str):
        if name in table:
            value = getattr(importlib.import_module(table[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(namespace.get("__all__", ())))

    return __getattr__, __dir__
