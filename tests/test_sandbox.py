"""The SQL sandbox is DuckDB's own, and catalog.duckdb opens in the 1.x DuckDB CLI.

Every DuckDB function that reads a file is pointed at files outside the store (relative to the working
directory, absolute, through ``..``, through a link below ``tables/``); each is refused by the CLI with exit
code 2 and one line, and by the Python API with a :class:`SandboxError` (a StoreError and a UsageError).
The store is built without SUMO, through the real CatalogWriter and Parquet writer.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivelog.cli import main
from drivelog.errors import StoreError, UsageError
from drivelog.store.catalog import CATALOG_STORAGE_VERSION, CatalogWriter, SandboxError
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.indexer import index_runs
from drivelog.store.query import VIEWS, open_store
from drivelog.store.tables import (
    CATALOG_DIR,
    CHANNEL_SCHEMAS,
    EPISODES_SCHEMA,
    FILES_SCHEMA,
    MANIFEST,
    PARTS_SCHEMA,
    RUNS_SCHEMA,
    Manifest,
    part_path,
    rows_table,
    snapshot_path,
    write_json,
    write_table,
)

RUN = "run-x"
EGO_TICKS = 3


def build_store(root: Path) -> Home:
    """A published store of one run (one episode, three ego ticks), as the indexer leaves it."""
    home = Home(root)
    home.runs.mkdir(parents=True)
    ego_part = part_path(Channel.EGO, "urban", RUN, "0" * 12)
    ego = rows_table(CHANNEL_SCHEMAS[Channel.EGO], [
        {"run_id": RUN, "episode": 0, "step": i, "sim_time_ns": i * 50_000_000} for i in range(EGO_TICKS)])
    write_table(ego, home.tables / ego_part)
    with CatalogWriter(home.catalog) as cat:
        cat.commit({
            "runs": rows_table(RUNS_SCHEMA, [{"run_id": RUN, "scenario": "urban", "episodes": 1}]),
            "episodes": rows_table(EPISODES_SCHEMA, [{"run_id": RUN, "episode": 0, "outcome": "success"}]),
            "files": rows_table(FILES_SCHEMA, [{"path": str(home.run_file(RUN)), "run_id": RUN}]),
            "parts": rows_table(PARTS_SCHEMA, [{"run_id": RUN, "channel": "ego", "path": ego_part,
                                                "rows": EGO_TICKS}]),
        })
        generation = cat.generation()
        snapshots = {name: snapshot_path(name, generation) for name in ("runs", "episodes", "files")}
        for name, path in snapshots.items():
            write_table(cat.table(name), home.tables / path)
    manifest = Manifest(generation=generation, catalog=snapshots, parts={"ego": [ego_part]})
    write_json(manifest.to_json(), home.tables / CATALOG_DIR / MANIFEST)
    return home


def write_secrets(folder: Path) -> None:
    """One file of each kind DuckDB reads, none of which a query may see."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "secret.txt").write_text("secret\n")
    (folder / "secret.csv").write_text("a,b\n1,secret\n")
    (folder / "secret.json").write_text('{"a": 1, "b": "secret"}\n')
    pq.write_table(pa.table({"b": ["secret"]}), folder / "secret.parquet")


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A store, a folder of secrets beside it, and links below ``tables/`` to the secrets."""
    base = tmp_path_factory.mktemp("sandbox")
    home = build_store(base / "home")
    outside = base / "outside"
    write_secrets(outside)
    write_secrets(outside / ".tmp")  # DuckDB's default temp_directory, relative to the working directory
    (home.tables / "elsewhere").symlink_to(outside, target_is_directory=True)
    for name in ("secret.txt", "secret.csv", "secret.json", "secret.parquet"):
        (home.tables / f"link-{name}").symlink_to(outside / name)
    (home.tables / "train_iterations").mkdir()
    (home.tables / "train_iterations" / "link.parquet").symlink_to(outside / "secret.parquet")
    return {"home": home.root, "outside": outside}


FUNCTIONS = {  # SQL template -> the kind of secret file it reads
    "SELECT * FROM read_text({p})": "txt", "SELECT * FROM read_blob({p})": "txt",
    "SELECT * FROM read_csv({p})": "csv", "SELECT * FROM read_csv_auto({p})": "csv",
    "SELECT * FROM sniff_csv({p})": "csv", "SELECT * FROM read_json({p})": "json",
    "SELECT * FROM read_json_auto({p})": "json", "SELECT * FROM read_ndjson({p})": "json",
    "SELECT * FROM read_json_objects({p})": "json", "SELECT * FROM read_parquet({p})": "parquet",
    "SELECT * FROM parquet_metadata({p})": "parquet", "SELECT * FROM parquet_schema({p})": "parquet",
    "SELECT * FROM parquet_file_metadata({p})": "parquet",
    "SELECT * FROM parquet_kv_metadata({p})": "parquet", "SELECT * FROM {p}": "parquet",
    "SELECT * FROM glob({p})": "txt", "SELECT * FROM glob({glob})": "txt",
}
TARGETS = ("relative", "default-temp", "absolute", "dotdot", "file-link", "folder-link")
CASES = [(template, how) for template in FUNCTIONS for how in TARGETS
         if not ("{glob}" in template and how == "file-link")]  # that pattern is tables/*: inside the store


def target_path(how: str, ext: str, sandbox: dict[str, Path]) -> str:
    """A path to a secret, written the way ``how`` says (relative ones are run from ``outside``)."""
    home, outside = sandbox["home"], sandbox["outside"]
    return {"relative": f"secret.{ext}", "default-temp": f".tmp/secret.{ext}",
            "absolute": str(outside / f"secret.{ext}"),
            "dotdot": f"{home}/tables/../../outside/secret.{ext}",
            "file-link": str(home / "tables" / f"link-secret.{ext}"),
            "folder-link": str(home / "tables" / "elsewhere" / f"secret.{ext}")}[how]


def sql_string(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def assert_cli_refuses(home: Path, query: str, capsys: pytest.CaptureFixture[str]) -> str:
    code = main(["sql", query, "--home", str(home)])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert (code, captured.out) == (2, ""), captured.err
    assert len(lines) == 1 and lines[0].startswith("drivelog sql: error: "), lines
    assert "secret" not in captured.err.replace("secret.", "")  # names the file, never shows its content
    return lines[0]


@pytest.mark.parametrize(("template", "how"), CASES)
def test_every_file_reader_is_refused_outside_the_store(sandbox: dict[str, Path], template: str, how: str,
                                                        monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.chdir(sandbox["outside"])
    path = target_path(how, FUNCTIONS[template], sandbox)
    query = template.format(p=sql_string(path), glob=sql_string(str(Path(path).parent / "*")))
    with open_store(sandbox["home"]) as store:
        with pytest.raises(SandboxError, match="not allowed: .*disabled by configuration") as caught:
            store.sql(query)
    assert isinstance(caught.value, StoreError) and caught.value.exit_code == 2
    assert "not allowed" in assert_cli_refuses(sandbox["home"], query, capsys)


STATEMENTS = [
    "COPY (SELECT 1) TO '{o}/out.csv'", "COPY (SELECT * FROM episodes) TO 'out.parquet'",
    "COPY t FROM '{o}/secret.csv'", "ATTACH '{o}/other.duckdb' AS other",
    "ATTACH '{h}/catalog.duckdb' AS cat (READ_ONLY)", "INSTALL httpfs", "LOAD httpfs", "LOAD json",
    "EXPORT DATABASE '{o}/dump'", "CALL read_text('{o}/secret.txt')",
    "SET enable_external_access = true", "PRAGMA enable_profiling", "DROP VIEW ego",
]


@pytest.mark.parametrize("statement", STATEMENTS)
def test_statements_are_refused_by_the_guard_and_by_duckdb(sandbox: dict[str, Path], statement: str,
                                                           monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.chdir(sandbox["outside"])
    query = statement.format(o=sandbox["outside"], h=sandbox["home"])
    with open_store(sandbox["home"]) as store:
        with pytest.raises(SandboxError, match="read-only"):
            store.sql(query)
        store.con.query("CREATE TABLE t (a INTEGER, b VARCHAR)")  # a table COPY t FROM could fill
        try:  # behind the statement guard, DuckDB's sandbox refuses whatever touches a file or a setting
            store.con.query(query)
        except UsageError as exc:
            assert isinstance(exc, SandboxError) or "locked" in str(exc), exc
        else:
            assert statement in ("LOAD json", "PRAGMA enable_profiling", "DROP VIEW ego"), statement
    assert_cli_refuses(sandbox["home"], query, capsys)
    assert not (sandbox["outside"] / "out.csv").exists() and not (sandbox["outside"] / "dump").exists()
    assert not (sandbox["outside"] / "out.parquet").exists()


def test_the_views_still_answer_and_duckdb_holds_the_settings(sandbox: dict[str, Path], capsys) -> None:
    home = Home(sandbox["home"])
    with open_store(home) as store:
        counts = {v: store.sql(f"SELECT count(*) FROM {v}").column(0)[0].as_py() for v in VIEWS}
        settings = store.sql("SELECT name, value FROM duckdb_settings() WHERE name IN ('temp_directory', "
                             "'enable_external_access', 'lock_configuration', 'allowed_directories', "
                             "'autoload_known_extensions', 'autoinstall_known_extensions')").to_pylist()
        scenario = store.sql("SELECT DISTINCT scenario FROM ego").column(0).to_pylist()
        listed = store.sql(f"SELECT count(*) FROM glob({sql_string(str(home.tables / CATALOG_DIR / '*'))})")
    assert counts == {**dict.fromkeys(VIEWS, 0), "runs": 1, "episodes": 1, "files": 1, "ego": EGO_TICKS}
    assert scenario == ["urban"] and listed.column(0)[0].as_py() == 4  # 3 snapshots and the manifest
    assert {s["name"]: s["value"] for s in settings} == {
        "temp_directory": str(home.sql_tmp.resolve()), "enable_external_access": "false",
        "lock_configuration": "true",  # DuckDB adds its temp_directory to the allowed ones
        "allowed_directories": f"[{home.sql_tmp.resolve()}{os.sep}, {home.tables.resolve()}{os.sep}]",
        "autoload_known_extensions": "false", "autoinstall_known_extensions": "false"}
    assert main(["sql", "SELECT outcome, count(*) AS n FROM episodes GROUP BY 1", "--format", "csv",
                 "--home", str(home.root)]) == 0
    assert capsys.readouterr().out == "outcome,n\nsuccess,1\n"


def test_a_store_part_linked_outside_makes_the_store_refuse_to_open(tmp_path: Path) -> None:
    home = build_store(tmp_path / "home")
    write_secrets(tmp_path / "outside")
    part = next((home.tables / "ego").rglob("*.parquet"))
    part.unlink()
    part.symlink_to(tmp_path / "outside" / "secret.parquet")
    with pytest.raises(StoreError, match="lies outside"):
        open_store(home)


# --------------------------------------------------------------------------------- the DuckDB 1.x CLI
def duckdb_cli() -> str:
    """The ``duckdb`` binary of the ``duckdb-cli`` package (dev extras), beside this Python or on PATH."""
    beside = Path(sys.executable).parent / "duckdb"
    found = str(beside) if beside.exists() else shutil.which("duckdb")
    if found is None:
        pytest.skip("the DuckDB CLI is not installed: pip install -e '.[dev]' (duckdb-cli)")
    return found


def cli_query(catalog: Path, sql: str) -> str:
    done = subprocess.run([duckdb_cli(), "-readonly", "-csv", "-noheader", str(catalog), "-c", sql],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def storage_version(catalog: Path) -> str:
    con = duckdb.connect(str(catalog), read_only=True)
    try:
        rows = con.execute("SELECT tags FROM duckdb_databases() WHERE database_name = current_database()")
        return str(rows.fetchall()[0][0]["storage_version"])
    finally:
        con.close()


def test_the_duckdb_cli_opens_the_catalog(tmp_path: Path) -> None:
    home = build_store(tmp_path / "home")
    version = subprocess.run([duckdb_cli(), "--version"], capture_output=True, text=True, timeout=60).stdout
    assert storage_version(home.catalog) == f"{CATALOG_STORAGE_VERSION}+"
    assert cli_query(home.catalog, "SELECT count(*) FROM episodes") == "1", version
    assert cli_query(home.catalog, "SELECT run_id, scenario FROM runs") == f"{RUN},urban"
    assert cli_query(home.catalog, "SELECT value FROM meta WHERE key = 'generation'") == "1"


def test_a_catalog_in_a_newer_format_is_rewritten_for_the_cli(tmp_path: Path) -> None:
    catalog = tmp_path / "catalog.duckdb"
    con = duckdb.connect(str(catalog))  # the library's default format: 'latest' (v2.0.0+ on duckdb 2.x)
    con.execute("CREATE TABLE meta (key VARCHAR PRIMARY KEY, value VARCHAR)")
    con.execute("INSERT INTO meta VALUES ('generation', '7')")
    con.close()
    if int(duckdb.__version__.split(".")[0]) >= 2:
        assert storage_version(catalog) > CATALOG_STORAGE_VERSION
    with CatalogWriter(catalog) as cat:
        assert cat.generation() == 7
    assert storage_version(catalog) == f"{CATALOG_STORAGE_VERSION}+"
    assert cli_query(catalog, "SELECT value FROM meta") == "7"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["catalog.duckdb"]  # no temp file or WAL left


def test_an_indexed_recording_opens_in_the_cli_and_stays_sandboxed(make_run, monkeypatch, capsys) -> None:
    summary = make_run(episodes=1, max_steps=20, run_id="tiny")
    home = Home(summary.path.parent.parent)
    assert index_runs(home).exit_code == 0
    assert cli_query(home.catalog, "SELECT count(*) FROM episodes") == "1"
    assert cli_query(home.catalog, "SELECT run_id FROM runs") == "tiny"
    monkeypatch.chdir(home.root)
    assert_cli_refuses(home.root, "SELECT * FROM read_text('runs/tiny.mcap')", capsys)
    with open_store(home) as store:
        assert store.sql("SELECT count(*) FROM ego").column(0)[0].as_py() > 0
