"""Every package's public names (``__all__``, served lazily by ``drivelog.lazy.exports``) resolve to the
object their module defines; an unknown name is an AttributeError; the names cost nothing until read."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

PACKAGES = ("drivelog.store", "drivelog.ingest", "drivelog.ingest.sim", "drivelog.ingest.kafka", "drivelog.train",
            "drivelog.train.core", "drivelog.train.sources", "drivelog.train.evaluation", "drivelog.train.offline",
            "drivelog.train.research")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_resolves(package: str) -> None:
    mod = importlib.import_module(package)
    assert mod.__all__, package
    assert mod.__all__ == sorted(set(mod.__all__))
    for name in mod.__all__:
        value = getattr(mod, name)
        assert value is not None
        home = getattr(value, "__module__", None)
        if home is not None and isinstance(value, type):  # a class: defined in the package it is exported by
            assert home.startswith(package), (package, name, home)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        _ = mod.no_such_name


def test_reading_the_package_loads_nothing_heavy() -> None:
    code = ("import sys, drivelog.train, drivelog.store, drivelog.ingest; "
            "print(sorted(m for m in ('torch', 'duckdb', 'libsumo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
