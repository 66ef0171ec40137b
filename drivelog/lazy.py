"""Lazy public names for drivelog's packages (PEP 562).

A package's ``__init__.py`` maps each public name to the module that defines it and hands the map to
:func:`exports`; the module is imported the first time the name is read, so ``import drivelog.train`` (what
``drivelog --help`` pulls in) does not load torch, libsumo or DuckDB::

    _EXPORTS = {"Recorder": "recorder", "Home": "drivelog.store.home"}
    __getattr__, __all__ = exports(__name__, _EXPORTS)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def exports(package: str, names: Mapping[str, str]) -> tuple[Callable[[str], Any], list[str]]:
    """The module ``__getattr__`` and ``__all__`` of ``package`` for ``names`` (public name -> module: a name
    relative to the package, or an absolute ``drivelog.`` one). An unknown name raises AttributeError as a
    plain module would."""
    table = dict(names)

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        target = module if module.startswith("drivelog.") else f"{package}.{module}"
        return getattr(importlib.import_module(target), name)

    return __getattr__, sorted(table)
