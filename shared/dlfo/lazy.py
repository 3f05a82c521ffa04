"""Packages whose names load on first use (PEP 562).

A package that re-exports heavy submodules (torch, MuJoCo, SciPy) gives its names through
:func:`lazy_getattr`, so that importing one light module of the package (a parameter
model, a data container) loads none of the heavy ones::

    __getattr__ = lazy_getattr(__name__, {"SimRobot": "dlfo.sim.robot", ...})
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any


def lazy_getattr(package: str, table: dict[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: ``table`` maps each public name to the
    module that defines it; the first access imports that module and caches the value in
    the package's namespace. Other names raise :class:`AttributeError`."""

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    return __getattr__
