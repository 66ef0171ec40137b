"""``drivelog replay``: stream a recorded run at 20 Hz × rate (or as fast as possible) into a sink."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import REPLAY_RATES, SIM_SECONDS, Range, episode_list, or_word

SINKS = ("stdout", "null", "kafka")
KAFKA_ENV = "DRIVELOG_KAFKA"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="replay a run at 20 Hz x rate into stdout, null or Kafka",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN|FILE", help="run id (see drivelog runs) or path of an .mcap file")
    p.add_argument("--to", required=True, choices=SINKS, help="where the records go")
    p.add_argument("--rate", default="1.0", type=or_word("max", REPLAY_RATES, "max"),
                   help="speed over real time: 1.0 = 20 Hz ticks, 2 = twice as fast, max = unpaced (default 1.0)")
    p.add_argument("--start", type=SIM_SECONDS, default=None, metavar="S",
                   help="start at S seconds of sim time after the run start (default: the start)")
    p.add_argument("--end", type=SIM_SECONDS, default=None, metavar="S",
                   help="stop before S seconds of sim time after the run start (default: the end)")
    p.add_argument("--channels", default=None, help="comma list of ego,actors,tls,events (default all)")
    p.add_argument("--episodes", default=None, type=episode_list, help="episodes, e.g. 0,3 or 0-2 (default all)")
    p.add_argument("--loop", type=Range(1, 10_000), default=1, metavar="N",
                   help="replay the selection N times; replayed time keeps moving forward (default 1)")
    _add_kafka_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Replay a recorded run as a paced stream: each record at its sim time / rate, no drift.

    examples:
      drivelog replay urban-idm-s7-20261213T003000-ab12 --to stdout --channels ego --episodes 0 --end 5
      drivelog replay drivelog-data/runs/urban-idm-s7-20261213T003000-ab12.mcap --to null --rate max
      drivelog replay urban-idm-s7-20261213T003000-ab12 --to null --rate 2 --loop 3
      drivelog replay urban-idm-s7-20261213T003000-ab12 --to kafka --kafka 127.0.0.1:19092
    --to stdout prints one JSON line per record (run_id, channel, log_time_ns, then the record's fields).
    At the end, stderr says how much sim time was replayed, the achieved rate and the pacing jitter.
    """
    from drivelog.replay import (
        Pacer,
        PacerConfig,
        RunSource,
        Selection,
        parse_channels,
        parse_episodes,
        parse_rate,
        resolve_run,
    )
    from drivelog.store.home import Home

    rate = parse_rate(args.rate)
    selection = Selection(channels=parse_channels(args.channels), episodes=parse_episodes(args.episodes),
                          start_s=args.start, end_s=args.end, loop=args.loop)
    pacer = Pacer(PacerConfig(rate=rate))
    kafka = _kafka_config(args) if args.to == "kafka" else None  # its settings checked before any work
    with RunSource(resolve_run(args.run, Home(resolve_home(args.home))), selection) as source:
        sink = _make_sink(args, source, kafka)
        try:
            sent = _pump(source, pacer, sink, args.quiet)
        finally:
            sink.close()
    print(f"replay {source.run_id} -> {args.to}: {pacer.stats.summary()}", file=sys.stderr)
    return 0 if sent else 1


def _add_kafka_args(p: argparse.ArgumentParser) -> None:
    """The Kafka commands' shared flags (--kafka, --kafka-config, -X, --topic-prefix)."""
    from drivelog.commands._kafka_args import add_kafka_args

    add_kafka_args(p, bootstrap_help=f"with --to kafka: bootstrap servers (default ${KAFKA_ENV})")


def _kafka_config(args: argparse.Namespace) -> Any:
    from drivelog.commands._kafka_args import kafka_config

    return kafka_config(args, use_env=True)


def _make_sink(args: argparse.Namespace, source: Any, config: Any) -> Any:
    from drivelog.errors import UsageError
    from drivelog.replay import KafkaReplaySink, NullSink, StdoutSink

    if args.to == "stdout":
        return StdoutSink(sys.stdout)
    if args.to == "null":
        return NullSink()
    if config is None:
        raise UsageError(f"--to kafka needs --kafka HOST:PORT (or ${KAFKA_ENV})", flag="--kafka")
    from drivelog.ingest.kafka.sink import KafkaPublisher

    return KafkaReplaySink(KafkaPublisher(config), info=source.info, attachments=source.attachments())


def _pump(source: Any, pacer: Any, sink: Any, quiet: bool) -> int:
    """Send every paced record to the sink, with a progress bar of replayed sim time (seconds)."""
    from tqdm import tqdm

    span = source.span_ns()
    total = span * source.selection.loop / 1e9 if span else None
    fmt = "{l_bar}{bar}| {n:.1f}/{total:.1f} s of sim time [{elapsed}<{remaining}]" if total else \
        "{desc}: {n:.1f} s of sim time [{elapsed}]"
    sent = 0
    first = next_update = -1
    with tqdm(total=total, desc=f"replay {source.run_id}", file=sys.stderr, dynamic_ncols=True,
              disable=True if quiet else None, bar_format=fmt) as bar:
        for rec in pacer.pace(source):
            sink.send(rec)
            sent += 1
            when = rec.log_time_ns
            if when >= next_update:  # the bar moves once per second of sim time
                first = when if first < 0 else first
                bar.n = (when - first) / 1e9
                bar.refresh()
                next_update = when + 1_000_000_000
        if first >= 0:
            bar.n = pacer.stats.replayed_ns / 1e9
            bar.refresh()
    return sent
