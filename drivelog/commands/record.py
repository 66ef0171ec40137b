"""``drivelog record``: drive a scenario and record every tick to an MCAP file (and Kafka, if asked)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from drivelog.commands._flags import SESSION_PREFIX, add_fields, add_session_fields, build, build_session
from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._kafka_args import add_kafka_args, kafka_config
from drivelog.ingest.recorder import RunConfig
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.mcap_io import Compression, WriterConfig

if TYPE_CHECKING:
    from drivelog.ingest.kafka.client import KafkaConfig
    from drivelog.ingest.kafka.sink import KafkaRunSink


_RUN_OVERRIDES: dict[str, dict[str, Any]] = {
    "scenario": {"default": "urban", "metavar": "NAME"},
    "driver": {"default": "idm", "metavar": "DRIVER"},
    "run_id": {"metavar": "ID"},
}
_SESSION_FIELDS = ("max_steps", "decision_ticks", "action_set", "guard", "lane_changes", "reward", "actor_radius_m")
_SESSION_OVERRIDES: dict[str, dict[str, Any]] = {
    "decision_ticks": {"default": None, "help": "ticks each action of a random or policy driver is held "
                                                "(default: the policy's own interval, 10 for random)"},
    "reward": {"default": None, "help": "reward weights the ticks are recorded with (default: a policy driver's "
                                        "own, progress for the others); give train's (signal) to mix the "
                                        "recording with training rollouts in one dataset"},
    "action_set": {"default": None, "help": "what a random driver's actions mean (default skills; a policy or "
                                            "action:NAME driver acts in its own set)"},
    "guard": {"help": "what bounds a random driver's actions: sumo (SUMO's safety checks) or none (a policy "
                      "driver acts in its own checkpoint's guard)"},
    "lane_changes": {"help": "which lane changes SUMO makes for a random or action:NAME driver's ego: route "
                             "(to stay on its route) or sumo (every change SUMO's own driver makes; a policy "
                             "driver changes lanes as its checkpoint did). For SUMO's drivers: the task a "
                             "dataset of the run labels its actions in"},
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "record", help="record SUMO episodes to MCAP (and Kafka)",
        description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fields(p, RunConfig, skip=("session", "writer", "only_episodes", "overwrite"), overrides=_RUN_OVERRIDES)
    add_session_fields(p, SessionConfig(), _SESSION_FIELDS, overrides=_SESSION_OVERRIDES)
    add_fields(p, WriterConfig, skip=("chunk_size",),
               overrides={"compression": {"choices": [c.value for c in Compression], "default": "zstd"}})
    p.add_argument("--overwrite", action="store_true",
                   help="replace runs/<run id>.mcap when it exists (default: refuse)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_kafka_args(p, bootstrap_help="also publish every channel to Kafka at these bootstrap servers")
    p.add_argument("--no-mcap", action="store_true", help="write no MCAP file: Kafka only (needs --kafka)")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Record SUMO episodes of one scenario and driver to one MCAP file per run.

    examples:
      drivelog record --scenario urban --driver idm --episodes 3 --seed 7
      drivelog record --scenario suburban --driver random --episodes 1 --home /tmp/dl
      drivelog record --scenario urban --episodes 2 --kafka 127.0.0.1:19092            # MCAP and Kafka
      drivelog record --scenario urban --kafka 127.0.0.1:19092 --no-mcap               # Kafka only
      drivelog record --kafka broker:9093 --kafka-config client.properties -X client.id=car-7

    With --kafka every message also goes to drivelog.<channel> (same payload bytes, headers for run, episode,
    step, schema, encoding and write order; see docs/kafka.md); the run only counts as recorded when the
    cluster acknowledged every message, else it fails with "N of M messages not delivered" (exit 1) while the
    MCAP file is still complete and notes the failure (drivelog doctor shows it). A broker outage during the
    recording prints one warning when it starts and one with its duration when it ends.
    """
    from drivelog.commands._wiring import policy_loader, progress
    from drivelog.errors import UsageError
    from drivelog.ingest.recorder import Recorder
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.shaping import reward_preset
    from drivelog.store.home import Home, check_name

    if args.run_id is not None:
        check_name(args.run_id, flag="--run-id", what="run id")
    kafka = kafka_config(args, use_env=False)
    if args.no_mcap and kafka is None:
        raise UsageError("--no-mcap records to Kafka only: give --kafka HOST:PORT too", flag="--kafka")
    session = build_session(args, SessionConfig(), ("max_steps", "guard", "lane_changes", "actor_radius_m"))
    config = build(RunConfig, args, skip=("only_episodes",), session=session, overwrite=args.overwrite,
                   writer=build(WriterConfig, args, skip=("chunk_size",)))
    home = Home(resolve_home(args.home)).ensure_writable()
    if args.run_id is not None:  # before Kafka and SUMO: a re-used id fails at once
        _check_new(home, args.run_id, args)
    with ExitStack() as stack:
        sinks = _kafka_sinks(stack, kafka, args.run_id)  # before the driver and SUMO load: fails in seconds
        driver = make_driver(args.driver, policy_loader())
        hints: dict[str, Any] = dict(driver.session_hints)
        decision_ticks = getattr(args, SESSION_PREFIX + "decision_ticks")
        if decision_ticks is not None:  # given: it overrides the driver's own
            hints["decision_ticks"] = decision_ticks
        action_set = getattr(args, SESSION_PREFIX + "action_set")
        if action_set is not None and "action_set" not in hints:  # a random driver's; a policy keeps its own
            hints["action_set"] = action_set
        reward = getattr(args, SESSION_PREFIX + "reward")
        if reward is not None:  # given: it overrides the driver's own too (it weighs, it does not drive)
            hints["reward"] = reward_preset(reward)
        config = replace(config, session=replace(session, **hints), run_id=config.make_run_id(driver.name))
        assert config.run_id is not None
        _check_new(home, config.run_id, args)
        # Said now, not only at the end: a killed or interrupted recording still tells where it went.
        print(f"run {config.run_id}", flush=True)
        if not args.no_mcap:
            print(f"file {home.run_file(config.run_id)}", flush=True)
        with progress(config.episodes, f"record {config.scenario}/{driver.name}", args.quiet) as bar, \
                _note_file(None if args.no_mcap else home.run_file(config.run_id)):
            summary = Recorder(home, config, driver, sinks=sinks, write_mcap=not args.no_mcap,
                               on_tick=bar.on_tick, on_episode=bar.on_episode).record()
    _print_summary(summary, kafka, sinks)
    return 0


def _kafka_sinks(stack: ExitStack, kafka: KafkaConfig | None, run_id: str | None) -> list[KafkaRunSink]:
    """The run's Kafka sink (none without --kafka), its publisher and warnings held open by ``stack``; an
    unreachable cluster or a run id Kafka cannot carry fails here."""
    if kafka is None:
        return []
    from drivelog.ingest.kafka.sink import KafkaPublisher, KafkaRunSink, check_run_id

    if run_id:
        check_run_id(run_id)
    stack.enter_context(_kafka_warnings())
    return [KafkaRunSink(stack.enter_context(KafkaPublisher(kafka)))]


@contextmanager
def _kafka_warnings() -> Iterator[None]:
    """The Kafka client's warnings (an outage starting, and ending) as one stderr line each."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("drivelog record: warning: %(message)s"))
    handler.setLevel(logging.WARNING)
    logger = logging.getLogger("drivelog.kafka")
    logger.addHandler(handler)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


@contextmanager
def _note_file(path: Any) -> Iterator[None]:
    """A Kafka delivery failure says, in its one line, that the MCAP file is complete and where it is."""
    from drivelog.errors import KafkaError

    try:
        yield
    except KafkaError as exc:
        from drivelog.ingest.kafka.client import KafkaDeliveryError

        if not isinstance(exc, KafkaDeliveryError) or path is None or not path.exists():
            raise
        raise KafkaDeliveryError(bootstrap=exc.bootstrap, undelivered=exc.undelivered, sent=exc.sent,
                                 reason=f"{exc.reason}; the MCAP file {path} is complete and records the "
                                        "failure (drivelog doctor shows it)") from exc


def _check_new(home: Any, run_id: str, args: argparse.Namespace) -> None:
    """Refuse to replace an existing recording unless ``--overwrite`` (no file is written with --no-mcap)."""
    from drivelog.errors import UsageError

    path = home.run_file(run_id)
    if not args.no_mcap and not args.overwrite and path.exists():
        raise UsageError(f"run {run_id} is already recorded at {path}: choose another --run-id, "
                         "or pass --overwrite to replace it", flag="--run-id")


def _print_summary(summary: Any, kafka: Any, sinks: list[Any]) -> None:
    """The end of a recording: Kafka delivery, one line per episode, throughput (the run and file lines
    were printed at the start)."""
    from drivelog.commands._wiring import episode_line

    if kafka is not None:
        print(f"kafka {sinks[0].messages} messages to {kafka.topic_prefix}<channel> at {kafka.bootstrap}")
    for ep in summary.episodes:
        print(episode_line(ep))
    rate = summary.ticks / summary.wall_s if summary.wall_s else 0.0
    print(f"{summary.ticks} ticks, {summary.actor_states} actor states in {summary.wall_s:.1f} s "
          f"({rate:.0f} ticks/s, {rate / 20:.1f}x real time)", file=sys.stderr)
    if summary.writer_thread_off:
        print(f"note: recorded without the writer thread ({summary.writer_thread_off})", file=sys.stderr)
