"""``drivelog archive``: consume drivelog's Kafka topics into one MCAP file per run (ingest/archiver.py)."""

from __future__ import annotations

import argparse
import inspect
import logging
import signal
import sys
import threading
from typing import TYPE_CHECKING, Any

from drivelog.cli import add_home, resolve_home
from drivelog.commands._kafka_args import KAFKA_ENV, add_kafka_args, kafka_config

if TYPE_CHECKING:
    from drivelog.ingest.archiver import ArchivedRun, ArchiveStats


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "archive", help="archive Kafka topics into one MCAP file per run",
        description=inspect.cleandoc(run.__doc__ or ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_kafka_args(p, bootstrap_help=f"bootstrap servers (default ${KAFKA_ENV})")
    p.add_argument("--group", default=None, help="consumer group (default drivelog-archiver)")
    p.add_argument("--until-idle", type=float, default=None, metavar="SECONDS",
                   help="exit after this many seconds without a new message (default: run until Ctrl-C)")
    p.add_argument("--quiet", action="store_true", help="no progress counter")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """
    examples:
      drivelog archive --kafka 127.0.0.1:19092 --until-idle 10     # -> <home>/runs/<run>.mcap per run
      drivelog archive --kafka broker1:9092,broker2:9092 --group archive-eu --home /data/drivelog
      drivelog archive --kafka broker:9093 --kafka-config client.properties   # SASL/SSL settings
      DRIVELOG_KAFKA=127.0.0.1:19092 drivelog archive                         # until Ctrl-C or SIGTERM

    Consumes drivelog.ego, drivelog.actors, drivelog.tls, drivelog.events and drivelog.runmeta as consumer
    group --group (from the earliest offset the first time) and writes each run, once its run_end has arrived,
    to <home>/runs/<run_id>.mcap: the recorder's payload bytes in the recorder's order, with its metadata and
    attachments. Offsets are committed only after the messages are fsynced under <home>/archive, so a killed
    archiver resumes without loss or duplicates. Archivers of one group sharing one --home split the
    partitions. Messages without drivelog's headers or encoding are skipped and counted.
    """
    from drivelog.errors import UsageError
    from drivelog.ingest.archiver import DEFAULT_GROUP, Archiver, ArchiverConfig
    from drivelog.store.home import Home

    kafka = kafka_config(args, use_env=True)
    if kafka is None:
        raise UsageError(f"no bootstrap servers: pass --kafka HOST:PORT or set ${KAFKA_ENV}", flag="--kafka")
    if args.until_idle is not None and args.until_idle <= 0:
        raise UsageError("--until-idle must be positive", flag="--until-idle")
    home = Home(resolve_home(args.home)).ensure_writable()
    config = ArchiverConfig(kafka=kafka, group=args.group or DEFAULT_GROUP, until_idle_s=args.until_idle)
    logging.basicConfig(level=logging.WARNING, format="drivelog archive: %(message)s", stream=sys.stderr)
    bar = _counter(args.quiet)

    def on_run(done: ArchivedRun) -> None:
        line = f"run {done.run_id}: {done.messages} messages, {done.attachments} attachments -> {done.path}"
        if bar is not None:
            bar.write(line, file=sys.stdout)
        else:
            print(line, flush=True)

    def on_batch(stats: ArchiveStats) -> None:
        if bar is not None:
            bar.n = stats.consumed
            bar.set_postfix_str(f"runs {len(stats.runs)}", refresh=True)

    stop = threading.Event()  # Ctrl-C / SIGTERM: finish the batch in hand, commit, report, exit 0
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stats = Archiver(home, config, on_run=on_run, on_batch=on_batch).run(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if bar is not None:
            bar.close()
    _report(stats)
    return 0


def _counter(quiet: bool) -> Any:
    """A tqdm message counter on stderr (None when quiet; disabled when stderr is not a terminal)."""
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(desc="archive", unit="msg", file=sys.stderr, dynamic_ncols=True, disable=None)


def _report(stats: ArchiveStats) -> None:
    skipped = sum(stats.skipped.values())
    detail = ", ".join(f"{reason} {n}" for reason, n in sorted(stats.skipped.items()))
    print(f"archived {len(stats.runs)} runs; consumed {stats.consumed} messages "
          f"({stats.already_archived} of runs archived before); skipped {skipped}"
          + (f" ({detail})" if detail else ""), file=sys.stderr)
    if stats.pending:
        names = ", ".join(stats.pending[:5]) + (" ..." if len(stats.pending) > 5 else "")
        print(f"{len(stats.pending)} runs still incomplete in the spool (no run_end yet, or messages "
              f"missing): {names}", file=sys.stderr)
