"""``drivelog index``: MCAP recordings -> Parquet tables and the DuckDB catalog (incremental, idempotent)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Self

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import Range

DEMO_QUERY = ("SELECT episode, outcome, steps, min_ttc_s, ttc_class, emergency_brakes, "
              "round(mean_abs_jerk_mps3, 2) AS mean_abs_jerk, round(reward_sum, 1) AS reward "
              "FROM episodes WHERE run_id = '{run_id}' ORDER BY episode")
"""The demo's first query: the episodes of the run the demo just recorded (a run id: letters, digits, '.', '_',
'-'), not every run a home the demo ran in before holds."""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("index", help="index recordings into Parquet tables and the DuckDB catalog",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="*", type=Path,
                   help="run files or folders of them (default: every recording in the data home's runs/)")
    p.add_argument("--force", action="store_true", help="re-read every file, even unchanged ones")
    p.add_argument("--jobs", type=Range(1, 64), default=1,
                   help="worker processes reading files in parallel (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no per-file lines")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Index recordings: Parquet tables ego, actors, tls, events and catalog rows runs, episodes, files.

    Only new or changed files are read; indexing twice changes nothing. A truncated recording (a crashed
    recorder) keeps its complete episodes and is marked incomplete. Queries keep working while it runs.

    examples:
      drivelog index
      drivelog index drivelog-data/runs/urban-idm-s7-....mcap
      drivelog index --force --home /tmp/dl
      drivelog index --jobs 2
    Exit code 0 when every file was indexed or unchanged, 1 when one was incomplete (its complete episodes
    are indexed), a duplicate of an indexed run or a run the store cannot hold (a value past its column's
    range; the other files are indexed), 2 when one is not a drivelog recording.
    """
    from drivelog.errors import ConfigError, NotFoundError
    from drivelog.store.home import Home
    from drivelog.store.indexer import FileStatus, IndexConfig, find_files, index_runs

    if args.jobs < 1:
        raise ConfigError("jobs must be at least 1", flag="--jobs")
    home = Home(resolve_home(args.home))
    if not args.paths and not home.root.is_dir():
        raise NotFoundError(f"no data home at {home.root} (record a run first, or pass files)", flag="--home")
    files = find_files(home, args.paths or None)
    if not files:
        if args.paths:  # the user named what to index, and none of it is a recording
            raise NotFoundError(f"no recordings (*.mcap) in {' '.join(map(str, args.paths))}")
        print(f"nothing to index: no recordings in {home.runs}")
        return 0
    with _Progress(files, args.quiet) as bar:
        report = index_runs(home, files, IndexConfig(force=args.force, jobs=args.jobs), on_file=bar.on_file)
    rate = report.actor_states / report.wall_s if report.wall_s else 0.0
    counts = ", ".join(f"{report.count(s)} {s}" for s in FileStatus if report.count(s))
    print(f"{len(report.results)} file(s): {counts}; store generation {report.generation} in {home.tables}")
    if report.actor_states:
        print(f"{report.actor_states:,} actor states in {report.wall_s:.2f} s ({rate:,.0f} actor states/s)",
              file=sys.stderr)
    return report.exit_code


def file_line(result: Any) -> str:
    """One line per file: what happened and how much."""
    from drivelog.store.indexer import FileStatus

    if result.status in (FileStatus.INDEXED, FileStatus.INCOMPLETE):
        return (f"{result.status:<10} {result.path}  run {result.run_id}: {result.episodes} episode(s), "
                f"{result.ticks:,} ticks, {result.actor_states:,} actor states ({result.wall_s:.2f} s)")
    return f"{result.status:<10} {result.path}" + (f"  run {result.run_id}" if result.run_id else "")


class _Progress:
    """A tqdm bar on stderr counting bytes of the files; per-file lines on stdout, warnings on stderr."""

    def __init__(self, files: list[Path], quiet: bool) -> None:
        self.quiet = quiet
        self.total = sum(p.stat().st_size for p in files if p.is_file())
        self.bar: Any = None

    def __enter__(self) -> Self:
        if not self.quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc="index", unit="B", unit_scale=True, file=sys.stderr,
                            dynamic_ncols=True, disable=None)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def on_file(self, result: Any) -> None:
        if self.bar is not None:
            self.bar.update(result.size_bytes)
        if result.message:
            from drivelog.store.indexer import FileStatus

            kind = "error" if result.status == FileStatus.FAILED else "warning"
            where = "" if str(result.path) in result.message else f"{result.path}: "
            self._write(f"drivelog index: {kind}: {where}{result.message}", sys.stderr)
        if not self.quiet:
            self._write(file_line(result), sys.stdout)

    def _write(self, text: str, stream: Any) -> None:
        if self.bar is not None and not self.bar.disable:
            self.bar.write(text, file=stream)
        else:
            print(text, file=stream)


def demo_index_and_query(home: Any, run_id: str) -> list[str]:
    """For ``drivelog demo``: index the home's recordings, then one SQL answer about run ``run_id``; returns
    the lines to print."""
    from drivelog.commands.sql import render_table
    from drivelog.store.indexer import index_runs
    from drivelog.store.query import open_store

    report = index_runs(home)
    episodes = sum(r.episodes for r in report.results)
    lines = [(f"2. indexed {len(report.results)} recording(s): {episodes} new episode(s), "
              f"{report.actor_states:,} actor states -> {home.tables} (catalog {home.catalog})")]
    query = DEMO_QUERY.format(run_id=run_id)
    with open_store(home) as store:
        table = store.sql(query)
    lines.append(f"   SQL: {query}")
    lines += [f"   {line}" for line in render_table(table, max_rows=20)]
    lines.append(f'   ask your own: drivelog sql "SELECT outcome, count(*) FROM episodes GROUP BY 1" '
                 f"--home {home.root}")
    return lines
