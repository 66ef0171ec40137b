"""Issue 33: ``--out`` never replaces a file silently, never writes into the store, never renames over a device.

The rule is ``drivelog.store.output``; these run it through the verbs (sql, runs, episodes, doctor) on a small
home indexed from a synthetic recording (no SUMO), and through the helper itself.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from drivelog.cli import main
from drivelog.errors import UsageError
from drivelog.store.home import Home
from drivelog.store.output import out_file

from .test_hardening import _one_line, synthetic_run

VERBS = {"sql": ["sql", "SELECT 1 AS a"], "runs": ["runs"], "episodes": ["episodes"]}


@pytest.fixture
def home(tmp_path: Path) -> Home:
    home = Home(tmp_path / "home")
    home.runs.mkdir(parents=True)
    synthetic_run(home.run_file("syn"))
    assert main(["index", "--home", str(home.root), "--quiet"]) == 0
    return home


def _state(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("verb", sorted(VERBS))
def test_out_never_writes_over_the_store_even_with_overwrite(home: Home, verb: str, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(home.root)  # the report's `--out catalog.duckdb`, relative to the home
    before = _state(home.root)
    for out in ("catalog.duckdb", "runs/syn.mcap", "runs/new.mcap", "tables/ego/x.csv", str(home.catalog)):
        for extra in ([], ["--overwrite"]):
            _one_line(capsys, main([*VERBS[verb], "--out", out, *extra, "--home", str(home.root)]),
                      "data home's own files", "--out")
    assert _state(home.root) == before


@pytest.mark.parametrize("verb", sorted(VERBS))
def test_out_refuses_an_existing_file_unless_overwrite(home: Home, verb: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "result.csv"
    out.write_text("an earlier result\n")
    argv = [*VERBS[verb], "--out", str(out), "--home", str(home.root)]
    _one_line(capsys, main(argv), "result.csv exists", "--overwrite")
    assert out.read_text() == "an earlier result\n"
    assert main([*argv, "--overwrite"]) == 0
    assert out.read_text() != "an earlier result\n" and out.read_text().startswith(("a\n", "run_id,"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home", "result.csv"]  # no temporary file left


def test_out_writes_into_a_fifo_and_through_a_symlink(home: Home, tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader is there: the writer's open never blocks
    try:
        assert main(["sql", "SELECT 1 AS a", "--out", str(fifo), "--format", "csv", "--home", str(home.root)]) == 0
        got = os.read(reader, 1 << 16)
    finally:
        os.close(reader)
    assert got == b"a\n1\n" and stat.S_ISFIFO(fifo.lstat().st_mode)  # written to, not replaced
    target, link = tmp_path / "target.csv", tmp_path / "link.csv"
    target.write_text("old\n")
    link.symlink_to(target)
    assert main(["sql", "SELECT 2 AS b", "--out", str(link), "--overwrite", "--home", str(home.root)]) == 0
    assert link.is_symlink() and target.read_text() == "b\n2\n"
    into_store = tmp_path / "sneaky.csv"
    into_store.symlink_to(home.run_file("syn"))
    with pytest.raises(UsageError, match="data home's own files"):
        out_file(into_store, home=home, overwrite=True)


def test_out_to_a_full_device_fails_in_one_line_and_leaves_the_device(home: Home, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full"  # a node of /dev/full's device, never the real one (the defect replaced it)
    try:
        os.mknod(full, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    except (PermissionError, OSError):
        pytest.skip("cannot make a device node here (not root)")
    _one_line(capsys, main(["sql", "SELECT 1 AS a", "--out", str(full), "--home", str(home.root)]),
              f"cannot write {full}", "No space left on device", "--out")
    assert stat.S_ISCHR(full.lstat().st_mode) and sorted(p.name for p in tmp_path.iterdir()) == ["full", "home"]


def test_out_refuses_a_directory_and_a_block_device(home: Home, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="is a directory"):
        out_file(tmp_path, home=home, overwrite=True)
    blocks = [p for p in Path("/dev").iterdir() if p.is_block_device()] if Path("/dev").is_dir() else []
    if blocks:
        with pytest.raises(UsageError, match="not a regular file"):
            out_file(blocks[0], home=home, overwrite=True)


def test_doctor_recover_out_never_writes_into_the_store(home: Home, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    whole = home.run_file("syn").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    before = _state(home.root)
    argv = ["doctor", str(cut), "--recover", "--home", str(home.root), "--out"]
    _one_line(capsys, main([*argv, str(home.run_file("syn"))]), "data home's own files")
    _one_line(capsys, main([*argv, str(home.run_file("recovered"))]), "data home's own files")
    assert _state(home.root) == before
    assert main([*argv, str(tmp_path / "recovered.mcap")]) == 0
    assert main(["doctor", str(tmp_path / "recovered.mcap")]) in (0, 1)


def test_the_store_folders_out_refuses_are_the_ones_the_layers_write() -> None:
    from drivelog.store.home import STORE_DIRS
    from drivelog.train.offline.layout import DATASETS_DIR
    from drivelog.train.sources.consumed_stream import CONSUMED_DIR

    assert {CONSUMED_DIR, DATASETS_DIR} <= set(STORE_DIRS)
    home = Home(Path("/h"))
    assert all(home.owns(p) for p in (home.catalog, home.runs / "x.mcap", home.tables, home.checkpoints / "r",
                                      home.locks / "a.lock", home.root / "catalog.duckdb.wal"))
    assert not any(home.owns(p) for p in (home.rerun / "x.rrd", home.reports / "r.md", home.root, Path("/x")))
