"""Imports point one way: store <- ingest <- replay <- train; the CLI (drivelog/) may import everything."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "store": set(),
    "ingest": {"store"},
    "replay": {"store", "ingest"},
    "train": {"store", "ingest", "replay"},
}


def _our_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "drivelog" and len(parts) > 1 and parts[1] in ALLOWED:
                found.add(parts[1])
            if parts[0] in ALLOWED:  # ``import store`` is never right
                found.add(f"bare:{parts[0]}")
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_one_way(package: str) -> None:
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = {p for p in _our_imports(path) - ALLOWED[package] - {package}}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"
