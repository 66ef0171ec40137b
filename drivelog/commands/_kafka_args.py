"""Kafka options shared by the commands that talk to a cluster (record, archive, replay --to kafka).

``--kafka HOST:PORT[,HOST:PORT]`` names the bootstrap servers; ``--kafka-config FILE`` (a librdkafka / Java
client ``key=value`` properties file) and ``-X KEY=VALUE`` pass security and tuning settings through to every
client (``-X`` wins over the file). ``--topic-prefix`` changes ``drivelog.`` in the topic names.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TYPE_CHECKING

from drivelog.errors import ConfigError, UsageError
from drivelog.store.channels import KAFKA_PREFIX

if TYPE_CHECKING:  # confluent_kafka loads only when a command runs, so `drivelog --help` stays instant
    from drivelog.ingest.kafka.client import KafkaConfig

KAFKA_ENV = "DRIVELOG_KAFKA"
"""Bootstrap servers used by ``drivelog archive`` when ``--kafka`` is not given."""


def add_kafka_args(parser: argparse.ArgumentParser, *, bootstrap_help: str) -> None:
    parser.add_argument("--kafka", metavar="HOST:PORT", default=None, help=bootstrap_help)
    parser.add_argument("--kafka-config", metavar="FILE", type=Path, default=None,
                        help="client properties file (key=value lines: security.protocol, sasl.*, ssl.*)")
    parser.add_argument("-X", dest="kafka_options", metavar="KEY=VALUE", action="append", default=[],
                        help="a librdkafka client property, e.g. -X security.protocol=SASL_SSL (repeatable)")
    parser.add_argument("--topic-prefix", default=KAFKA_PREFIX,
                        help=f"topic name prefix (default {KAFKA_PREFIX!r}: {KAFKA_PREFIX}ego, ...)")


def _read_properties(path: Path) -> dict[str, str]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}", flag="--kafka-config") from exc
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path} is not a text file of key=value lines", flag="--kafka-config") from exc
    options: dict[str, str] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(("#", "!")):
            continue
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{path}:{number} is not key=value", flag="--kafka-config")
        options[key.strip()] = value.strip()
    return options


def kafka_config(args: argparse.Namespace, *, use_env: bool) -> KafkaConfig | None:
    """The ``KafkaConfig`` the flags describe; None when no bootstrap is given (nor, with ``use_env``, set
    in ``$DRIVELOG_KAFKA``)."""
    from drivelog.ingest.kafka.client import KafkaConfig, check_options

    bootstrap = args.kafka or (os.environ.get(KAFKA_ENV) if use_env else None)
    if not bootstrap:
        return None
    options = _read_properties(args.kafka_config) if args.kafka_config is not None else {}
    for item in args.kafka_options:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{item!r} is not KEY=VALUE", flag="-X")
        options[key] = value
    config = KafkaConfig(bootstrap=bootstrap, options=options, topic_prefix=args.topic_prefix)
    # librdkafka's refusal names the property; the flag says where the settings came from
    flags = [f for f, used in (("--kafka-config", args.kafka_config is not None), ("-X", args.kafka_options)) if used]
    check_options(config.options, flag=" or ".join(flags) or "-X")
    return config
