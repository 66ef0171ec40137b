"""``drivelog sql``: one read-only SQL statement over the store's views, as a table, CSV, JSON or Parquet.

Also the output helpers that ``drivelog runs`` and ``drivelog episodes`` share.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from drivelog.cli import add_home, resolve_home
from drivelog.commands._values import cell, json_line, text
from drivelog.commands._values import rows as values_of
from drivelog.errors import UsageError

if TYPE_CHECKING:
    from drivelog.store.output import OutFile

__all__ = ["add_output", "cell", "emit", "out_target", "output_format", "register", "render_table", "run"]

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
    p.add_argument("--out", type=Path, default=None,
                   help="write the result to this file instead of stdout (never into the data home's own files)")
    p.add_argument("--overwrite", action="store_true", help="replace the --out file when it exists (default: refuse)")
    p.add_argument("--max-rows", type=int, default=100, help="rows a table shows (default 100; 0: all)")


def run(args: argparse.Namespace) -> int:
    """Run one read-only statement (SELECT, WITH, EXPLAIN, DESCRIBE, SHOW, SUMMARIZE) over the store.

    Views: runs, episodes, files, ego, actors, tls, events, train_iterations, evaluations (docs/store.md).
    DuckDB's sandbox lets a statement read only the store's files under the home's tables/ (no read_csv of
    other files, COPY, ATTACH, INSTALL or SET): anything else is refused with exit code 2.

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
    home = Home(resolve_home(args.home))
    out = out_target(args, home)
    with open_store(home) as store:
        table = store.sql(query)
    emit(table, fmt, out, args.max_rows)
    return 0


def out_target(args: argparse.Namespace, home: Any) -> OutFile | None:
    """``--out`` checked before the query runs (``drivelog.store.output``), or None for stdout."""
    from drivelog.store.output import out_file

    return None if args.out is None else out_file(args.out, home=home, overwrite=args.overwrite)


def output_format(args: argparse.Namespace) -> str:
    """The output format: ``--format``, else the ``--out`` suffix, else a table; checks parquet has --out."""
    fmt = args.format or (_SUFFIXES.get(args.out.suffix.lower(), "table") if args.out else "table")
    if fmt == "parquet" and args.out is None:
        raise UsageError("--format parquet writes a file: give --out FILE.parquet", flag="--out")
    if args.max_rows < 0:
        raise UsageError("max rows must be 0 (all) or more", flag="--max-rows")
    return fmt


def emit(table: Any, fmt: str, out: OutFile | None, max_rows: int = 100) -> None:
    """Write an Arrow table in ``fmt`` to ``out`` (or stdout). A file is written whole under a temporary name and
    then published (``OutFile.writing``): an interrupted or failed write never leaves half a file at ``out``."""
    from drivelog.store.tables import write_table

    if out is None:
        _write(table, fmt, sys.stdout, max_rows)
        return
    with out.writing() as tmp:
        if fmt == "parquet":
            write_table(table, tmp)
        else:
            with open(tmp, "w", newline="", encoding="utf-8") as stream:
                _write(table, fmt, stream, 0)
    print(f"{table.num_rows} rows -> {out.given}", file=sys.stderr)


def _write(table: Any, fmt: str, stream: TextIO, max_rows: int) -> None:
    if fmt == "csv":
        _csv(table, stream)
    elif fmt == "json":
        names = table.column_names
        stream.writelines(json_line(names, row) + "\n" for row in values_of(table))
    else:
        stream.writelines(line + "\n" for line in render_table(table, max_rows=max_rows))


def _csv(table: Any, stream: TextIO) -> None:
    """RFC 4180 fields, lines ending in ``\\n``; NULL is an empty field, nested values JSON."""
    import csv

    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(table.column_names)
    writer.writerows([text(v) for v in row] for row in values_of(table))


def render_table(table: Any, *, max_rows: int = 100, max_width: int = 40) -> list[str]:
    """An aligned text table: numbers right-aligned, wide cells cut with an ellipsis, a row count footer."""
    names = table.column_names
    rows = [[cell(v) for v in row] for row in values_of(table, max_rows)]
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
