"""Each compiled extension has a ``.pyi`` stub that matches it (mypy's stubtest: every function of the built
module is in the stub and every stub function exists), and the wheel ships the stubs.

Like dev.sh's ``type_check``, stubtest runs over a tree of links shaped as the installed package (the four
folders are mapped into drivelog/ at install time, which mypy cannot follow)."""

from __future__ import annotations

import importlib
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXTENSIONS = {"drivelog.ingest._capture": "ingest/_capture.pyi", "drivelog.ingest._sumostep": "ingest/_sumostep.pyi",
              "drivelog.store._chunkwalk": "store/_chunkwalk.pyi", "drivelog.store._encode": "store/_encode.pyi"}


def test_every_extension_in_setup_has_a_stub() -> None:
    setup = (ROOT / "setup.py").read_text()
    for module, stub in EXTENSIONS.items():
        assert f'Extension("{module}"' in setup and (ROOT / stub).is_file(), stub
    assert setup.count("Extension(") == len(EXTENSIONS)


def test_the_stubs_are_package_data() -> None:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "*.pyi" in data["drivelog.ingest"] and "*.pyi" in data["drivelog.store"], data


@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy is not installed (dev extra)")
def test_the_stubs_match_the_built_extensions(tmp_path: Path) -> None:
    for module in EXTENSIONS:
        try:
            importlib.import_module(module)
        except ImportError:
            pytest.skip(f"{module} is not built (needs a C++ compiler at install)")
    tree = tmp_path / "drivelog"
    tree.mkdir()
    for f in (ROOT / "drivelog").iterdir():
        (tree / f.name).symlink_to(f)
    for folder in ("store", "ingest", "replay", "train"):
        (tree / folder).symlink_to(ROOT / folder)
    done = subprocess.run([sys.executable, "-m", "mypy.stubtest", "--mypy-config-file", str(ROOT / "pyproject.toml"),
                           *EXTENSIONS], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
