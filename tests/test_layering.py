"""Imports point one way: store <- ingest <- replay <- train; the CLI (drivelog/) may import everything, and
nothing in the four packages imports the CLI, and no command imports ``drivelog.cli``; inside ``train``, each
part stands on the floors below it (:data:`TRAIN_FLOORS`: ``core``, then ``base``, then experience, evaluation
and offline, then the roof) and ``train.research`` is imported by the CLI only; and no module imports itself
back through others (no import cycles). Relative and function-level imports count as what they resolve to."""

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
SEPARATE = {
    "drivelog.ingest.sim": ("drivelog.ingest.kafka", "drivelog.ingest.recorder"),
    "drivelog.ingest.kafka": ("drivelog.ingest.sim", "drivelog.ingest.recorder"),
    "drivelog.train.sources": ("drivelog.train.evaluation",),
    "drivelog.train.evaluation": ("drivelog.train.sources",),
}
"""Sub-packages and what they must not import: SUMO and Kafka meet only in the recorder's callers (the
recorder imports ``sim``; a Kafka sink reaches it as a parameter), and neither imports the recorder;
experience and evaluation share the core below them, never each other."""
CORE = "drivelog.train.core"
"""The learning core imports nothing of ``drivelog.train`` but itself."""
TRAIN_FLOORS = {
    "core": set(),
    "base": {"core"},
    "sources": {"core", "base"},
    "evaluation": {"core", "base"},
    "offline": {"core", "base", "sources", "evaluation", "env", "registration"},
    "env": {"base"},
    "registration": {"env"},
}
"""What each part of ``drivelog.train`` may import of ``train`` besides itself: ``base`` (a run's config, seeds,
checkpoints, iterations table) is the ground floor, on ``core`` only; experience, evaluation and the offline
datasets stand on it; the roof (``trainer``, ``demo``, ``bundle``, ``research``) is what no floor imports."""
RESEARCH = "drivelog.train.research"
"""Comparisons and the paper's protocol: imported by nothing but the command line."""
CLI = {"cli", "commands", "__main__"}
"""Modules of the thin ``drivelog`` package that belong to the command line."""


FOLDERS = ("drivelog", *ALLOWED)
"""Every folder of the installed package (``drivelog/`` imports as itself, the others as ``drivelog.<x>``)."""


def _module_name(path: Path) -> list[str]:
    """``train/offline/bc.py`` -> ["drivelog", "train", "offline", "bc"] (the folders import as drivelog.<x>)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return parts if parts[0] == "drivelog" else ["drivelog", *parts]


def _resolve(path: Path, node: ast.ImportFrom) -> list[str]:
    """The absolute dotted names an ``from ... import ...`` statement reaches (relative ones resolved)."""
    if node.level == 0:
        base = (node.module or "").split(".")
    else:
        package = _module_name(path)[:-1]  # a module's package; for __init__.py the package itself
        base = package[: len(package) - (node.level - 1)] + ((node.module or "").split(".") if node.module else [])
    if node.module:
        return [".".join(base)]
    return [".".join([*base, a.name]) for a in node.names]  # ``from .. import store``


def _our_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = _resolve(path, node)
        for name in names:
            parts = name.split(".")
            if parts[0] == "drivelog" and len(parts) > 1 and parts[1] in ALLOWED:
                found.add(parts[1])
            if parts[0] == "drivelog" and len(parts) > 1 and parts[1] in CLI:
                found.add(f"cli:{parts[1]}")
            if parts[0] in ALLOWED:  # ``import store`` is never right
                found.add(f"bare:{parts[0]}")
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_one_way(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert len(files) > 3
    for path in files:
        bad = {p for p in _our_imports(path) - ALLOWED[package] - {package}}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("package", sorted(SEPARATE))
def test_sub_packages_stay_apart(package: str) -> None:
    modules = _modules()
    inside = [name for name in modules if name == package or name.startswith(package + ".")]
    assert len(inside) > 3
    for name in inside:
        bad = sorted(e for e in _module_edges(modules[name], modules)
                     if any(e == f or e.startswith(f + ".") for f in SEPARATE[package]))
        assert not bad, f"{modules[name].relative_to(ROOT)} imports {bad}"


def test_train_core_stands_alone() -> None:
    modules = _modules()
    inside = [name for name in modules if name.startswith(CORE + ".")]
    assert len(inside) > 3
    for name in inside:
        bad = sorted(e for e in _module_edges(modules[name], modules)
                     if e.startswith("drivelog.train") and not e.startswith(CORE))
        assert not bad, f"{modules[name].relative_to(ROOT)} imports {bad}"


def test_relative_and_cli_imports_are_seen(tmp_path: Path) -> None:
    """The checker itself: a relative import that climbs out of ``train`` into ``drivelog.commands``, and one
    that stays inside, resolve to what Python would import."""
    fake = ROOT / "train" / "offline" / "_probe.py"
    tree = ast.parse("from ...commands import _flags\nfrom ..core.ppo import PPO\nfrom . import bc\n")
    resolved = [n for node in tree.body if isinstance(node, ast.ImportFrom) for n in _resolve(fake, node)]
    assert resolved == ["drivelog.commands", "drivelog.train.core.ppo", "drivelog.train.offline.bc"]
    probe = tmp_path / "probe.py"
    probe.write_text("from drivelog.cli import main\n")
    assert _our_imports(probe) == {"cli:cli"}


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its own name, not ``<name>.__init__``)."""
    found = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = _module_name(path)
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _module_edges(path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of ours that ``path`` imports anywhere in its body (function-level imports included):
    ``from a.b import c`` reaches ``a.b.c`` when that is a module, else ``a.b``. Importing a module also runs
    its packages' ``__init__``; that edge is Python's, not the module's, and is left out."""
    edges: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            edges |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            (base,) = _resolve(path, node) if node.module else [_resolve(path, node)[0].rsplit(".", 1)[0]]
            for alias in node.names:
                target = f"{base}.{alias.name}"
                edges.add(target if target in modules else base)
    return edges & set(modules)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as the path that closes it (``[a, b, a]``), or None when it is
    acyclic."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_no_import_cycles() -> None:
    """No module reaches itself through the modules it imports, lazily or not: shared types live below both
    sides (a cycle is broken by moving them down, not by hiding an import in a function)."""
    modules = _modules()
    graph = {name: _module_edges(path, modules) - {name} for name, path in modules.items()}
    assert sum(len(e) for e in graph.values()) > 100  # the graph was really built
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_cycles_are_seen() -> None:
    """The checker itself: a cycle is found and printed as the path that closes it; a diamond is no cycle."""
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}) is None
    modules = _modules()
    edges = _module_edges(ROOT / "train" / "offline" / "learner.py", modules)
    assert "drivelog.train.offline.lineage" in edges  # ``from . import lineage``: the module, not the package
    assert "drivelog.train.offline" not in edges


MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
"""The house limits (issue 13): a module a reader can hold, a function that fits a screen (docstring included)."""
MAX_MODULE_DOC_LINES = 24
"""A module docstring says what the module is for and points to docs/ for the essay (issue 32)."""


def test_modules_and_functions_stay_short() -> None:
    too_long = []
    for folder in ("drivelog", "store", "ingest", "replay", "train"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            source = path.read_text()
            name = path.relative_to(ROOT)
            if source.count("\n") > MAX_MODULE_LINES:
                too_long.append(f"{name}: {source.count(chr(10))} lines")
            doc = ast.get_docstring(ast.parse(source), clean=False) or ""
            if doc.count("\n") + 1 > MAX_MODULE_DOC_LINES:
                too_long.append(f"{name}: a {doc.count(chr(10)) + 1}-line module docstring")
            for node in ast.walk(ast.parse(source)):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    lines = (node.end_lineno or node.lineno) - node.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        too_long.append(f"{name}:{node.lineno} {node.name}: {lines} lines")
    assert not too_long, "over the limits: " + "; ".join(too_long)


def test_commands_never_import_the_cli() -> None:
    """``drivelog.cli`` builds the parser and maps errors; what commands share lives in ``drivelog.commands``
    (``_home``, ``_flags``, ...), so no command imports the module that loads it."""
    modules = _modules()
    inside = [name for name in modules if name.startswith("drivelog.commands.")]
    assert len(inside) > 10
    for name in inside:
        bad = sorted(e for e in _module_edges(modules[name], modules) if e == "drivelog.cli")
        assert not bad, f"{modules[name].relative_to(ROOT)} imports {bad}"


def _train_part(name: str) -> str | None:
    """``drivelog.train.sources.kafka`` -> ``sources``; ``drivelog.train.trainer`` -> ``trainer``."""
    parts = name.split(".")
    return parts[2] if parts[:2] == ["drivelog", "train"] and len(parts) > 2 else None


def train_graph() -> dict[str, set[str]]:
    """The parts of ``drivelog.train`` (sub-packages and top-level modules) and the parts each imports."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        if (part := _train_part(name)) is not None:
            reached = {_train_part(e) for e in _module_edges(path, modules)}
            graph.setdefault(part, set()).update(p for p in reached if p is not None and p != part)
    return graph


def test_train_stands_on_its_floors() -> None:
    graph = train_graph()
    assert set(TRAIN_FLOORS) <= set(graph)
    for part, allowed in TRAIN_FLOORS.items():
        assert graph[part] <= allowed, f"train/{part} imports {sorted(graph[part] - allowed)}"


def test_research_is_imported_by_the_cli_only() -> None:
    modules = _modules()
    inside = [name for name in modules if name.startswith(RESEARCH + ".")]
    assert len(inside) > 5
    for name, path in modules.items():
        if name.startswith(("drivelog.commands", "drivelog.cli", RESEARCH)):
            continue
        bad = sorted(e for e in _module_edges(path, modules) if e == RESEARCH or e.startswith(RESEARCH + "."))
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
