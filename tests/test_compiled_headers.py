"""Every C++ header of the extensions stands alone: it compiles by itself, twice in one file (its include
guard), with the flags and include directories setup.py builds with, and setup.py lists it as a dependency.

A header that needs to be pasted into another file's namespace, after that file's declarations, fails here.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEADERS = sorted(p.relative_to(ROOT).as_posix() for folder in ("ingest", "store") for p in (ROOT / folder).glob("*.h"))
GXX = shutil.which("g++")
needs_gxx = pytest.mark.skipif(GXX is None, reason="no g++ on this machine (the extensions are optional)")


def _syntax_check(source: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``g++ -fsyntax-only`` of C++ ``source`` with setup.py's language level and Python's include dir (setup.py
    adds no other include directory: libsumo is found at run time)."""
    assert GXX is not None
    return subprocess.run([GXX, "-std=c++17", "-fsyntax-only", "-Wall", "-Werror", "-I", sysconfig.get_paths()["include"],
                           "-x", "c++", "-"], input=source, capture_output=True, text=True, cwd=cwd, timeout=120)


def test_there_are_headers_to_check() -> None:
    assert "ingest/_capture_rules.h" in HEADERS and "ingest/_nogil.h" in HEADERS, HEADERS


@needs_gxx
@pytest.mark.parametrize("header", HEADERS)
def test_a_header_compiles_alone_and_twice(header: str) -> None:
    path = ROOT / header
    name = path.name
    done = _syntax_check(f'#include "{name}"\n#include "{name}"\n', path.parent)
    assert done.returncode == 0, f"{header} does not compile on its own:\n{done.stderr[-3000:]}"


def test_setup_lists_every_header_an_extension_includes() -> None:
    """A header missing from ``depends`` would not rebuild its extension when it changes."""
    setup = (ROOT / "setup.py").read_text()
    for header in HEADERS:
        assert f'"{header}"' in setup, f"{header} is not in setup.py's depends"


def _names_a_module_that_exists(name: str) -> bool:
    """Whether dotted ``name`` (``drivelog.ingest.sim.shaping.near_features``) names a module of the tree, and
    then something that module defines (an extension's capsule names aside)."""
    parts = name.split(".")[1:]
    where = ROOT / {"ingest": "ingest", "store": "store", "replay": "replay", "train": "train"}.get(parts[0], "drivelog")
    rest = parts[1:] if where.name != "drivelog" else parts
    for i, part in enumerate(rest):
        if (where / f"{part}.py").is_file():
            source = (where / f"{part}.py").read_text()
            attr = rest[i + 1] if i + 1 < len(rest) else None
            return attr is None or re.search(rf"^\s*(def |class )?{attr}\b", source, re.M) is not None
        if (where / f"{part}.cpp").is_file() or (where / f"{part}.pyi").is_file():
            return True
        if not (where / part).is_dir():
            return False
        where = where / part
    return True


def test_the_compiled_sources_name_modules_that_exist() -> None:
    """The C++ comments point the reader at the Python twin of each part (``drivelog.ingest.sim.tickrules``...):
    a module that moved leaves a name that leads nowhere."""
    stale = []
    for path in sorted([*ROOT.glob("ingest/*.[ch]*"), *ROOT.glob("store/*.[ch]*")]):
        if path.suffix not in (".cpp", ".h"):
            continue
        for name in set(re.findall(r"drivelog(?:\.[A-Za-z_]\w*)+", path.read_text())):
            if not _names_a_module_that_exists(name):
                stale.append(f"{path.relative_to(ROOT)}: {name}")
    assert not stale, stale
