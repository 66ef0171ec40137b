"""The local Kafka broker: unit tests (no broker), tests against CI's broker, and one crash-restart test.

CI starts a broker with ``drivelog kafka up --port 19092 --data-dir "$TMP/kafka"`` and exports
``DRIVELOG_KAFKA=127.0.0.1:19092``; the ``kafka`` tests skip without it. The ``slow`` test runs its own broker
on other ports in ``tmp_path`` and needs java (and mvn, or a filled jar cache).
"""

from __future__ import annotations

import base64
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivelog.errors import ConfigError, KafkaError
from drivelog.ingest.kafka import broker
from drivelog.ingest.kafka.broker import BrokerConfig

from .support.kafka import ci_bootstrap


def _config(tmp_path: Path, cache_dir: Path | None = None) -> BrokerConfig:
    port, controller_port = broker.free_port_pair(29092)
    extra = {"cache_dir": cache_dir} if cache_dir is not None else {}
    return BrokerConfig(data_dir=tmp_path / "kafka", port=port, controller_port=controller_port, **extra)


# --- unit tests: no broker, no java -------------------------------------------------------------------------


def test_server_properties_listen_on_loopback_only(tmp_path: Path) -> None:
    config = BrokerConfig(data_dir=tmp_path, port=29092, controller_port=29093)
    props = dict(
        line.split("=", 1) for line in broker.render_server_properties(config).splitlines() if "=" in line
    )
    assert props["listeners"] == "PLAINTEXT://127.0.0.1:29092,CONTROLLER://127.0.0.1:29093"
    assert props["advertised.listeners"] == props["listeners"]
    assert props["controller.quorum.bootstrap.servers"] == "127.0.0.1:29093"
    assert props["process.roles"] == "broker,controller"
    assert props["node.id"] == "1"
    assert props["controller.listener.names"] == "CONTROLLER"
    assert props["log.dirs"] == str(tmp_path / "data")
    for key in ("offsets.topic.replication.factor", "transaction.state.log.replication.factor",
                "transaction.state.log.min.isr", "share.coordinator.state.topic.replication.factor",
                "share.coordinator.state.topic.min.isr"):
        assert props[key] == "1", key
    assert props["group.initial.rebalance.delay.ms"] == "0"
    text = broker.render_server_properties(config)
    assert "0.0.0.0" not in text and "localhost" not in text


def test_log4j2_config_writes_to_a_file_in_the_data_dir(tmp_path: Path) -> None:
    text = broker.render_log4j2_properties(BrokerConfig(data_dir=tmp_path))
    assert f"appender.file.fileName = {tmp_path / 'server.log'}" in text
    assert "rootLogger.appenderRef.file.ref = FILE" in text


def test_cluster_id_is_a_kafka_uuid() -> None:
    for _ in range(200):
        cluster_id = broker.random_cluster_id()
        assert len(cluster_id) == 22 and not cluster_id.startswith("-")
        assert len(base64.urlsafe_b64decode(cluster_id + "==")) == 16


def test_config_validates_ports(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--port"):
        BrokerConfig(data_dir=tmp_path, port=70000)
    with pytest.raises(ConfigError, match="--controller-port"):
        BrokerConfig(data_dir=tmp_path, port=29092, controller_port=29092)
    assert BrokerConfig(data_dir=Path("rel")).data_dir.is_absolute()


def test_missing_java_is_a_clear_kafka_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    with pytest.raises(KafkaError, match="java not found on PATH: install Java 17"):
        broker.start(_config(tmp_path))


def test_missing_mvn_is_a_clear_kafka_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    with pytest.raises(KafkaError, match="mvn not found on PATH: install Maven"):
        broker.fetch_jars(_config(tmp_path, cache_dir=tmp_path / "cache"))


def test_port_in_use_is_a_clear_kafka_error(tmp_path: Path) -> None:
    config = _config(tmp_path)
    with socket.socket() as squatter:
        squatter.bind((broker.HOST, config.port))
        squatter.listen()
        with pytest.raises(KafkaError, match=f"port {config.port} .* in use .* --port"):
            broker.start(config)


def test_stopped_broker_status_and_stop_are_idempotent(tmp_path: Path) -> None:
    config = _config(tmp_path)
    assert broker.status(config) is None
    assert broker.stop(config) is False and broker.kill(config) is False
    config.data_dir.mkdir(parents=True)
    config.file(broker.PID_FILE).write_text(f"{os.getpid()}\n")  # alive, but not a kafka.Kafka of this dir
    assert broker.status(config) is None
    assert not config.file(broker.PID_FILE).exists()


def test_wait_ready_times_out_on_a_closed_port(tmp_path: Path) -> None:
    config = _config(tmp_path)
    with pytest.raises(KafkaError, match="no Kafka broker answered at .* within 1 s"):
        broker.wait_ready(config.bootstrap, timeout_s=1.0)


# --- integration: the broker CI started ---------------------------------------------------------------------


@pytest.fixture
def bootstrap() -> str:
    return ci_bootstrap()


def _produce(bootstrap: str, topic: str, values: list[bytes]) -> None:
    from confluent_kafka import Producer

    producer = Producer({"bootstrap.servers": bootstrap, "enable.idempotence": True, "acks": "all",
                         "linger.ms": 5})
    failures: list[str] = []

    def on_delivery(err: object, _message: object) -> None:
        if err is not None:
            failures.append(str(err))

    for value in values:
        producer.produce(topic, value, on_delivery=on_delivery)
        producer.poll(0)
    assert producer.flush(30.0) == 0, "messages still queued after flush: lost"
    assert failures == []


def _consume(bootstrap: str, topic: str, count: int, timeout_s: float = 60.0) -> list[bytes]:
    from confluent_kafka import Consumer

    consumer = Consumer({"bootstrap.servers": bootstrap, "group.id": f"test-{uuid.uuid4().hex[:8]}",
                         "auto.offset.reset": "earliest", "enable.auto.commit": False})
    consumer.subscribe([topic])
    values: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    try:
        while len(values) < count and time.monotonic() < deadline:
            message = consumer.poll(0.5)
            if message is not None and message.error() is None:
                values.append(message.value() or b"")
        for _ in range(4):  # anything beyond `count` would be a duplicate
            message = consumer.poll(0.25)
            if message is not None and message.error() is None:
                values.append(message.value() or b"")
    finally:
        consumer.close()
    return values


@pytest.mark.kafka
def test_ci_broker_answers_metadata(bootstrap: str) -> None:
    """The CI broker is a KRaft cluster of one that advertises the address it was started on."""
    from confluent_kafka.admin import AdminClient

    broker.wait_ready(bootstrap, timeout_s=120.0)
    metadata = AdminClient({"bootstrap.servers": bootstrap}).list_topics(timeout=60)
    assert metadata.cluster_id and len(metadata.brokers) == 1
    assert [f"{b.host}:{b.port}" for b in metadata.brokers.values()] == [bootstrap]


@pytest.mark.kafka
def test_ci_broker_round_trips_messages_in_order(bootstrap: str) -> None:
    from confluent_kafka.admin import AdminClient, NewTopic

    topic = f"drivelog.test-{uuid.uuid4().hex[:8]}"
    admin = AdminClient({"bootstrap.servers": bootstrap})
    admin.create_topics([NewTopic(topic, num_partitions=1, replication_factor=1)])[topic].result(timeout=30)
    values = [f"tick-{i}".encode() for i in range(50)]
    _produce(bootstrap, topic, values)
    assert _consume(bootstrap, topic, len(values)) == values


# --- integration: our own broker, killed and restarted ------------------------------------------------------


@pytest.fixture
def own_broker_config(tmp_path: Path) -> Iterator[BrokerConfig]:
    if shutil.which("java") is None:
        pytest.skip("java is not installed")
    config = _config(tmp_path)
    if shutil.which("mvn") is None and not broker.jars_ready(config):
        pytest.skip("mvn is not installed and the Kafka jar cache is empty")
    try:
        yield config
    finally:
        broker.stop(config)


@pytest.mark.slow
def test_messages_survive_sigkill_and_restart(own_broker_config: BrokerConfig) -> None:
    config = own_broker_config
    first = broker.start(config)
    assert first.started and broker.status(config) is not None
    topic = "drivelog.crash-test"
    values = [f"record-{i:03d}".encode() for i in range(100)]
    _produce(config.bootstrap, topic, values)

    assert broker.kill(config) is True
    assert broker.status(config) is None
    second = broker.start(config)  # same data dir: no re-format, the log is recovered
    assert second.started and second.pid != first.pid

    assert _consume(config.bootstrap, topic, len(values)) == values
    again = broker.start(config)  # idempotent: attaches to the running broker
    assert not again.started and again.pid == second.pid
    assert broker.stop(config) is True and broker.status(config) is None
