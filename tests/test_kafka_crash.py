"""A broker killed with SIGKILL mid-recording and restarted: the recording finishes, nothing is lost or doubled.

Runs its own broker (other ports, in ``tmp_path``), never CI's; needs java and the Kafka jars (or mvn).
"""

from __future__ import annotations

import shutil
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivelog.ingest.kafka import broker
from drivelog.ingest.kafka.archiver import ArchiverConfig
from drivelog.ingest.kafka.broker import BrokerConfig
from drivelog.ingest.kafka.client import KafkaConfig
from drivelog.ingest.kafka.sink import KafkaPublisher, KafkaRunSink
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig, Tick
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile

from .support.kafka import ArchiverThread, assert_same_run, unique, wait_for


@pytest.fixture
def own_broker(tmp_path: Path) -> Iterator[BrokerConfig]:
    if shutil.which("java") is None:
        pytest.skip("java is not installed")
    port, controller_port = broker.free_port_pair(25092)  # below the ephemeral range: a restart can rebind it
    config = BrokerConfig(data_dir=tmp_path / "kafka", port=port, controller_port=controller_port)
    if shutil.which("mvn") is None and not broker.jars_ready(config):
        pytest.skip("mvn is not installed and the Kafka jar cache is empty")
    try:
        broker.start(config)
        yield config
    finally:
        broker.stop(config)


@pytest.mark.slow
def test_broker_sigkill_mid_recording_loses_and_doubles_nothing(tmp_path: Path, own_broker: BrokerConfig) -> None:
    kafka = KafkaConfig(bootstrap=own_broker.bootstrap, topic_prefix=f"{unique('drivelog.crash')}.")
    restarted: list[BaseException | float] = []

    def restart() -> None:
        try:
            time.sleep(0.5)
            restarted.append(broker.start(own_broker).ready_s)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            restarted.append(exc)

    restarter = threading.Thread(target=restart, daemon=True)
    killed_at: list[int] = []

    def on_tick(tick: Tick) -> None:
        time.sleep(0.025)  # ~2x real time, so the stream spans the outage and the restart
        if not killed_at and tick.ego.step == 30:
            assert broker.kill(own_broker)
            killed_at.append(tick.ego.step)
            restarter.start()

    config = RunConfig(scenario="urban", driver="idm", seed=9, episodes=2, session=SessionConfig(max_steps=150),
                       run_id=unique("crash-"))
    with KafkaPublisher(kafka) as publisher:
        recorded = Recorder(Home(tmp_path / "car"), config, make_driver("idm"), sinks=[KafkaRunSink(publisher)],
                            on_tick=on_tick).record()
    restarter.join(120)
    assert killed_at == [30] and restarted and isinstance(restarted[0], float), restarted
    assert recorded.path is not None

    worker = ArchiverThread(tmp_path / "lake", ArchiverConfig(kafka=kafka, group=unique("g-")))
    archived = tmp_path / "lake" / "runs" / f"{config.run_id}.mcap"
    try:
        wait_for(archived.exists, 90, "the archived file")
    finally:
        stats = worker.stop()
    assert_same_run(recorded.path, archived)
    extra = 2 + len(recorded.episodes) + 1  # info, network + route file per episode, end
    assert stats.consumed == recorded.messages + extra  # Kafka itself holds each message once
    assert stats.runs[0].duplicates == 0 and stats.skipped == Counter()
    with RunFile(archived) as run_file:
        ticks = Counter((r.episode, r.step) for _c, r in run_file.records([Channel.EGO]))
    assert set(ticks.values()) == {1} and len(ticks) == recorded.ticks  # every tick exactly once
