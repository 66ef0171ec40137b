"""Live ingest to Kafka and the archiver: unit tests (no broker) and integration tests against the real broker.

The ``kafka`` tests use ``$DRIVELOG_KAFKA`` (CI's broker) with topics of their own (``drivelog.t<random>.``),
deleted afterwards. Tests that kill a broker live in ``test_kafka_crash.py`` and start their own.
"""

from __future__ import annotations

import io
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivelog.errors import ConfigError
from drivelog.ingest.kafka.archiver import ArchiverConfig
from drivelog.ingest.kafka.client import KafkaConfig, Producer, ensure_topics
from drivelog.ingest.kafka.consumer import Received
from drivelog.ingest.kafka.messages import Skip, parse_channel_message
from drivelog.ingest.kafka.sink import CHANNEL_HEADERS, KafkaPublisher, KafkaRunSink, publish_run_file, topics
from drivelog.ingest.kafka.spool import MESSAGE, Entry, read_entries
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig, Tick
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home

from .support import record_run, run_cli
from .support.kafka import (
    ArchiverThread,
    assert_same_run,
    ci_kafka,
    per_channel,
    unique,
    wait_for,
    write_order,
)


@pytest.fixture
def kafka() -> Iterator[KafkaConfig]:
    """The CI broker (``$DRIVELOG_KAFKA``) with this test's own topics, deleted afterwards."""
    yield from ci_kafka()


def _closed_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# --- unit tests: no broker ------------------------------------------------------------------------------------


def test_config_rejects_bad_bootstrap_and_reserved_options() -> None:
    with pytest.raises(ConfigError, match="--kafka"):
        KafkaConfig(bootstrap="no-port-here")
    with pytest.raises(ConfigError, match="-X"):
        KafkaConfig(bootstrap="127.0.0.1:9092", options={"enable.idempotence": "false"})
    with pytest.raises(ConfigError, match="--topic-prefix"):
        KafkaConfig(bootstrap="127.0.0.1:9092", topic_prefix="bad prefix/")
    config = KafkaConfig(bootstrap="a:1,b:2", options={"security.protocol": "SASL_SSL"})
    assert config.producer_settings()["security.protocol"] == "SASL_SSL"
    assert config.producer_settings()["enable.idempotence"] is True and config.topic("ego") == "drivelog.ego"


def test_spool_reads_whole_records_and_ignores_a_torn_tail() -> None:
    entries = [Entry(MESSAGE, Channel.ACTORS, seq=i, log_time_ns=i * 50_000_000, publish_time_ns=7, episode=1,
                     step=i, data=bytes([i]) * (100 + i)) for i in range(1, 6)]
    blob = b"".join(e.encode() for e in entries)
    torn = blob + entries[0].encode()[:-3]
    got = [e for e, _offset in read_entries(io.BytesIO(torn))]
    assert got == entries
    corrupt = bytearray(blob)
    corrupt[len(entries[0].encode()) + 40] ^= 0xFF  # a flipped bit in the second record: stop before it
    assert [e for e, _ in read_entries(io.BytesIO(bytes(corrupt)))] == entries[:1]


def _received(headers: dict[str, bytes], value: bytes, topic: str = "drivelog.ego") -> Received:
    return Received(topic, 0, 0, b"k", value, headers, 0, 0)


def test_contract_violations_are_named() -> None:
    ego = codec.Ego(episode=2, step=5, sim_time_ns=250_000_000)
    payload = codec.encode(ego)
    good = {"run_id": b"r1", "episode": b"2", "step": b"5", "sim_time_ns": b"250000000", "wall_time_ns": b"1",
            "schema": b"drivelog.v1.Ego", "encoding": b"protobuf", "format": codec.FORMAT_VERSION.encode(),
            "seq": b"9"}
    assert set(good) == set(CHANNEL_HEADERS)
    run_id, entry = parse_channel_message(Channel.EGO, _received(good, payload))
    assert (run_id, entry.seq, entry.episode, entry.step, entry.data) == ("r1", 9, 2, 5, payload)
    cases = {
        "missing headers": ({k: v for k, v in good.items() if k != "seq"}, payload),
        "wrong encoding": ({**good, "encoding": b"json"}, payload),
        "wrong schema": ({**good, "schema": b"drivelog.v1.Tls"}, payload),
        "undecodable payload": (good, b"\xff\xff\xff\xff"),
        "headers disagree with payload": ({**good, "step": b"6"}, payload),
        "bad run id": ({**good, "run_id": b"../etc"}, payload),
        "bad headers": ({**good, "episode": b"two"}, payload),
    }
    for reason, (headers, value) in cases.items():
        with pytest.raises(Skip, match=re.escape(reason)):
            parse_channel_message(Channel.EGO, _received(headers, value))


def test_no_mcap_needs_kafka(tmp_path: Path) -> None:
    done = run_cli("record", "--no-mcap", "--home", str(tmp_path), timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "--kafka" in done.stderr
    assert not list(tmp_path.glob("runs/*.mcap"))


@pytest.mark.parametrize("verb", ["record", "archive"])
def test_unreachable_bootstrap_fails_by_its_connect_timeout(tmp_path: Path, verb: str) -> None:
    """No wall-clock bound (a loaded machine is slow): a client that waited forever instead of giving up at
    its connect timeout runs into run_cli's timeout and fails the test."""
    bootstrap = f"127.0.0.1:{_closed_port()}"
    done = run_cli(verb, "--kafka", bootstrap, "--home", str(tmp_path), "--quiet", timeout=240)
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot reach Kafka at {bootstrap}" in lines[0], done.stderr
    assert not list(tmp_path.glob("runs/*.mcap"))


# --- integration: CI's broker ---------------------------------------------------------------------------------


@pytest.mark.kafka
def test_live_recording_archives_to_the_same_file(tmp_path: Path, kafka: KafkaConfig) -> None:
    config = RunConfig(scenario="urban", driver="idm", seed=7, episodes=2, session=SessionConfig(max_steps=60),
                       run_id=unique("live-"))
    with KafkaPublisher(kafka) as publisher:
        recorded = Recorder(Home(tmp_path / "car"), config, make_driver("idm"),
                            sinks=[KafkaRunSink(publisher)]).record()
    assert recorded.path is not None and recorded.messages > 3 * 120
    seen: list[Received] = []
    worker = ArchiverThread(tmp_path / "lake", ArchiverConfig(kafka=kafka, group=unique("g-")))
    worker.archiver.on_receive = seen.extend
    archived = tmp_path / "lake" / "runs" / f"{config.run_id}.mcap"
    try:
        wait_for(archived.exists, 60, "the archived file")
    finally:
        stats = worker.stop()
    assert_same_run(recorded.path, archived)
    assert stats.skipped == Counter() and stats.runs[0].duplicates == 0
    ego = [m for m in seen if m.topic == kafka.topic("ego")]
    assert len(ego) == recorded.ticks
    first = ego[0]
    assert first.key == f"{config.run_id}/{int(first.headers['episode'])}".encode()
    assert first.headers["schema"] == b"drivelog.v1.Ego" and first.headers["encoding"] == b"protobuf"
    assert first.headers["run_id"] == config.run_id.encode()
    # an episode's messages share one partition, in step order
    for episode in (0, 1):
        mine = [m for m in ego if m.headers["episode"] == str(episode).encode()]
        assert len({m.partition for m in mine}) == 1
        assert [int(m.headers["step"]) for m in mine] == list(range(len(mine)))


@pytest.mark.kafka
def test_cli_kafka_only_recording_and_archive(tmp_path: Path, kafka: KafkaConfig) -> None:
    run_id = unique("cli-")
    args = ["--scenario", "urban", "--episodes", "1", "--max-steps", "50", "--seed", "11"]
    env = {"DRIVELOG_KAFKA": ""}
    done = run_cli("record", *args, "--run-id", run_id, "--kafka", kafka.bootstrap, "--no-mcap",
                   "--topic-prefix", kafka.topic_prefix, "--home", str(tmp_path / "car"), "--quiet", env=env)
    assert done.returncode == 0, done.stderr
    assert not list((tmp_path / "car").glob("runs/*.mcap")) and f"run {run_id}" in done.stdout
    archived = run_cli("archive", "--kafka", kafka.bootstrap, "--topic-prefix", kafka.topic_prefix,
                       "--group", unique("g-"), "--until-idle", "3", "--home", str(tmp_path / "lake"), "--quiet")
    assert archived.returncode == 0, archived.stderr
    assert f"run {run_id}:" in archived.stdout and "archived 1 runs" in archived.stderr
    reference = record_run(tmp_path / "ref", seed=11, episodes=1, max_steps=50, run_id=run_id)  # deterministic
    assert reference.path is not None
    out = tmp_path / "lake" / "runs" / f"{run_id}.mcap"
    assert per_channel(out) == per_channel(reference.path) and write_order(out) == write_order(reference.path)


def _produce_junk(kafka: KafkaConfig) -> None:
    ego = codec.encode(codec.Ego(episode=0, step=0, sim_time_ns=0))
    headers = [("run_id", b"junk"), ("episode", b"0"), ("step", b"0"), ("sim_time_ns", b"0"),
               ("wall_time_ns", b"1"), ("schema", b"drivelog.v1.Ego"), ("format", b"1.0"), ("seq", b"1")]
    with Producer(kafka) as producer:
        topic = kafka.topic("ego")
        producer.produce(topic, ego, key=b"junk/0", headers=headers)  # no encoding header
        producer.produce(topic, ego, key=b"junk/0", headers=[*headers, ("encoding", b"json")])
        producer.produce(topic, b"\x0a\xff\xff", key=b"junk/0", headers=[*headers, ("encoding", b"protobuf")])


@pytest.mark.kafka
def test_bad_messages_are_skipped_counted_and_reported(tmp_path: Path, kafka: KafkaConfig, make_run) -> None:
    source = make_run(episodes=1, max_steps=30)
    ensure_topics(kafka, topics(kafka))
    _produce_junk(kafka)
    with KafkaPublisher(kafka) as publisher:
        publish_run_file(publisher, source.path)
    _produce_junk(kafka)  # after the run too: the archiver keeps going either way
    done = run_cli("archive", "--kafka", kafka.bootstrap, "--topic-prefix", kafka.topic_prefix, "--group",
                   unique("g-"), "--until-idle", "3", "--home", str(tmp_path / "lake"), "--quiet")
    assert done.returncode == 0, done.stderr
    assert "skipped 6 (missing headers 2, undecodable payload 2, wrong encoding 2)" in done.stderr
    assert_same_run(source.path, tmp_path / "lake" / "runs" / f"{source.run_id}.mcap")


@pytest.mark.kafka
def test_two_archivers_in_one_group_split_the_partitions(tmp_path: Path, kafka: KafkaConfig, make_run) -> None:
    source = make_run(episodes=3, max_steps=20)
    run_ids = [unique(f"split{i}-") for i in range(4)]  # 4 runs x 3 episodes: 12 keys over 6 partitions
    group, lake = unique("g-"), tmp_path / "lake"
    ensure_topics(kafka, topics(kafka))
    workers = [ArchiverThread(lake, ArchiverConfig(kafka=kafka, group=group)) for _ in range(2)]
    try:
        total = 6 * len(topics(kafka))
        wait_for(lambda: all(w.archiver.assignment for w in workers)
                 and sum(len(w.archiver.assignment) for w in workers) == total, 60, "both members assigned")
        a, b = (w.archiver.assignment for w in workers)
        assert not a & b
        with KafkaPublisher(kafka) as publisher:
            for run_id in run_ids:
                publish_run_file(publisher, source.path, run_id=run_id)
        wait_for(lambda: all((lake / "runs" / f"{r}.mcap").exists() for r in run_ids), 60, "4 archived runs")
    finally:
        stats = [w.stop() for w in workers]
    assert all(s.consumed > 0 for s in stats), [s.consumed for s in stats]
    extra = 2 + len(source.episodes) + 1  # info, network + one route file per episode, end
    assert sum(s.consumed for s in stats) == len(run_ids) * (source.messages + extra)
    assert sorted(r.run_id for s in stats for r in s.runs) == sorted(run_ids)
    for run_id in run_ids:
        assert_same_run(source.path, lake / "runs" / f"{run_id}.mcap", run_id=run_id)


@pytest.mark.kafka
def test_archiver_killed_mid_stream_resumes_exactly_once(tmp_path: Path, kafka: KafkaConfig) -> None:
    run_id, group, lake = unique("resume-"), unique("g-"), tmp_path / "lake"
    ensure_topics(kafka, topics(kafka))
    cmd = [sys.executable, "-m", "drivelog", "archive", "--kafka", kafka.bootstrap, "--topic-prefix",
           kafka.topic_prefix, "--group", group, "--home", str(lake), "--quiet"]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for((lake / "archive" / "spool").is_dir, 60, "the first archiver to start")
    killed = {"done": False}

    def kill_when_spooling(tick: Tick) -> None:
        time.sleep(0.015)  # ~3x real time: the archiver consumes while the run is still being recorded
        if killed["done"] or tick.ego.step < 20:
            return
        if any(p.stat().st_size > 0 for p in lake.glob("archive/spool/*/part-*.spool")):
            first.send_signal(signal.SIGKILL)
            killed["done"] = True

    config = RunConfig(scenario="urban", driver="idm", seed=5, episodes=2, session=SessionConfig(max_steps=80),
                       run_id=run_id)
    try:
        with KafkaPublisher(kafka) as publisher:
            recorded = Recorder(Home(tmp_path / "car"), config, make_driver("idm"), sinks=[KafkaRunSink(publisher)],
                                on_tick=kill_when_spooling).record()
    finally:
        first.kill()
        first.communicate()
    assert killed["done"] and first.returncode == -signal.SIGKILL
    assert not (lake / "runs" / f"{run_id}.mcap").exists()
    second = subprocess.run([*cmd, "--until-idle", "3"], capture_output=True, text=True, timeout=120, check=False)
    assert second.returncode == 0, second.stderr
    consumed = int(re.search(r"consumed (\d+) messages", second.stderr).group(1))  # type: ignore[union-attr]
    assert consumed < recorded.messages + 5  # it resumed at the last commit instead of starting over
    assert recorded.path is not None
    assert_same_run(recorded.path, lake / "runs" / f"{run_id}.mcap")
