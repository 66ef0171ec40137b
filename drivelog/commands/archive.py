"""``drivelog archive``: consume drivelog's Kafka topics into one MCAP file per run (ingest/kafka/archiver.py)."""

from __future__ import annotations

import argparse
import inspect
import logging
import re
import signal
import sys
import threading
from typing import TYPE_CHECKING, Any

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._kafka_args import KAFKA_ENV, add_kafka_args, kafka_config
from drivelog.commands._ranges import SECONDS, Range

if TYPE_CHECKING:
    from drivelog.ingest.kafka.archiver import ArchivedRun, ArchiverConfig, ArchiveStats
    from drivelog.store.home import Home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "archive", help="archive Kafka topics into one MCAP file per run",
        description=inspect.cleandoc(run.__doc__ or ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_kafka_args(p, bootstrap_help=f"bootstrap servers (default ${KAFKA_ENV})")
    p.add_argument("--group", default=None, help="consumer group (default drivelog-archiver)")
    p.add_argument("--until-idle", type=SECONDS, default=None, metavar="SECONDS",
                   help="exit after this many seconds without a new message (default: run until Ctrl-C)")
    p.add_argument("--expire-incomplete", metavar="AGE", type=_age, default=None,
                   help="take incomplete runs nothing arrived for in AGE (90s, 10m, 2h, 1d) out of the spool: "
                        "written to runs/ as incomplete when they have metadata and messages, else dropped "
                        "(default: keep them until they complete)")
    p.add_argument("--spool-max", metavar="SIZE", type=_size, default=None,
                   help="size bound of <home>/archive/spool (500M, 4G, ...); past it incomplete runs are "
                        "dropped, junk first (default 4G)")
    p.add_argument("--list-incomplete", action="store_true",
                   help="list the spool's incomplete runs (after --expire-incomplete, if given) and exit; "
                        "needs no Kafka")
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
      drivelog archive --kafka 127.0.0.1:19092 --expire-incomplete 2h --spool-max 20G
      drivelog archive --list-incomplete                                      # what waits in the spool
      drivelog archive --list-incomplete --expire-incomplete 1d               # expire once, list the rest

    Consumes drivelog.ego, drivelog.actors, drivelog.tls, drivelog.events and drivelog.runmeta as consumer
    group --group (from the earliest offset the first time) and writes each run, once its run_end has arrived,
    to <home>/runs/<run_id>.mcap: the recorder's payload bytes in the recorder's order, with its metadata and
    attachments. Offsets are committed only after the messages are fsynced under <home>/archive, so a killed
    archiver resumes without loss or duplicates. Archivers of one group sharing one --home split the
    partitions. Messages without drivelog's headers or encoding are skipped and counted.

    A run that never completes (its recorder died) stays in the spool until --expire-incomplete AGE takes it
    out: finalised into runs/<run_id>.mcap, marked incomplete, when it has its metadata and messages, else
    dropped. The spool never grows past --spool-max (default 4G): incomplete runs without run metadata go
    first, then those idle longest, each pass reported in one warning line.
    """
    from drivelog.errors import UsageError
    from drivelog.ingest.kafka.archiver import DEFAULT_GROUP, ArchiverConfig
    from drivelog.ingest.kafka.retention import DEFAULT_SPOOL_MAX_BYTES
    from drivelog.store.home import Home

    logging.basicConfig(level=logging.WARNING, format="drivelog archive: %(message)s", stream=sys.stderr)
    if args.list_incomplete:
        return _list_incomplete(Home(resolve_home(args.home)), args.expire_incomplete)
    kafka = kafka_config(args, use_env=True)
    if kafka is None:
        raise UsageError(f"no bootstrap servers: pass --kafka HOST:PORT or set ${KAFKA_ENV}", flag="--kafka")
    if args.until_idle is not None and args.until_idle <= 0:
        raise UsageError("--until-idle must be positive", flag="--until-idle")
    home = Home(resolve_home(args.home)).ensure_writable()
    config = ArchiverConfig(kafka=kafka, group=args.group or DEFAULT_GROUP, until_idle_s=args.until_idle,
                            expire_incomplete_s=args.expire_incomplete,
                            spool_max_bytes=args.spool_max or DEFAULT_SPOOL_MAX_BYTES)
    _report(_archive(home, config, args.quiet))
    return 0


def _archive(home: Home, config: ArchiverConfig, quiet: bool) -> ArchiveStats:
    """Run the archiver until it stops (idle, Ctrl-C or SIGTERM), a line per archived run, a counter on stderr."""
    from drivelog.ingest.kafka.archiver import Archiver

    bar = _counter(quiet)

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
        return Archiver(home, config, on_run=on_run, on_batch=on_batch).run(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if bar is not None:
            bar.close()


_UNITS_S = {"": 1, "s": 1, "m": 60, "min": 60, "h": 3600, "d": 86400}
_UNITS_B = {"": 1, "b": 1, "k": 1 << 10, "kib": 1 << 10, "m": 1 << 20, "mib": 1 << 20, "g": 1 << 30,
            "gib": 1 << 30, "t": 1 << 40, "tib": 1 << 40}
_QUANTITY = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([a-zA-Z]*)\s*$")


_AGES = Range(0, 10**9)
"""``--expire-incomplete`` in seconds (up to ~31 years)."""
_SIZES = Range(1, 1 << 50)
"""``--spool-max`` in bytes (up to 1 PiB)."""


def _age(text: str) -> float:
    """``--expire-incomplete``: ``90s``, ``10m``, ``2h``, ``1d`` or plain seconds, in :data:`_AGES`."""
    match = _QUANTITY.match(text)
    if not match or match.group(2).lower() not in _UNITS_S:
        raise argparse.ArgumentTypeError(f"{text!r} is not an age such as 90s, 10m, 2h or 1d")
    age = float(match.group(1)) * _UNITS_S[match.group(2).lower()]
    if not _AGES.contains(age):
        raise argparse.ArgumentTypeError(f"{text!r} is not an age in {_AGES} seconds")
    return age


def _size(text: str) -> int:
    """``--spool-max``: ``500M``, ``4G``, ``1.5GiB`` (binary units) or plain bytes, in :data:`_SIZES`."""
    match = _QUANTITY.match(text)
    if not match or match.group(2).lower() not in _UNITS_B:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive size such as 500M or 4G")
    size = float(match.group(1)) * _UNITS_B[match.group(2).lower()]
    if not (_SIZES.contains(size) and size >= 1):
        raise argparse.ArgumentTypeError(f"{text!r} is not a size in {_SIZES} bytes")
    return int(size)


_age.range = _AGES  # type: ignore[attr-defined]  # shown in --help by _ranges.show_ranges
_size.range = _SIZES  # type: ignore[attr-defined]


def _list_incomplete(home: Any, expire_s: float | None) -> int:
    """``--list-incomplete``: expire (when asked), then one line per run left in the spool; no Kafka."""
    from drivelog.ingest.kafka.retention import describe_expired, expire_incomplete, format_age, format_size
    from drivelog.ingest.kafka.spool import Spool
    from drivelog.store.mcap_io import WriterConfig

    spool = Spool(home.ensure_writable().root / "archive", "list")
    if expire_s is not None:
        expired = expire_incomplete(home, spool, older_than_s=expire_s, writer=WriterConfig(),
                                    archive_meta={"source": "kafka", "expired_by": "drivelog archive"})
        print(f"expired {len(expired)} incomplete runs (nothing spooled for {format_age(expire_s)} or more)"
              + (f": {describe_expired(expired)}" if expired else ""))
    runs = spool.runs()
    for run in runs:
        state = ("no run metadata" if not run.has_info else "end record in, messages missing" if run.ended
                 else "no end record yet")
        print(f"{run.run_id}\t{format_size(run.size_bytes)}\tidle {format_age(run.idle_s())}\t{state}")
    total = sum(run.size_bytes for run in runs)
    print(f"{len(runs)} incomplete runs in {spool.root / 'spool'} ({format_size(total)})", file=sys.stderr)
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
    if stats.expired_counts:
        finalised, dropped = stats.expired_counts["finalised"], stats.expired_counts["dropped"]
        print(f"expired {finalised + dropped} incomplete runs: finalised {finalised} into runs/ (marked "
              f"incomplete), dropped {dropped}", file=sys.stderr)
    if stats.pending:
        names = ", ".join(stats.pending[:5]) + (" ..." if len(stats.pending) > 5 else "")
        print(f"{len(stats.pending)} runs still incomplete in the spool (no run_end yet, or messages "
              f"missing): {names}; see drivelog archive --list-incomplete", file=sys.stderr)
