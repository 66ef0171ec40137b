"""``drivelog sql`` streams: every format, to stdout and to --out, holds a batch of rows, not the result.

The memory cases run the CLI in a subprocess and measure how far its peak RSS (``VmHWM``, reset after a warm-up
query through ``/proc/self/clear_refs``) rises over its RSS then, against a bound that the same query fully
materialised (``Store.sql`` and its rows as Python values, what ``sql`` did before) passes: checked in the same
way, so the bound means something.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivelog.cli import main
from drivelog.commands import sql

WIDE_ROWS = 300_000
WIDE = f"SELECT i, repeat('x', 2000) AS s FROM range({WIDE_ROWS}) t(i)"  # ~600 MB of strings
NARROW_ROWS = 1_000_000
NARROW = f"SELECT * FROM range({NARROW_ROWS})"  # 8 MB of Arrow, ~100 MB as Python rows
BOUNDS_MB = {WIDE: 320, NARROW: 60}  # DuckDB's own buffers: ~130 MB for the wide rows, ~10 MB for the narrow

CHILD = """
import json, sys
from drivelog.cli import main

home, mode, *argv = sys.argv[1:]
def status_mb(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":")) / 1024  # kB
main(["sql", "SELECT 42 AS warm", "--out", home + "/warm.csv", "--overwrite", "--home", home])  # imports, DuckDB
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # the peak (VmHWM) starts again from here: what the warm-up reached does not hide the query's
before = status_mb("VmRSS")
if mode == "cli":
    code = main(argv)
else:  # the fully materialised result, for comparison
    from drivelog.commands._values import rows
    from drivelog.store.query import open_store
    with open_store(home) as store:
        code = 0 if len(rows(store.sql(argv[1]))) else 1
print(json.dumps({"code": code, "rise_mb": status_mb("VmHWM") - before}), file=sys.stderr)
"""

def _rise_mb(home: Path, mode: str, *argv: str) -> float:
    done = subprocess.run([sys.executable, "-c", CHILD, str(home), mode, *argv], capture_output=True, text=True,
                          timeout=300)
    report = json.loads(done.stderr.strip().splitlines()[-1])
    assert done.returncode == 0 and report["code"] == 0, done.stderr[-2000:]
    return float(report["rise_mb"])


@pytest.mark.slow
@pytest.mark.parametrize(("query", "name"), [(WIDE, "out.parquet"), (NARROW, "out.csv")])
def test_sql_out_writes_every_row_in_bounded_memory(tmp_path: Path, query: str, name: str) -> None:
    out = tmp_path / name
    materialised = _rise_mb(tmp_path, "materialise", "sql", query)
    streamed = _rise_mb(tmp_path, "cli", "sql", query, "--out", str(out), "--home", str(tmp_path))
    assert streamed < BOUNDS_MB[query] < materialised, (streamed, materialised)
    if out.suffix == ".parquet":
        assert pq.read_table(out, columns=["i"]).column("i").to_pylist() == list(range(WIDE_ROWS))
    else:
        with open(out) as f:
            assert next(f) == "range\n"
            assert sum(1 for k, line in enumerate(f) if line == f"{k}\n") == NARROW_ROWS


class _Pulled:
    """A reader of ``batches`` batches of ``rows`` rows that records, at every write to ``stream``, how many
    batches had been pulled: a writer that streams writes batch k's rows before it pulls batch k + 2."""

    def __init__(self, batches: int, rows: int, stream: io.StringIO) -> None:
        self.schema = pa.schema([("i", pa.int64())])
        self.batches, self.rows, self.pulled, self.seen = batches, rows, 0, []
        write = stream.write

        def recording_write(s: str) -> int:
            self.seen.append(self.pulled)
            return write(s)

        stream.write = recording_write  # type: ignore[method-assign]

    def __iter__(self) -> Iterator[pa.RecordBatch]:
        for k in range(self.batches):
            self.pulled += 1
            yield pa.record_batch([pa.array(range(k * self.rows, (k + 1) * self.rows), pa.int64())], self.schema)


@pytest.mark.parametrize(("fmt", "max_rows"), [("csv", 0), ("json", 0), ("table", 0), ("table", 5)])
def test_every_text_format_writes_batch_by_batch(fmt: str, max_rows: int) -> None:
    stream = io.StringIO()
    reader = _Pulled(4, 10, stream)
    assert sql._write(reader, fmt, stream, max_rows) == 40
    lines = stream.getvalue().splitlines()
    if fmt == "table":  # every cell's width is known only at the end: the cells wait in a file, not in memory
        assert lines[-1] == ("(40 rows)" if not max_rows else "(40 rows) (showing 5; --max-rows 0 shows all)")
        assert [int(v) for v in lines[2:-1]] == list(range(max_rows or 40))
        return
    assert len(lines) == 40 + (fmt == "csv")
    assert max(reader.seen[:2]) <= 2 and reader.seen[-1] == 4  # the first rows went out before the last batch


def test_stdout_table_counts_all_rows_and_shows_max_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sql", "SELECT * FROM range(200000)", "--max-rows", "3", "--home", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2:5] == ["    0", "    1", "    2"] and lines[-1] == "(200000 rows) (showing 3; --max-rows 0 shows all)"


def test_an_error_while_rows_stream_is_one_line_and_leaves_no_file(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    late = "SELECT CASE WHEN i > 150000 THEN ('x' || i)::INT ELSE i END AS v FROM range(200000) t(i)"
    for name in ("late.csv", "late.parquet"):
        assert main(["sql", late, "--out", str(tmp_path / name), "--home", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Could not convert string 'x150001'" in err[0], err
    assert list(tmp_path.iterdir()) == []
