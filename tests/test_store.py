"""The store on real recordings: index (idempotent, incremental), metrics, SQL, bad input, concurrency."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivelog.cli import main
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.indexer import IndexConfig, index_runs
from drivelog.store.mcap_io import RunFile
from drivelog.store.metrics import EpisodeMetrics
from drivelog.store.query import VIEWS, open_store

from .support import record_run, run_cli

METRIC_FIELDS = [f.name for f in dataclasses.fields(EpisodeMetrics)]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """Three small real runs (and their recorder summaries), recorded once for the module."""
    root = tmp_path_factory.mktemp("recordings")
    summaries = {
        "a": record_run(root, driver="idm", seed=7, episodes=2, max_steps=120, run_id="run-a"),
        "b": record_run(root, driver="random", seed=8, episodes=2, max_steps=100, run_id="run-b"),
        "c": record_run(root, scenario="suburban", driver="idm", seed=9, episodes=1, max_steps=100,
                        run_id="run-c"),
        "t": record_run(root, driver="idm", seed=3, episodes=3, max_steps=150, run_id="run-t"),
    }
    return {"root": root, **summaries}


def _home(tmp_path: Path, recordings: dict[str, object], *names: str) -> Home:
    home = Home(tmp_path / "home")
    home.runs.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy2(recordings[name].path, home.runs)  # type: ignore[attr-defined]
    return home


def _contents(home: Home) -> dict[str, list[tuple[str, ...]]]:
    """Every view's rows, sorted (files: without the wall-clock columns)."""
    out = {}
    with open_store(home) as store:
        for view in VIEWS:
            table = store.table(view)
            if view == "files":
                table = table.drop_columns(["indexed_at", "index_s"])
            out[view] = sorted(tuple(map(repr, row.values())) for row in table.to_pylist())
    return out


def _part_stats(home: Home) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(home.tables)): (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in home.tables.rglob("*.parquet")}


def test_index_twice_changes_nothing_and_a_new_run_is_the_only_one_read(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "a", "b")
    first = index_runs(home)
    assert [r.status for r in first.results] == ["indexed", "indexed"] and first.exit_code == 0
    manifest_path = home.tables / "_catalog/manifest.json"
    before, parts, manifest = _contents(home), _part_stats(home), manifest_path.read_bytes()
    assert len(before["ego"]) == sum(recordings[n].ticks for n in "ab")
    assert len(before["actors"]) == sum(recordings[n].actor_states for n in "ab")

    second = index_runs(home)
    assert [r.status for r in second.results] == ["unchanged", "unchanged"]
    assert second.generation == first.generation
    assert _contents(home) == before and _part_stats(home) == parts
    assert manifest_path.read_bytes() == manifest

    shutil.copy2(recordings["c"].path, home.runs)
    third = index_runs(home)
    by_run = {r.run_id: r.status for r in third.results}
    assert by_run == {"run-a": "unchanged", "run-b": "unchanged", "run-c": "indexed"}
    after = _contents(home)
    for view in ("ego", "actors", "episodes"):
        assert set(before[view]) < set(after[view])  # old rows kept as they were, new ones added
    old_parts = {k: v for k, v in _part_stats(home).items() if "run-a" in k or "run-b" in k}
    assert old_parts == {k: v for k, v in parts.items() if "_catalog" not in k}  # not rewritten
    with open_store(home) as store:
        scen = store.sql("SELECT DISTINCT scenario FROM actors ORDER BY 1").column(0).to_pylist()
    assert scen == ["suburban", "urban"]


def test_changed_file_replaces_its_run(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "a")
    index_runs(home)
    target = home.run_file("run-a")
    shutil.copy2(recordings["b"].path, target)  # same path, another recording (run-b) inside
    result = index_runs(home).results[0]
    assert result.status == "indexed" and result.run_id == "run-b"
    with open_store(home) as store:
        assert store.sql("SELECT list(run_id) FROM runs").column(0)[0].as_py() == ["run-b"]
        assert store.sql("SELECT count(*) FROM ego WHERE run_id = 'run-a'").column(0)[0].as_py() == 0
    old = [p for p in home.tables.rglob("*.parquet") if "run-a" in str(p)]
    assert len(old) == 4  # kept for one more generation: a reader may still be on the previous one
    index_runs(home, config=IndexConfig(force=True))
    assert not any(p.exists() for p in old)  # then collected


def test_a_copy_is_a_duplicate_and_parallel_reads_give_the_same_store(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "a", "b", "c")
    shutil.copy2(home.run_file("run-a"), home.runs / "zz-copy-of-a.mcap")
    report = index_runs(home, config=IndexConfig(jobs=2, commit_interval_s=0))  # commits while workers write
    assert [r.status for r in report.results] == ["indexed", "indexed", "indexed", "duplicate"]
    assert report.exit_code == 1 and "already indexed from" in report.results[-1].message
    serial = _home(tmp_path / "serial", recordings, "a", "b", "c")
    index_runs(serial)
    got, want = _contents(home), _contents(serial)
    assert all(got[view] == want[view] for view in VIEWS if view not in ("runs", "files"))  # paths differ
    query = "SELECT * EXCLUDE (path) FROM runs ORDER BY run_id"
    with open_store(home) as a, open_store(serial) as b:
        assert a.sql(query) == b.sql(query)
        # the original's parts survived the copy's
        ticks = a.sql("SELECT count(*) FROM ego WHERE run_id = 'run-a'").column(0)[0].as_py()
    assert ticks == recordings["a"].ticks


def test_episode_table_equals_the_recorders_metrics(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "a", "b", "c")
    index_runs(home)
    with open_store(home) as store:
        rows = {(r["run_id"], r["episode"]): r for r in store.table("episodes").to_pylist()}
        runs = {r["run_id"]: r for r in store.table("runs").to_pylist()}
    assert len(rows) == 5
    for name in "abc":
        summary = recordings[name]
        assert runs[summary.run_id]["complete"] and runs[summary.run_id]["ticks"] == summary.ticks
        for ep in summary.episodes:
            row = rows[(summary.run_id, ep.episode)]
            expected = dataclasses.asdict(ep.metrics)
            assert {k: row[k] for k in METRIC_FIELDS} == expected  # exact, computed again from the ego rows
            assert row["metrics_match"] and row["seed"] == ep.seed
            assert EpisodeMetrics.from_dict(json.loads(row["recorded_json"])) == ep.metrics
            assert row["jerk_range_mps3"] == ep.metrics.max_abs_jerk_mps3 - ep.metrics.min_abs_jerk_mps3
            assert row["driver"] == runs[summary.run_id]["driver"] and row["scenario"]


def test_tables_hold_exactly_what_the_file_holds(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "b")
    index_runs(home)
    decoded: dict[Channel, list[codec.Record]] = {c: [] for c in Channel}
    with RunFile(recordings["b"].path) as rf:
        for channel, rec in rf.records():
            decoded[channel].append(rec)
    with open_store(home) as store:
        actors = store.sql("SELECT * FROM actors ORDER BY episode, step").to_pydict()
        ego = store.sql("SELECT * FROM ego ORDER BY episode, step").to_pylist()
        tls = store.sql("SELECT * FROM tls ORDER BY episode, step").to_pydict()
        events = store.sql("SELECT kind, outcome, detail_json FROM events ORDER BY sim_time_ns").to_pylist()
    recs = decoded[Channel.ACTORS]
    assert actors["id"] == [i for r in recs for i in r.id]
    assert actors["step"] == [r.step for r in recs for _ in r.id]
    for name in codec.column_fields(Channel.ACTORS):
        want = np.concatenate([getattr(r, name) for r in recs])
        assert np.array_equal(np.array(actors[name], np.float32), want)
    assert tls["state"] == [s for r in decoded[Channel.TLS] for s in r.state]
    assert len(ego) == len(decoded[Channel.EGO])
    for row, rec in zip(ego, decoded[Channel.EGO]):
        for name in codec.field_names(Channel.EGO):
            want, got = getattr(rec, name), row[name]
            if name == "obs":
                assert np.array_equal(np.array(got, np.float32), np.array(want, np.float32))
            elif isinstance(want, float) and math.isnan(want):
                assert math.isnan(got)
            else:
                assert got == want, name
    assert events == [{"kind": e.kind, "outcome": e.outcome, "detail_json": e.detail_json}
                      for e in decoded[Channel.EVENTS]]


def _truncate(path: Path, fraction: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])


def test_truncated_and_foreign_files_keep_what_is_indexed(tmp_path: Path, recordings, capsys) -> None:
    home = _home(tmp_path, recordings, "a", "t")
    _truncate(home.run_file("run-t"), 0.7)
    code = main(["index", "--home", str(home.root), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert "warning" in err and "run-t.mcap" in err and "incomplete" in err and "Traceback" not in err
    with open_store(home) as store:
        runs = {r["run_id"]: r for r in store.table("runs").to_pylist()}
        kept = store.sql("SELECT list(DISTINCT episode ORDER BY episode) FROM ego WHERE run_id = 'run-t'")
    assert runs["run-a"]["complete"] and not runs["run-t"]["complete"]
    episodes = runs["run-t"]["episodes"]
    assert 1 <= episodes < 3 and kept.column(0)[0].as_py() == list(range(episodes))  # only complete ones
    for ep in recordings["t"].episodes[:episodes]:
        assert _episode(home, "run-t", ep.episode) == dataclasses.asdict(ep.metrics)
    before = _contents(home)

    (home.runs / "junk.mcap").write_bytes(b"this is not a recording\n" * 10)
    code = main(["index", "--home", str(home.root), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert [line for line in err if "junk.mcap" in line] == [
        f"drivelog index: error: {home.runs / 'junk.mcap'} is not an MCAP file"]
    assert _contents(home) == before  # nothing indexed was lost or changed


def _episode(home: Home, run_id: str, episode: int) -> dict[str, object]:
    with open_store(home) as store:
        query = "SELECT * FROM episodes WHERE run_id = ? AND episode = ?"
        row = store.sql(query, [run_id, episode]).to_pylist()[0]
    return {k: row[k] for k in METRIC_FIELDS}


@pytest.mark.parametrize("statement", [
    "DROP VIEW episodes", "INSERT INTO runs SELECT * FROM runs", "DELETE FROM episodes",
    "COPY (SELECT 1) TO 'x.csv'", "ATTACH 'catalog.duckdb' AS cat", "SELECT 1; DROP VIEW ego",
    "EXPLAIN ANALYZE DELETE FROM runs", "CREATE TABLE t AS SELECT 1", "SET threads = 1",
    "SELECT * FROM read_csv('/etc/passwd')",
])
def test_sql_refuses_to_write(indexed_home: Home, statement: str, capsys) -> None:
    code = main(["sql", statement, "--home", str(indexed_home.root)])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("drivelog sql: error: ")
    with open_store(indexed_home) as store:
        assert store.sql("SELECT count(*) FROM episodes").column(0)[0].as_py() == 4


@pytest.fixture(scope="module")
def indexed_home(tmp_path_factory: pytest.TempPathFactory, recordings) -> Home:
    home = _home(tmp_path_factory.mktemp("indexed"), recordings, "a", "b")
    assert index_runs(home).exit_code == 0
    return home


def test_sql_formats_and_unknown_view(indexed_home: Home, tmp_path: Path, capsys) -> None:
    home = ["--home", str(indexed_home.root)]
    assert main(["sql", "SELECT * FROM nowhere", *home]) == 2
    assert capsys.readouterr().err.strip() == ("drivelog sql: error: no view named nowhere; views are: "
                                               + ", ".join(VIEWS))
    query = "SELECT run_id, episode, outcome, min_ttc_s FROM episodes ORDER BY run_id, episode"
    assert main(["sql", query, *home]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["run_id", "episode", "outcome", "min_ttc_s"] and table[-1] == "(4 rows)"
    assert main(["sql", query, "--format", "json", *home]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["episode"] for r in rows] == [0, 1, 0, 1]
    assert main(["sql", query, "--format", "csv", *home]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "run_id,episode,outcome,min_ttc_s"
    out = tmp_path / "ep.parquet"
    assert main(["sql", query, "--out", str(out), *home]) == 0
    assert pq.read_table(out).num_rows == 4
    assert main(["sql", query, "--format", "parquet", *home]) == 2
    assert "--out" in capsys.readouterr().err


def test_runs_and_episodes_commands(indexed_home: Home, capsys) -> None:
    home = ["--home", str(indexed_home.root)]
    assert main(["runs", *home]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:3] == ["run_id", "scenario", "driver"] and len(out) == 5
    assert main(["episodes", "--run", "run-b", *home]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "(2 rows)" and all(line.startswith("run-b") for line in lines[2:-1])
    assert main(["episodes", "--where", "steps < 0", *home]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "(0 rows)"
    assert main(["episodes", "--run", "nope", *home]) == 2
    assert "no indexed run 'nope'" in capsys.readouterr().err
    assert main(["episodes", "--where", "1=1; DROP VIEW runs", *home]) == 2


def test_python_api_views_relations_and_training_tables(indexed_home: Home, tmp_path: Path) -> None:
    home = Home(tmp_path / "copy")
    shutil.copytree(indexed_home.root, home.root)
    with open_store(home) as store:
        assert store.views == VIEWS
        assert store.table("train_iterations").num_rows == 0 and store.table("evaluations").num_rows == 0
        rel = store.relation("actors").filter("speed_mps > 5").aggregate("count(*) AS n")
        fast = rel.fetchall()[0][0]
        assert fast == store.sql("SELECT count(*) FROM actors WHERE speed_mps > 5").column(0)[0].as_py() > 0
        assert isinstance(store.sql("SELECT * FROM runs"), pa.Table)
    folder = home.tables / "train_iterations"
    folder.mkdir()
    pq.write_table(pa.table({"train_run": ["t1"], "iteration": [0], "reward_mean": [1.5]}),
                   folder / "t1.parquet")
    pq.write_table(pa.table({"train_run": ["t2"], "iteration": [0], "entropy": [0.7]}), folder / "t2.parquet")
    with open_store(home) as store:
        table = store.sql("SELECT train_run, reward_mean, entropy FROM train_iterations ORDER BY 1")
    rows = table.to_pylist()
    assert rows == [{"train_run": "t1", "reward_mean": 1.5, "entropy": None},
                    {"train_run": "t2", "reward_mean": None, "entropy": 0.7}]


def test_queries_work_while_another_process_indexes(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "a", "b", "c")
    index_runs(home)
    query = "SELECT (SELECT count(*) FROM episodes), (SELECT count(*) FROM actors)"
    with open_store(home) as store:
        expected = store.sql(query).to_pylist()
    script = ("import sys\nfrom pathlib import Path\nfrom drivelog.store.home import Home\n"
              "from drivelog.store.indexer import IndexConfig, index_runs\nprint('ready', flush=True)\n"
              "for _ in range(6):\n"
              "    index_runs(Home(Path(sys.argv[1])),\n"
              "               config=IndexConfig(force=True, commit_interval_s=0))\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(home.root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    seen, cli_runs = [], 0
    while proc.poll() is None or len(seen) < 3:  # how many land during the indexing depends on the load
        with open_store(home) as store:
            seen.append(store.sql(query).to_pylist())
        if cli_runs < 2:
            cli = run_cli("sql", query, "--format", "json", "--home", str(home.root))
            assert cli.returncode == 0, cli.stderr
            cli_runs += 1
    assert proc.wait() == 0
    assert all(s == expected for s in seen)  # every generation whole, never half


def test_a_reader_on_a_collected_generation_reopens_on_the_newest(tmp_path: Path, recordings) -> None:
    home = _home(tmp_path, recordings, "b")
    index_runs(home)
    with open_store(home) as store:
        first = store.generation
        shutil.copy2(recordings["a"].path, home.runs)
        index_runs(home)
        index_runs(home, config=IndexConfig(force=True))
        index_runs(home, config=IndexConfig(force=True))  # the first generation's files are gone now
        assert not (home.tables / f"_catalog/runs-{first:08d}.parquet").exists()
        runs = store.sql("SELECT list(run_id ORDER BY run_id) FROM runs").column(0)[0].as_py()
        assert runs == ["run-a", "run-b"] and store.generation > first


def test_sql_works_while_the_catalog_file_is_locked(indexed_home: Home) -> None:
    from drivelog.store.catalog import CatalogWriter

    with CatalogWriter(indexed_home.catalog):  # this process holds DuckDB's write lock on catalog.duckdb
        cli = run_cli("sql", "SELECT count(*) AS n FROM episodes", "--format", "json",
                      "--home", str(indexed_home.root))
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout) == {"n": 4}


def test_index_cli_lines_and_demo_hook(tmp_path: Path, recordings) -> None:
    from drivelog.commands.index import demo_index_and_query

    home = _home(tmp_path, recordings, "a")
    cli = run_cli("index", "--home", str(home.root))
    assert cli.returncode == 0, cli.stderr
    first = cli.stdout.splitlines()[0]
    assert first.startswith(f"indexed    {home.run_file('run-a')}  run run-a: 2 episode(s)")
    shutil.copy2(recordings["b"].path, home.runs)
    lines = demo_index_and_query(home, "run-b")
    assert lines[0].startswith("2. indexed 2 recording(s): 2 new episode(s)")
    assert "WHERE run_id = 'run-b'" in lines[1]
    assert any(line.strip().startswith("episode") and "outcome" in line for line in lines)
    assert any(line.strip() == "(2 rows)" for line in lines)  # run-b's two episodes, not run-a's as well


def test_nothing_indexed_yet_and_missing_home(tmp_path: Path, capsys) -> None:
    empty = Home(tmp_path / "empty")
    empty.runs.mkdir(parents=True)
    with open_store(empty) as store:
        assert not store.indexed
        assert {v: store.table(v).num_rows for v in VIEWS} == dict.fromkeys(VIEWS, 0)
    assert main(["sql", "SELECT 1 AS x", "--home", str(tmp_path / "missing")]) == 2
    assert "no data home" in capsys.readouterr().err
    assert main(["index", "--home", str(tmp_path / "missing")]) == 2


def test_another_index_of_the_same_home_waits(tmp_path: Path) -> None:
    from drivelog.errors import StoreError

    home = Home(tmp_path / "h")
    home.runs.mkdir(parents=True)
    script = ("import sys, time\nfrom pathlib import Path\nfrom drivelog.store.home import Home\n"
              "from drivelog.store.home import index_lock\n"
              "with index_lock(Home(Path(sys.argv[1])), 5):\n"
              "    print('held', flush=True)\n    sys.stdin.readline()\n")  # holds it until told to go
    proc = subprocess.Popen([sys.executable, "-c", script, str(home.root)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env={**os.environ})
    assert proc.stdout is not None and proc.stdin is not None and proc.stdout.readline().strip() == "held"
    with pytest.raises(StoreError, match="another drivelog index"):  # it gave up: the lock was still held
        index_runs(home, config=IndexConfig(lock_timeout_s=0.3))
    proc.stdin.write("go\n")
    proc.stdin.close()
    proc.wait()


def test_every_view_has_its_columns_before_any_data(indexed_home: Home, tmp_path: Path, capsys) -> None:
    """Issue 33: before the first eval the ``evaluations`` view had four stand-in columns, so
    ``SELECT eval_id FROM evaluations`` failed in a fresh home. Every view of an empty store now has the columns
    its writer writes: the indexer's (compared with an indexed home) and train's (their schemas)."""
    from drivelog.train.evaluation.evaluate import SCHEMA as EVALUATIONS
    from drivelog.train.offline.checker import SCHEMA as DATASET_CHECKS
    from drivelog.train.offline.lineage import SCHEMA as TRAIN_ITERATIONS

    fresh = Home(tmp_path / "fresh")
    fresh.root.mkdir()
    written = {"evaluations": EVALUATIONS, "train_iterations": TRAIN_ITERATIONS, "dataset_checks": DATASET_CHECKS}
    with open_store(fresh) as empty, open_store(indexed_home) as full:
        for view in VIEWS:
            table = empty.table(view)
            assert table.num_rows == 0
            if view in written:
                assert table.schema.names == written[view].names, view
                assert [f.type for f in table.schema] == [f.type for f in written[view]], view
            else:
                assert table.schema.names == full.table(view).schema.names, view
    assert main(["sql", "SELECT eval_id, split_part(train_run, '-', 1) FROM evaluations", "--home", str(fresh.root)]) == 0
    assert "(0 rows)" in capsys.readouterr().out
