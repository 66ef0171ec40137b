"""The recorder: drive a session with a driver, write every tick to the run's MCAP file and to extra sinks.

Each record is encoded once; the MCAP file and every :class:`RunSink` (Kafka) get the same payload bytes.
Within a tick, messages are written in a fixed order: ``episode_start``/``run_start`` events, ``ego``,
``actors``, ``tls``, then the tick's other events (collision, emergency brake, red light, ``episode_end``).
"""

from __future__ import annotations

import json
import platform
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from drivelog.errors import ConfigError, KafkaError
from drivelog.ingest.sim.drivers import Driver, car_follow_model
from drivelog.ingest.sim.scenarios import MAX_RUN_SEED, episode_seed, get_scenario
from drivelog.ingest.sim.session import RawTick, Session, SessionConfig, Tick
from drivelog.ingest.sim.sumo import sumo_version
from drivelog.ingest.writer_thread import WriterThread, uses_writer_thread, writer_thread_off
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home, fresh_name
from drivelog.store.mcap_io import RUN_METADATA, RunWriter, WriterConfig
from drivelog.store.metrics import EpisodeMetrics

START_KINDS = ("run_start", "episode_start")
KAFKA_METADATA = "drivelog.kafka"
"""Metadata record of a run whose Kafka copy is incomplete: ``complete`` (false), ``undelivered`` of ``sent``
messages, ``bootstrap``, ``topic_prefix``, ``error``. Written only then, so a healthy run's file is unchanged."""


class RunSink(Protocol):
    """Somewhere besides the MCAP file that a run's payloads go (a Kafka producer, say)."""

    def start_run(self, run_id: str, info: dict[str, Any]) -> None: ...

    def send(self, channel: Channel, record: codec.Record, payload: bytes) -> None: ...

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        """The run's attachments (network, route files), in the MCAP file's order, between ``start_run`` and
        ``end_run``."""

    def end_run(self, run_id: str) -> None:
        """The run is over; a Kafka sink raises ``KafkaError`` here for messages that did not arrive."""

    def delivery_report(self) -> dict[str, Any]:
        """After ``end_run`` raised: what arrived, written to the MCAP file as :data:`KAFKA_METADATA` (the file
        stays complete)."""
        ...


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """One recording session."""

    scenario: str
    """Scenario name (see drivelog scenarios)."""
    driver: str
    """Driver: idm (SUMO drives with IDM), sumo (SUMO drives with Krauss, its default), random or
    policy:<checkpoint.pt or bundled name>."""
    seed: int = 0
    """Run seed; episode k uses seed × 1000 + k."""
    episodes: int = 1
    """Episodes to record (1–999)."""
    session: SessionConfig = field(default_factory=SessionConfig)
    writer: WriterConfig = field(default_factory=WriterConfig)
    run_id: str | None = None
    """Run id: up to 128 letters, digits, '.', '_' or '-', starting with a letter or digit (default:
    <scenario>-<driver>-s<seed>-<UTC time>-<random>)."""
    only_episodes: tuple[int, ...] = ()
    """Play these episode numbers, in order (a re-simulation of a recording's episodes: each keeps its seed,
    seed × 1000 + k); () plays 0 … episodes − 1. Given, ``episodes`` must be its length."""
    overwrite: bool = False
    """Replace ``runs/<run id>.mcap`` when it exists (default: refuse; a run file is never silently replaced)."""

    def __post_init__(self) -> None:
        get_scenario(self.scenario)
        if not 1 <= self.episodes <= 999:
            raise ConfigError(f"episodes must be between 1 and 999, got {self.episodes}", flag="--episodes")
        if self.only_episodes and (len(self.only_episodes) != self.episodes
                                   or not all(0 <= k <= 998 for k in self.only_episodes)):
            raise ConfigError(f"episode numbers {list(self.only_episodes)} must be {self.episodes} numbers in "
                              "0-998", flag="--episodes")
        if not 0 <= self.seed <= MAX_RUN_SEED:  # before SUMO, whose own refusal takes three lines
            raise ConfigError(f"seed must be in [0, {MAX_RUN_SEED}] (episode seeds seed × 1000 + k must fit "
                              f"SUMO's), got {self.seed}", flag="--seed")

    def episode_numbers(self) -> list[int]:
        """The episode numbers this run plays, in order."""
        return list(self.only_episodes) or list(range(self.episodes))

    def make_run_id(self, driver_name: str) -> str:
        return self.run_id or fresh_name(self.scenario, driver_name, f"s{self.seed}")


@dataclass(frozen=True, slots=True)
class EpisodeSummary:
    episode: int
    seed: int
    metrics: EpisodeMetrics


@dataclass(frozen=True)
class RunSummary:
    run_id: str
    path: Path | None
    episodes: list[EpisodeSummary]
    ticks: int
    messages: int
    actor_states: int
    wall_s: float
    writer_thread_off: str | None = None
    """Why the run was recorded without the writer thread; None when it used it."""


TickCallback = Callable[[Tick], None]


class Recorder:
    """Records runs of one config. ``record()`` returns a :class:`RunSummary`."""

    def __init__(self, home: Home, config: RunConfig, driver: Driver, *, sinks: Sequence[RunSink] = (),
                 write_mcap: bool = True, on_tick: TickCallback | None = None,
                 on_episode: Callable[[EpisodeSummary], None] | None = None, session: Session | None = None) -> None:
        """``session``: an open session of the run's scenario and session settings to record on (the recording
        closes it), for example one whose first episode was prepared ahead; None: the recording opens one."""
        self.home, self.config, self.driver = home, config, driver
        self.session = session
        self.sinks, self.write_mcap = list(sinks), write_mcap
        self.on_tick, self.on_episode = on_tick, on_episode
        self._writer: RunWriter | None = None
        self._counts = Counter[str]()

    def record(self) -> RunSummary:
        cfg, home = self.config, self.home
        given, self.session = self.session, None  # used once: the recording closes it, also on an early error
        try:
            home.ensure_writable()
            scenario = get_scenario(cfg.scenario)
            network = scenario.network(home.networks)
            run_id = cfg.make_run_id(self.driver.name)
            path = home.run_file(run_id) if self.write_mcap else None
            if given is not None and (given.scenario.name != scenario.name or given.config != cfg.session):
                raise ConfigError("the session handed to the recorder is not of the run's scenario and settings")
        except BaseException:
            if given is not None:
                given.close()
            raise
        started = time.perf_counter()
        episodes: list[EpisodeSummary] = []
        with given or Session(scenario, network, cfg.session, scratch_root=home.session_tmp) as session:
            run_start = self._run_config(network.sha256, network.build_command, network.path.name)
            info = self._provenance(run_id, run_start)
            self._writer = RunWriter(path, cfg.writer, overwrite=cfg.overwrite) if path else None
            try:
                if self._writer:
                    self._writer.open()
                    self._writer.add_metadata(RUN_METADATA, info)
                for sink in self.sinks:
                    sink.start_run(run_id, info)
                self._attach(network.path.name, network.path.read_bytes(), "application/xml", 0)
                self._emit(codec.Event(0, 0, 0, "run_start", detail_json=json.dumps(run_start, sort_keys=True)))
                numbers = cfg.episode_numbers()
                for k in numbers:
                    episodes.append(self._episode(session, k))
                outcomes = Counter(e.metrics.outcome for e in episodes)
                self._emit(codec.Event(numbers[-1], 0, session.sim_time_ns, "run_end", detail_json=json.dumps(
                    {"episodes": len(episodes), "outcomes": dict(sorted(outcomes.items()))}, sort_keys=True)))
                self._end_sinks(run_id)
            except BaseException:
                self._close_writer(discard=not self._counts["ticks"])
                raise
            self._close_writer()
        return RunSummary(run_id, path, episodes, self._counts["ticks"], self._counts["messages"],
                          self._counts["actor_states"], time.perf_counter() - started,
                          writer_thread_off(session.releases_gil))

    def _close_writer(self, *, discard: bool = False) -> None:
        """Finish the run file; ``discard``: a run that failed before its first tick (SUMO would not start)
        leaves no file behind, as if it had never begun (a 0-tick file without an end record would make every
        later ``drivelog index`` fail)."""
        if self._writer is None:
            return
        self._writer.close()
        if discard:
            self._writer.path.unlink(missing_ok=True)

    def _end_sinks(self, run_id: str) -> None:
        """End the run on every sink; a Kafka failure is noted in the file (which is complete), then raised."""
        failure: KafkaError | None = None
        for sink in self.sinks:
            try:
                sink.end_run(run_id)
            except KafkaError as exc:
                failure = failure or exc
                if self._writer:
                    self._writer.add_metadata(KAFKA_METADATA, sink.delivery_report())
        if failure is not None:
            raise failure

    def _episode(self, session: Session, k: int) -> EpisodeSummary:
        seed = episode_seed(self.config.seed, k)
        self.driver.reset(seed)
        with WriterThread(threaded=uses_writer_thread(session.releases_gil)) as writer:
            if self.driver.controls:
                tick = self._driven_episode(session, k, seed, writer)
            else:
                tick = self._sumo_episode(session, k, seed, writer)
        if self._writer:
            self._writer.flush()  # a finished episode is on disk even if the process dies later
        assert tick.metrics is not None
        summary = EpisodeSummary(k, seed, tick.metrics)
        if self.on_episode:
            self.on_episode(summary)
        return summary

    def _driven_episode(self, session: Session, k: int, seed: int, writer: WriterThread) -> Tick:
        """The driver chooses an action from the tick's records every ``decision_ticks`` ticks, so those ticks
        are built here; the ticks between (the action held) are built, and every tick encoded and written, on
        the writer thread while SUMO computes the next tick."""
        raw = session.begin_episode_raw(k, seed, controlled=True)
        self._attach_routes(session, k, raw.sim_time_ns)
        held, version = -1, -1
        while raw.outcome is None:
            if session.decision_due:  # a new decision; on the ticks between, the action is held
                tick = session.assemble(raw)
                decision = self.driver.act(tick.ego)
                held, version = decision.action, decision.policy_version
                tick.ego.action, tick.ego.behaviour_logprob = decision.action, decision.logprob
                tick.ego.value, tick.ego.policy_version = decision.value, decision.policy_version
                writer.submit(self._write_tick, tick)
            else:
                writer.submit(self._build_and_write, session, raw, held, version)
            raw = session.step_raw(held)
        return self._last_tick(session, raw, writer)

    def _sumo_episode(self, session: Session, k: int, seed: int, writer: WriterThread) -> Tick:
        """SUMO drives the ego, so nothing here needs the tick's records: this thread only steps SUMO and reads
        its state (:meth:`Session.step_raw`); the writer thread builds, encodes and writes the records."""
        raw = session.begin_episode_raw(k, seed, controlled=False, car_follow_model=car_follow_model(self.driver))
        self._attach_routes(session, k, raw.sim_time_ns)
        while raw.outcome is None:
            writer.submit(self._build_and_write, session, raw)
            raw = session.step_raw(None)
        return self._last_tick(session, raw, writer)

    def _build_and_write(self, session: Session, raw: RawTick, held: int | None = None, version: int = -1) -> None:
        """A tick built and written on the writer thread; ``held``: the driver's action, held on this tick."""
        tick = session.assemble(raw)
        if held is not None:
            tick.ego.action, tick.ego.action_held, tick.ego.policy_version = held, True, version
        self._write_tick(tick)

    def _last_tick(self, session: Session, raw: RawTick, writer: WriterThread) -> Tick:
        """The episode's last tick, built after all the others (it may repeat the one before), and written."""
        writer.drain()
        tick = session.assemble(raw)
        writer.submit(self._write_tick, tick)
        return tick

    def _attach_routes(self, session: Session, k: int, log_time_ns: int) -> None:
        self._attach(f"episode-{k:04d}.rou.xml", session.plan.routes_xml.encode(), "application/xml", log_time_ns)

    def _write_tick(self, tick: Tick) -> None:
        """Every record of ``tick`` to the file and the sinks; runs on the writer thread."""
        for event in tick.events:
            if event.kind in START_KINDS:
                self._emit(event)
        self._emit(tick.ego)
        self._emit(tick.actors)
        self._emit(tick.tls)
        for event in tick.events:
            if event.kind not in START_KINDS:
                self._emit(event)
        self._counts["ticks"] += 1
        self._counts["actor_states"] += len(tick.actors)
        if self.on_tick:
            self.on_tick(tick)

    def _attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        """An attachment for the MCAP file and every sink that takes attachments (``attach``)."""
        if self._writer:
            self._writer.add_attachment(name, data, media_type, log_time_ns=log_time_ns)
        for sink in self.sinks:
            sink.attach(name, data, media_type, log_time_ns)

    def _emit(self, record: codec.Record) -> None:
        payload = codec.encode(record)
        channel = codec.channel_of(record)
        if self._writer:
            self._writer.write(channel, record.sim_time_ns, payload)
        for sink in self.sinks:
            sink.send(channel, record, payload)
        self._counts["messages"] += 1

    def _run_config(self, net_sha: str, build_cmd: Sequence[str], net_name: str) -> dict[str, Any]:
        """The deterministic part of the run's description (carried by the run_start event)."""
        from drivelog.version import __version__

        cfg = self.config
        return {
            "scenario": cfg.scenario, "driver": cfg.driver, "driver_name": self.driver.name,
            "driver_version": self.driver.version, "seed": cfg.seed, "episodes": cfg.episodes,
            "session": asdict(cfg.session), "network": {"file": net_name, "sha256": net_sha,
                                                        "build_command": list(build_cmd)},
            "episode_seed": "seed * 1000 + episode", "sumo_version": sumo_version(),
            "drivelog_version": __version__, "format_version": codec.FORMAT_VERSION,
            **({"episodes_played": list(cfg.only_episodes)} if cfg.only_episodes else {}),
        }

    def _provenance(self, run_id: str, run_start: dict[str, Any]) -> dict[str, Any]:
        """Run id plus what differs between identical runs (wall clock, host): MCAP metadata, Kafka headers."""
        return {"run_id": run_id, **run_start, "created_at_ns": time.time_ns(), "host": socket.gethostname(),
                "python": sys.version.split()[0], "platform": platform.platform()}
