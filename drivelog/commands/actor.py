"""``drivelog actor``: drive with a Kafka learner's latest weights and publish every tick for it to learn from."""

from __future__ import annotations

import argparse
import inspect
import signal
import sys
import threading
from typing import Any

from drivelog.commands._flags import add_fields, add_session_fields, build, build_session
from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._kafka_args import KAFKA_ENV, add_kafka_args, kafka_config
from drivelog.train.base.run_config import ActorConfig

_SESSION_FIELDS = ("max_steps", "actor_radius_m")
"""The actor's own session flags; the learner's weights message sets the rest."""
_OVERRIDES: dict[str, dict[str, Any]] = {
    "until_idle_s": {"flags": ("--until-idle",), "metavar": "S"},
    "write_mcap": {"flags": ("--mcap",)},
    "scenario": {"metavar": "NAME"},
    "actor_id": {"metavar": "NAME"},
    "train_run": {"metavar": "NAME"},
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("actor", help="drive with a Kafka learner's latest policy and publish the ticks",
                       description=inspect.cleandoc(run.__doc__ or ""),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    group = p.add_argument_group("actor")
    add_fields(group, ActorConfig, overrides=_OVERRIDES, skip=("session",))
    add_session_fields(group, ActorConfig.session, _SESSION_FIELDS)
    add_kafka_args(p, bootstrap_help=f"the learner's Kafka cluster (default ${KAFKA_ENV})")
    p.add_argument("--quiet", action="store_true", help="no line per run")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Drive episodes with the newest weights on <prefix>policy and publish every tick to <prefix>ego.

    examples:
      drivelog actor --kafka 127.0.0.1:19092 --scenario urban                  # until the learner finishes
      drivelog actor --kafka 127.0.0.1:19092 --seed 2 --episodes 40 --no-mcap  # 40 episodes, Kafka only
      drivelog actor --kafka 127.0.0.1:19092 --train-run urban-ppo-s1-x --until-idle 60
      drivelog train --source kafka --kafka 127.0.0.1:19092 --iterations 20    # the learner they feed

    The actor waits for a learner's weights, then records runs <train_run>+<actor-id>-r<k> of
    --episodes-per-run episodes (to Kafka and, unless --no-mcap, to <home>/runs/), taking the learner's
    newest weights before every episode; every ego tick carries its behaviour log-prob and policy version.
    It stops after --episodes, when its learner finishes, or after --until-idle seconds without new weights;
    SIGTERM stops it after the run in hand (a second SIGTERM, or Ctrl-C, at once).
    """
    from drivelog.errors import UsageError
    from drivelog.store.home import Home
    from drivelog.train.sources.actor import run_actor

    config = build(ActorConfig, args, session=build_session(args, ActorConfig.session, _SESSION_FIELDS))
    kafka = kafka_config(args, use_env=True)
    if kafka is None:
        raise UsageError(f"an actor needs the learner's cluster: give --kafka HOST:PORT or set ${KAFKA_ENV}",
                         flag="--kafka")
    home = Home(resolve_home(args.home)).ensure_writable()

    def on_run(summary: Any, versions: list[int]) -> None:
        if not args.quiet:
            outcomes = ", ".join(e.metrics.outcome for e in summary.episodes)
            print(f"run {summary.run_id}: {len(summary.episodes)} episodes ({outcomes}), {summary.ticks} ticks, "
                  f"policy versions {versions}", flush=True)

    stop = threading.Event()

    def on_term(_signum: int, _frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    if not args.quiet:  # an actor started before its learner would otherwise sit silent
        from drivelog.train.sources.policy_bus import policy_topic

        patience = (f"gives up after {config.until_idle_s:g} s without weights" if config.until_idle_s is not None
                    else "waits until one publishes; --until-idle S gives up")
        print(f"waiting for a learner's weights on {policy_topic(kafka)} at {kafka.bootstrap} ({patience})",
              flush=True)
    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        result = run_actor(home, config, kafka, stop=stop, on_run=on_run)
    finally:
        signal.signal(signal.SIGTERM, previous)
    rate = result.ticks / result.wall_s if result.wall_s else 0.0
    print(f"actor seed {result.seed}: {len(result.runs)} runs, {result.episodes} episodes, {result.ticks} ticks "
          f"in {result.wall_s:.1f} s ({rate:.0f} ticks/s); stopped: {result.stopped}", file=sys.stderr)
    return 0
