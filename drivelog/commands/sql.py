"""``drivelog sql``: one read-only SQL statement over the store's views, as a table, CSV, JSON or Parquet.

Also the output helpers that ``drivelog runs`` and ``drivelog episodes`` share.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
from pathlib import Path
from typing import Any, TextIO

from drivelog.cli import add_home, resolve_home
from drivelog.errors import UsageError

FORMATS = ("table", "csv", "json", "parquet")
_SUFFIXES = {".csv": "csv", ".json": "json", ".jsonl": "json", ".ndjson": "json", ".parquet": "parquet",
             ".txt": "table"}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sql", help="run one read-only SQL statement over the indexed runs",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("query", help='the statement, e.g. "SELECT outcome, count(*) FROM episodes GROUP BY 1"; '
                                 "- reads it from stdin")
    add_output(p)
    add_home(p)
    p.set_defaults(func=run)


def add_output(p: argparse.ArgumentParser) -> None:
    """``--format``, ``--out`` and ``--max-rows``, shared by sql, runs and episodes."""
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="table (default), csv, json (one object per line) or parquet (needs --out); "
                        "default from the --out suffix")
    p.add_argument("--out", type=Path, default=None, help="write the result to this file instead of stdout")
    p.add_argument("--max-rows", type=int, default=100, help="rows a table shows (default 100; 0: all)")


def run(args: argparse.Namespace) -> int:
    """Run one read-only statement (SELECT, WITH, EXPLAIN, DESCRIBE, SHOW, SUMMARIZE) over the store.

    Views: runs, episodes, files, ego, actors, tls, events, train_iterations, evaluations (docs/store.md).

    examples:
      drivelog sql "SELECT outcome, count(*) AS n, avg(min_ttc_s) FROM episodes GROUP BY outcome"
      drivelog sql "SHOW TABLES"
      drivelog sql "DESCRIBE episodes"
      drivelog sql "SELECT run_id, episode, max(abs(jerk_mps3)) FROM ego GROUP BY ALL" --format csv
      drivelog sql "SELECT * FROM actors WHERE speed_mps > 12" --out fast.parquet
    """
    from drivelog.store.home import Home
    from drivelog.store.query import open_store

    query = sys.stdin.read() if args.query == "-" else args.query
    fmt = output_format(args)
    with open_store(Home(resolve_home(args.home))) as store:
        table = store.sql(query)
    emit(table, fmt, args.out, args.max_rows)
    return 0


def output_format(args: argparse.Namespace) -> str:
    """The output format: ``--format``, else the ``--out`` suffix, else a table; checks parquet has --out."""
    fmt = args.format or (_SUFFIXES.get(args.out.suffix.lower(), "table") if args.out else "table")
    if fmt == "parquet" and args.out is None:
        raise UsageError("--format parquet writes a file: give --out FILE.parquet", flag="--out")
    if args.max_rows < 0:
        raise UsageError("max rows must be 0 (all) or more", flag="--max-rows")
    return fmt


def emit(table: Any, fmt: str, out: Path | None, max_rows: int = 100) -> None:
    """Write an Arrow table in ``fmt`` to ``out`` (or stdout)."""
    if fmt == "parquet":
        assert out is not None
        from drivelog.store.tables import write_table

        write_table(table, out)
        print(f"{table.num_rows} rows -> {out}", file=sys.stderr)
        return
    if out is None:
        _write(table, fmt, sys.stdout, max_rows)
        return
    try:
        with open(out, "w", newline="") as stream:
            _write(table, fmt, stream, 0)
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror}", flag="--out") from exc
    print(f"{table.num_rows} rows -> {out}", file=sys.stderr)


def _write(table: Any, fmt: str, stream: TextIO, max_rows: int) -> None:
    if fmt == "csv":
        _csv(table, stream)
    elif fmt == "json":
        stream.writelines(json.dumps({k: _json_value(v) for k, v in row.items()}) + "\n"
                          for row in table.to_pylist())
    else:
        stream.writelines(line + "\n" for line in render_table(table, max_rows=max_rows))


def _csv(table: Any, stream: TextIO) -> None:
    import csv

    writer = csv.writer(stream)
    writer.writerow(table.column_names)
    for row in table.to_pylist():
        writer.writerow(["" if v is None else json.dumps(v) if isinstance(v, list | dict) else v
                         for v in row.values()])


def _json_value(value: Any) -> Any:
    """JSON-safe: non-finite floats become null, times ISO strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dt.datetime | dt.date | dt.timedelta):
        return str(value)
    if isinstance(value, list):
        return [_json_value(v) for v in value]
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, bytes):
        return value.hex()
    return value


def cell(value: Any) -> str:
    """One value as table text: floats to 4 decimals (trailing zeros dropped), times to the second."""
    if value is None:
        return "NULL"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "inf" if value > 0 else "-inf" if value < 0 else "nan"
        if value != 0 and (abs(value) >= 1e9 or abs(value) < 1e-4):
            return f"{value:.4g}"
        text = f"{value:.4f}".rstrip("0").rstrip(".")
        return "0" if text == "-0" else text
    if isinstance(value, dt.datetime):
        return value.replace(microsecond=0).isoformat(sep=" ")
    if isinstance(value, list):
        return "[" + ", ".join(cell(v) for v in value) + "]"
    return str(value)


def render_table(table: Any, *, max_rows: int = 100, max_width: int = 40) -> list[str]:
    """An aligned text table: numbers right-aligned, wide cells cut with an ellipsis, a row count footer."""
    names = table.column_names
    shown = table.slice(0, max_rows) if max_rows else table
    rows = [[cell(v) for v in row.values()] for row in shown.to_pylist()]
    numeric = [_is_numeric(f.type) for f in table.schema]
    rows = [[c if len(c) <= max_width else c[:max_width - 1] + "…" for c in row] for row in rows]
    widths = [max([len(n)] + [len(r[i]) for r in rows]) for i, n in enumerate(names)]

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if num else c.ljust(w)
                         for c, w, num in zip(cells, widths, numeric)).rstrip()

    out = [line(names), "  ".join("-" * w for w in widths)] + [line(r) for r in rows]
    more = f" (showing {len(rows)}; --max-rows 0 shows all)" if len(rows) < table.num_rows else ""
    out.append(f"({table.num_rows} row{'s' if table.num_rows != 1 else ''}){more}")
    return out


def _is_numeric(kind: Any) -> bool:
    import pyarrow as pa

    return bool(pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind))
