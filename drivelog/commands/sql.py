"""``drivelog sql``: one read-only SQL statement over the store's views, as a table, CSV, JSON or Parquet.

Also the output helpers that ``drivelog runs`` and ``drivelog episodes`` share.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import MAX_ROWS
from drivelog.commands._values import cell, json_line, text
from drivelog.commands._values import rows as values_of
from drivelog.errors import UsageError

if TYPE_CHECKING:
    from drivelog.store.output import OutFile

__all__ = ["add_output", "cell", "emit", "out_target", "output_format", "register", "render_table", "run"]

FORMATS = ("table", "csv", "json", "parquet")
ROWS_PER_CHUNK = 4_096
"""Rows turned into Python values at a time while writing text (bounded memory for any result)."""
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
    p.add_argument("--max-rows", type=MAX_ROWS, default=100, help="rows a table shows (default 100; 0: all)")


def run(args: argparse.Namespace) -> int:
    """Run one read-only statement (SELECT, WITH, EXPLAIN, DESCRIBE, SHOW, SUMMARIZE) over the store.

    Views: runs, episodes, files, ego, actors, tls, events, train_iterations, evaluations, dataset_checks
    (docs/store.md).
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
        emit(store.stream(query), fmt, out, args.max_rows)  # batch by batch: memory holds one, not all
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


def emit(result: Any, fmt: str, out: OutFile | None, max_rows: int = 100) -> None:
    """Write a result (an Arrow table, or a record batch reader, written batch by batch as it is read) in
    ``fmt`` to ``out`` (or stdout). A file is written under a temporary name and then published
    (``OutFile.writing``): an interrupted or failed write never leaves half a file at ``out``."""
    from drivelog.store.tables import write_batches

    result = _reader(result)
    if out is None:
        _write(result, fmt, sys.stdout, max_rows)
        return
    with out.writing() as tmp:
        if fmt == "parquet":
            count = write_batches(result.schema, result, tmp)
        else:
            with open(tmp, "w", newline="", encoding="utf-8") as stream:
                count = _write(result, fmt, stream, 0)
    print(f"{count} rows -> {out.given}", file=sys.stderr)


def _reader(result: Any) -> Any:
    """``result`` as a record batch reader (a table's own batches)."""
    import pyarrow as pa

    if isinstance(result, pa.Table):
        return pa.RecordBatchReader.from_batches(result.schema, result.to_batches())
    return result


def _row_chunks(batches: Any) -> Iterator[list[list[Any]]]:
    """The rows of record batches as Python values, :data:`ROWS_PER_CHUNK` at a time (Python objects for a
    whole Arrow batch of a wide view would be hundreds of MB)."""
    for batch in batches:
        for start in range(0, batch.num_rows, ROWS_PER_CHUNK):
            yield values_of(batch.slice(start, ROWS_PER_CHUNK))


def _write(reader: Any, fmt: str, stream: TextIO, max_rows: int) -> int:
    """Write the reader's rows to ``stream`` as they are read; returns how many there were."""
    names = reader.schema.names
    if fmt == "csv":  # RFC 4180 fields, lines ending in \n; NULL is an empty field, nested values JSON
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(names)
        count = 0
        for chunk in _row_chunks(reader):
            writer.writerows([text(v) for v in row] for row in chunk)
            count += len(chunk)
        return count
    if fmt == "json":
        count = 0
        for chunk in _row_chunks(reader):
            stream.writelines(json_line(names, row) + "\n" for row in chunk)
            count += len(chunk)
        return count
    lines, count = _table_lines(reader, max_rows=max_rows)
    stream.writelines(line + "\n" for line in lines)
    return count


def render_table(table: Any, *, max_rows: int = 100, max_width: int = 40) -> list[str]:
    """An aligned text table: numbers right-aligned, wide cells cut with an ellipsis, a row count footer."""
    lines, _count = _table_lines(_reader(table), max_rows=max_rows, max_width=max_width)
    return list(lines)


def _table_lines(reader: Any, *, max_rows: int, max_width: int = 40) -> tuple[Iterator[str], int]:
    """:func:`render_table`'s lines, reading ``reader`` once and keeping only the rows shown: the first
    ``max_rows`` in memory, or with ``max_rows`` 0 every row's cells spooled to an unlinked temporary file
    (a column's width is known only after its last row); and the row count."""
    names = reader.schema.names
    numeric = [_is_numeric(f.type) for f in reader.schema]
    widths = [len(n) for n in names]
    kept: list[list[str]] = []
    spool = None if max_rows else tempfile.TemporaryFile("w+", encoding="utf-8")
    total = 0
    for batch in reader:
        shown = batch if spool is not None else batch.slice(0, max(0, max_rows - len(kept)))
        total += batch.num_rows
        for chunk in _row_chunks([shown]):
            for row in chunk:
                cells = [c if len(c) <= max_width else c[:max_width - 1] + "…" for c in map(cell, row)]
                widths = [max(w, len(c)) for w, c in zip(widths, cells)]
                if spool is None:
                    kept.append(cells)
                else:
                    spool.write(json.dumps(cells) + "\n")

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if num else c.ljust(w)
                         for c, w, num in zip(cells, widths, numeric)).rstrip()

    def lines() -> Iterator[str]:
        yield line(names)
        yield "  ".join("-" * w for w in widths)
        if spool is None:
            yield from (line(r) for r in kept)
        else:
            with spool:
                spool.seek(0)
                yield from (line(json.loads(r)) for r in spool)
        more = f" (showing {len(kept)}; --max-rows 0 shows all)" if spool is None and len(kept) < total else ""
        yield f"({total} row{'s' if total != 1 else ''}){more}"

    return lines(), total


def _is_numeric(kind: Any) -> bool:
    import pyarrow as pa

    return bool(pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind))
