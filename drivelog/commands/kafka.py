"""``drivelog kafka up|down|status``: the local single-node Kafka broker (see ``drivelog.ingest.kafka.broker``)."""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import PORTS, real

DEFAULT_PORT = 19092


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser(
        "kafka",
        help="run a local Apache Kafka 4.x broker (up, down, status)",
        description=inspect.cleandoc(run.__doc__ or ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    up = actions.add_parser("up", help="start the broker (idempotent) and wait until it answers")
    up.add_argument("--port", type=PORTS, default=DEFAULT_PORT,
                    help=f"client port on 127.0.0.1 (default {DEFAULT_PORT})")
    up.add_argument("--controller-port", type=PORTS, default=None,
                    help="KRaft controller port on 127.0.0.1 (default: --port + 1; fixed once formatted)")
    up.add_argument("--cache-dir", type=Path, default=None,
                    help="jar cache root (default ~/.cache/drivelog/kafka)")
    up.add_argument("--timeout", type=real(0, 3600, lo_open=True), default=60.0, help="seconds to wait for readiness (default 60)")
    down = actions.add_parser("down", help="stop the broker (SIGTERM, then SIGKILL); idempotent")
    state = actions.add_parser("status", help="say whether the broker runs; exit 1 when it does not")
    for action in (up, down, state):
        action.add_argument("--data-dir", type=Path, default=None,
                            help="broker data folder (default: <home>/kafka)")
        add_home(action)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """
    examples:
      drivelog kafka up                                  # broker on 127.0.0.1:19092, data in <home>/kafka
      drivelog kafka up --port 19092 --data-dir /tmp/kafka
      drivelog kafka status --data-dir /tmp/kafka
      drivelog kafka down --data-dir /tmp/kafka

    A real single-node KRaft broker (Apache Kafka 4.x jars from Maven Central, fetched once with mvn into
    ~/.cache/drivelog/kafka). It listens on 127.0.0.1 only and runs detached until `down`; records survive
    restarts. `up` prints the bootstrap and the log path; `status` exits 1 when no broker runs.
    """
    from drivelog.ingest.kafka import broker
    data_dir = args.data_dir if args.data_dir is not None else resolve_home(args.home) / "kafka"
    if args.action == "up":
        return _up(args, data_dir)
    config = broker.BrokerConfig(data_dir=data_dir)
    if args.action == "down":
        info = broker.status(config)
        if broker.stop(config):
            print(f"kafka: stopped broker pid {info['pid'] if info else '?'} ({data_dir})")
        else:
            print(f"kafka: not running ({data_dir})")
        return 0
    info = broker.status(config)
    if info is None:
        print(f"kafka: not running ({data_dir})")
        return 1
    try:
        broker.wait_ready(str(info["bootstrap"]), timeout_s=3.0)
        ready = "ready"
    except broker.KafkaError:
        ready = "not answering"
    uptime_s = info["uptime_s"]
    uptime = f", up {uptime_s:.0f} s" if isinstance(uptime_s, float) else ""
    print(f"kafka: running pid {info['pid']}, Kafka {info['kafka_version']}, {ready}{uptime}")
    print(f"bootstrap: {info['bootstrap']}")
    print(f"log: {info['log']}")
    return 0


def _up(args: argparse.Namespace, data_dir: Path) -> int:
    from drivelog.ingest.kafka import broker
    options: dict[str, object] = {}
    if args.cache_dir is not None:
        options["cache_dir"] = args.cache_dir
    controller_port = args.controller_port if args.controller_port is not None else args.port + 1
    config = broker.BrokerConfig(data_dir=data_dir, port=args.port, controller_port=controller_port,
                                 ready_timeout_s=args.timeout, **options)  # type: ignore[arg-type]
    broker.find_java()  # fail on a missing java before announcing a jar fetch
    if not broker.jars_ready(config):
        print(f"kafka: fetching Kafka {config.kafka_version} jars with mvn into {config.libs_dir} (once)...",
              file=sys.stderr, flush=True)
    handle = broker.start(config)
    if handle.started:
        version = config.kafka_version
        print(f"kafka: started broker pid {handle.pid} (Kafka {version}), ready in {handle.ready_s:.1f} s")
    else:
        print(f"kafka: already running, pid {handle.pid}")
    print(f"bootstrap: {handle.bootstrap}")
    print(f"log: {config.server_log}")
    return 0
