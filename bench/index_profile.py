"""Where ``index_runs`` (one process) spends its CPU time, stage by stage, on the benchmark's recordings.

Each stage's functions are wrapped with a ``time.process_time`` clock (exclusive of the other wrapped stages
they call), so the figures are CPU seconds of this process, which other jobs on the machine change little;
the wrappers add a few percent. ``--pure`` indexes with the pure-Python path (``IndexConfig(compiled=False)``).

    python bench/index_profile.py                     # the full store of bench/index.py (record it there first)
    python bench/index_profile.py --pure              # the same through the pure-Python path
    python bench/index_profile.py path/to/run.mcap    # any files
    python bench/index_profile.py --quick             # CI: records one tiny run and profiles it

The last line is JSON (stage CPU seconds).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from drivelog.store import actor_columns, builder, columns, indexer, mcap_scan, tables
from drivelog.store.home import Home

STAGES: list[tuple[Any, str, str]] = [
    (indexer, "_sha256", "sha256"),
    (mcap_scan, "_decompress", "zstd decompression"),
    (mcap_scan.zlib, "crc32", "chunk crc32"),
    (mcap_scan, "_chunk_records", "scan (record walk)"),
    (columns.EgoColumns, "add", "ego decode"),
    (columns.EgoColumns, "add_chunk", "ego decode"),
    (columns.EgoColumns, "take", "ego decode"),
    (actor_columns.ActorColumns, "add", "actors decode"),
    (actor_columns.ActorColumns, "add_chunk", "actors decode"),
    (actor_columns.ActorColumns, "take", "actors decode"),
    (columns.TlsColumns, "add", "tls decode"),
    (columns.TlsColumns, "add_chunk", "tls decode"),
    (columns.TlsColumns, "take", "tls decode"),
    (columns.EventColumns, "add", "events decode"),
    (columns.EventColumns, "take", "events decode"),
    *[(tables.PartWriter, name, "Parquet parts") for name in ("write", "_drain", "finish", "rewrite", "commit")],
    (builder.RunBuilder, "_episode_row", "episode metrics"),
    (builder, "_by_episode", "episode metrics"),
    *[(builder.RunBuilder, name, "builder (feed, batches, scan generator)")
      for name in ("feed", "_feed_chunk", "_feed_span", "_flush")],
    *[(indexer._State, name, "catalog (load, commit, publish, collect)") for name in ("load", "commit", "collect")],
    (indexer, "RunFile", "open file (summary, metadata)"),
]
"""(owner, attribute, stage): the functions timed. The Python scan is a generator, so its time counts where
it is consumed (the builder's feed)."""


def wrap_stages(spent: dict[str, float]) -> None:
    """Wrap every function of :data:`STAGES` that exists so that its exclusive CPU time adds to ``spent``."""
    stack: list[list[float]] = []

    def clocked(f: Any, stage: str) -> Any:
        @functools.wraps(f)
        def run(*args: Any, **kwargs: Any) -> Any:
            started = time.process_time()
            stack.append([0.0])
            try:
                return f(*args, **kwargs)
            finally:
                inner, elapsed = stack.pop()[0], time.process_time() - started
                spent[stage] = spent.get(stage, 0.0) + elapsed - inner
                if stack:
                    stack[-1][0] += elapsed
        return run

    for owner, name, stage in STAGES:
        f = getattr(owner, name, None)
        if f is not None:
            setattr(owner, name, clocked(f, stage))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="*", type=Path, help="run files (default: bench/index.py's full store)")
    parser.add_argument("--pure", action="store_true", help="the pure-Python path (IndexConfig(compiled=False))")
    parser.add_argument("--quick", action="store_true", help="CI: record one tiny run and profile that")
    args = parser.parse_args()
    default = Path(os.path.expanduser("~/.cache/drivelog/bench-index/full/runs"))
    scratch = Path(tempfile.mkdtemp(prefix="drivelog-bench-profile-rec-"))
    try:
        files = [tiny_run(scratch)] if args.quick else (args.files or sorted(default.glob("*.mcap")))
        if not files:
            parser.error(f"no files: record them with python bench/index.py --record-only, or name some ({default})")
        profile(files, pure=args.pure, quick=args.quick)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def tiny_run(root: Path) -> Path:
    """One urban run of 2 episodes x 40 ticks (SUMO's driver) in ``root``: --quick's input."""
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.session import SessionConfig

    config = RunConfig(scenario="urban", driver="idm", seed=3, episodes=2, session=SessionConfig(max_steps=40))
    summary = Recorder(Home(root), config, make_driver("idm")).record()
    assert summary.path is not None
    return summary.path


def profile(files: list[Path], *, pure: bool, quick: bool) -> None:
    if not files:
        raise SystemExit("no files")
    spent: dict[str, float] = {}
    wrap_stages(spent)
    root = Path(tempfile.mkdtemp(prefix="drivelog-bench-profile-"))
    try:
        started = time.process_time()
        report = indexer.index_runs(Home(root), files, indexer.IndexConfig(compiled=not pure))
        total = time.process_time() - started
    finally:
        shutil.rmtree(root, ignore_errors=True)
    n = report.actor_states
    print(f"index_runs ({'pure Python' if pure else 'compiled chunk walk when built'}): {total:.3f} CPU s for "
          f"{n:,} actor states in {len(files)} files = {n / total:,.0f} actor-states per CPU second")
    rest = ("other (indexer loop, imports, gc)", total - sum(spent.values()))
    for stage, seconds in [*sorted(spent.items(), key=lambda kv: -kv[1]), rest]:
        print(f"  {stage:42s} {seconds:6.3f} s {100 * seconds / total:5.1f}%")
    print(json.dumps({"bench": "index_profile", "quick": quick, "pure": pure, "files": len(files),
                      "actor_states": n, "cpu_s": round(total, 4),
                      "actor_states_per_cpu_s": round(n / total) if total > 0 else None,
                      "stages_cpu_s": {k: round(v, 4) for k, v in sorted(spent.items())}}))


if __name__ == "__main__":
    main()
