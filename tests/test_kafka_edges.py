"""Kafka at the edges (issue 12, item 8): delivery failures, broker outages, incomplete runs, the spool's bound.

- A delivery failure is one line on stderr; the MCAP file is complete and its ``drivelog.kafka`` metadata (and
  ``drivelog doctor``) says how many messages did not reach Kafka.
- An outage during a recording logs one warning when it starts and one with its duration when it ends.
- ``drivelog archive --list-incomplete`` / ``--expire-incomplete AGE`` list and expire incomplete spooled runs.
- ``--spool-max`` bounds the spool: junk runs are dropped with a one-line warning.

Spool and unit tests need no broker. ``kafka`` tests use ``$DRIVELOG_KAFKA``; the outage tests stop and start
a broker of their own (other ports, in a temporary directory), never CI's.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import shutil
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivelog.ingest.kafka import broker
from drivelog.ingest.kafka.archiver import PAST_END, ArchiverConfig
from drivelog.ingest.kafka.broker import BrokerConfig
from drivelog.ingest.kafka.client import KafkaConfig, KafkaDeliveryError, Producer, ensure_topics
from drivelog.ingest.kafka.consumer import Received
from drivelog.ingest.kafka.retention import enforce_spool_bound
from drivelog.ingest.kafka.sink import KafkaPublisher, KafkaRunSink, publish_run_file, topics
from drivelog.ingest.kafka.spool import ATTACHMENT, END, INFO, MESSAGE, Entry, Spool, assemble, read_entries
from drivelog.ingest.recorder import KAFKA_METADATA, Recorder, RunConfig, RunSummary
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig, Tick
from drivelog.store import codec
from drivelog.store.channels import TICK_NS, Channel
from drivelog.store.checks import check_run
from drivelog.store.home import Home
from drivelog.store.mcap_io import RUN_METADATA, RunFile, WriterConfig, decode_metadata

from .support import run_cli
from .support.kafka import ArchiverThread, assert_same_run, ci_kafka, unique, wait_for

HOUR_S = 3600.0


@pytest.fixture
def kafka() -> Iterator[KafkaConfig]:
    """The CI broker (``$DRIVELOG_KAFKA``) with this test's own topics, deleted afterwards."""
    yield from ci_kafka()


@pytest.fixture(scope="module")
def own_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[BrokerConfig]:
    """A broker these tests may stop and start (never CI's)."""
    if shutil.which("java") is None:
        pytest.skip("java is not installed")
    port, controller_port = broker.free_port_pair(27092)  # below the ephemeral range: no client can take it
    config = BrokerConfig(data_dir=tmp_path_factory.mktemp("edges") / "kafka", port=port,
                          controller_port=controller_port, ready_timeout_s=300.0)  # a loaded machine is slow
    if shutil.which("mvn") is None and not broker.jars_ready(config):
        pytest.skip("mvn is not installed and the Kafka jar cache is empty")
    try:
        yield config
    finally:
        broker.stop(config)


def _closed_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _kafka_warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "drivelog.kafka" and r.levelno >= logging.WARNING]


# --- delivery failures: one line, and the file says so ---------------------------------------------------------


def test_unreachable_cluster_mid_stream_is_one_warning_and_one_error(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger="drivelog.kafka")
    producer = Producer(KafkaConfig(bootstrap=f"127.0.0.1:{_closed_port()}", message_timeout_s=2))
    for step in range(5):
        producer.produce("drivelog.ego", b"payload", b"run/0", [("step", b"%d" % step)])
    with pytest.raises(KafkaDeliveryError) as failure:
        producer.flush(60)
    assert (failure.value.undelivered, failure.value.sent) == (5, 5)
    assert str(failure.value).startswith("5 of 5 messages not delivered to Kafka at 127.0.0.1:")
    assert "\n" not in str(failure.value) and "timed out" in failure.value.reason
    warnings = _kafka_warnings(caplog)
    assert len(warnings) == 1 and "is unreachable" in warnings[0], warnings  # librdkafka repeats; we do not


class _NoCallbacks:
    """A librdkafka producer whose flush serves no callbacks (nothing was queued)."""

    def __init__(self, real: object) -> None:
        self.real = real

    def flush(self, _timeout: float) -> int:
        return 0


def test_an_outage_is_two_warnings_however_often_the_broker_drops_out(caplog: pytest.LogCaptureFixture) -> None:
    """librdkafka's callbacks, as a flapping broker fires them: down, a delivery, down again, deliveries."""
    from confluent_kafka import KafkaError as RdKafkaError

    caplog.set_level(logging.WARNING, logger="drivelog.kafka")
    producer = Producer(KafkaConfig(bootstrap=f"127.0.0.1:{_closed_port()}"))
    down = RdKafkaError(RdKafkaError._ALL_BROKERS_DOWN, "1/1 brokers are down")
    for _ in range(3):  # librdkafka repeats "all brokers down" while it lasts, and a restarted broker relapses
        producer._on_client_error(down)
        producer._on_client_error(down)
        producer._on_delivery(None, None)
    assert len(_kafka_warnings(caplog)) == 1 and producer.outages == 1
    # the final flush reports the outage over; librdkafka's own flush is stubbed so that its real "brokers down"
    # callbacks for the closed port (which arrive when they like) cannot start a new outage mid-flush
    producer._producer = _NoCallbacks(producer._producer)  # type: ignore[assignment]
    producer.flush(5)
    warnings = _kafka_warnings(caplog)
    assert len(warnings) == 2 and re.fullmatch(r"Kafka at \S+ is reachable again after \d+\.\d s unreachable",
                                               warnings[1]), warnings
    producer.SETTLE_S = 0.0  # type: ignore[misc]  # and without a flush, once acknowledgements settle
    producer._on_client_error(down)
    producer._on_delivery(None, None)
    producer._on_delivery(None, None)
    assert len(_kafka_warnings(caplog)) == 4 and producer.outages == 2


def test_record_prints_kafka_warnings_as_one_line_each(capsys: pytest.CaptureFixture[str]) -> None:
    from drivelog.commands.record import _kafka_warnings as cli_warnings

    with cli_warnings():
        logging.getLogger("drivelog.kafka").warning("Kafka at %s is unreachable", "h:1")
        logging.getLogger("drivelog.kafka").debug("not shown")
    logging.getLogger("drivelog.kafka").warning("after the recording: not this command's")
    assert capsys.readouterr().err == "drivelog record: warning: Kafka at h:1 is unreachable\n"


def _tiny_topics(kafka: KafkaConfig, max_message_bytes: int) -> None:
    """Create the run's topics with a message limit the broker enforces: every batch over it is refused."""
    from confluent_kafka.admin import AdminClient, NewTopic

    admin = AdminClient({"bootstrap.servers": kafka.bootstrap})
    futures = admin.create_topics([NewTopic(t, num_partitions=1, replication_factor=1,
                                            config={"max.message.bytes": str(max_message_bytes)})
                                   for t in topics(kafka)])
    for future in futures.values():
        future.result(timeout=30)


@pytest.mark.kafka
def test_delivery_failure_is_one_line_and_the_complete_file_records_it(tmp_path: Path,
                                                                         kafka: KafkaConfig) -> None:
    _tiny_topics(kafka, 300)
    run_id, home = unique("refused-"), tmp_path / "car"
    done = run_cli("record", "--episodes", "1", "--max-steps", "40", "--run-id", run_id, "--kafka", kafka.bootstrap,
                   "--topic-prefix", kafka.topic_prefix, "--home", str(home), "--quiet")
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    match = re.match(r"drivelog record: error: (\d+) of (\d+) messages not delivered to Kafka at (\S+): "
                     r"Broker: Message size too large; the MCAP file (\S+) is complete", lines[0])
    assert match, lines[0]
    undelivered, sent = int(match.group(1)), int(match.group(2))
    path = home / "runs" / f"{run_id}.mcap"
    assert match.group(3) == kafka.bootstrap and match.group(4) == str(path) and 0 < undelivered <= sent
    assert f"run {run_id}" in done.stdout

    report = check_run(path)  # the recording itself is whole: every tick, the run_end, the summary
    assert report.ok and report.ticks == 40 and report.episodes_ended == 1, report.problems
    with RunFile(path) as run_file:
        meta = decode_metadata(run_file.metadata()[KAFKA_METADATA])
    assert meta == {"complete": False, "undelivered": undelivered, "sent": sent, "bootstrap": kafka.bootstrap,
                    "topic_prefix": kafka.topic_prefix, "error": "Broker: Message size too large"}

    doctor = run_cli("doctor", run_id, "--home", str(home))
    assert doctor.returncode == 0, doctor.stderr  # the file is healthy; its Kafka copy is not
    assert f"kafka copy incomplete: {undelivered} of {sent} messages not delivered to {kafka.bootstrap}" \
        in doctor.stdout
    assert f"--topic-prefix {kafka.topic_prefix}" in doctor.stdout
    as_json = json.loads(run_cli("doctor", run_id, "--home", str(home), "--json").stdout)
    assert as_json["ok"] is True and as_json["kafka"]["undelivered"] == undelivered


# --- broker outages during a recording (own broker) ------------------------------------------------------------


def _record(home: Path, kafka: KafkaConfig, run_id: str, on_tick: object) -> RunSummary:
    config = RunConfig(scenario="urban", driver="idm", seed=3, episodes=2, session=SessionConfig(max_steps=150),
                       run_id=run_id)
    with KafkaPublisher(kafka) as publisher:
        return Recorder(Home(home), config, make_driver("idm"), sinks=[KafkaRunSink(publisher)],
                        on_tick=on_tick).record()  # type: ignore[arg-type]


@pytest.mark.slow
def test_outage_during_recording_warns_when_it_starts_and_when_it_ends(
        tmp_path: Path, own_broker: BrokerConfig, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="drivelog.kafka")
    broker.start(own_broker)
    kafka = KafkaConfig(bootstrap=own_broker.bootstrap, topic_prefix=f"{unique('drivelog.outage')}.",
                        message_timeout_s=600)  # generous: the restart on a loaded machine must not lose any
    restarted: list[BaseException | None] = []

    def restart_once_the_outage_is_reported() -> None:
        try:
            wait_for(lambda: _kafka_warnings(caplog), 300, "the outage warning")
            broker.start(own_broker)
            restarted.append(None)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            restarted.append(exc)

    restarter = threading.Thread(target=restart_once_the_outage_is_reported, daemon=True)
    stopped = threading.Event()

    def on_tick(tick: Tick) -> None:
        time.sleep(0.01)
        if tick.ego.episode == 0 and tick.ego.step == 20 and not stopped.is_set():
            assert broker.stop(own_broker)
            stopped.set()
            restarter.start()

    recorded = _record(tmp_path / "car", kafka, unique("outage-"), on_tick)
    restarter.join(600)
    assert restarted == [None], restarted
    warnings = _kafka_warnings(caplog)
    assert len(warnings) == 2, warnings
    assert warnings[0].startswith(f"Kafka at {kafka.bootstrap} is unreachable (all brokers down)")
    assert re.fullmatch(rf"Kafka at {re.escape(kafka.bootstrap)} is reachable again after \d+\.\d s unreachable",
                        warnings[1]), warnings[1]
    assert recorded.path is not None
    with RunFile(recorded.path) as run_file:
        assert KAFKA_METADATA not in run_file.metadata()  # everything arrived: the file is the plain one


@pytest.mark.slow
def test_broker_gone_for_good_fails_once_and_never_loses_the_file(
        tmp_path: Path, own_broker: BrokerConfig, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="drivelog.kafka")
    broker.start(own_broker)
    kafka = KafkaConfig(bootstrap=own_broker.bootstrap, topic_prefix=f"{unique('drivelog.gone')}.",
                        message_timeout_s=3)
    stopped = threading.Event()

    def on_tick(tick: Tick) -> None:
        time.sleep(0.005)
        if tick.ego.episode == 0 and tick.ego.step == 20 and not stopped.is_set():
            assert broker.stop(own_broker)
            stopped.set()

    run_id = unique("gone-")
    try:
        with pytest.raises(KafkaDeliveryError) as failure:
            _record(tmp_path / "car", kafka, run_id, on_tick)
    finally:
        broker.start(own_broker)  # for whoever comes next
    assert stopped.is_set() and failure.value.undelivered > 0 and "\n" not in str(failure.value)
    path = tmp_path / "car" / "runs" / f"{run_id}.mcap"
    report = check_run(path)
    assert report.ok and report.episodes_ended == 2, report.problems  # SUMO went on to the end
    with RunFile(path) as run_file:
        meta = decode_metadata(run_file.metadata()[KAFKA_METADATA])
    assert meta["complete"] is False and meta["undelivered"] == failure.value.undelivered
    assert "timed out" in meta["error"]
    warnings = _kafka_warnings(caplog)
    assert len(warnings) == 1 and "is unreachable" in warnings[0], warnings


# --- the spool: listing and expiring incomplete runs ----------------------------------------------------------


def _spool_run(spool: Spool, run_id: str, source: Path, *, messages: int | None, info: bool = True,
               age_s: float = 0.0) -> int:
    """Spool the first ``messages`` messages of ``source`` (all when None), its attachments and, unless
    ``info`` is False, its metadata, as an archiver would (hints included), without an end record; then
    make the run look ``age_s`` old. Returns the messages spooled."""
    writer = spool.part_writer(run_id)
    with RunFile(source) as run_file:
        if info:
            writer.append(Entry(INFO, data=json.dumps({**run_file.run_info(), "run_id": run_id}).encode()))
        for index, (name, data) in enumerate(run_file.attachments().items()):
            writer.append(Entry(ATTACHMENT, meta={"name": name, "media_type": "application/xml",
                                                  "log_time_ns": 0, "index": index, "part": 0, "parts": 1,
                                                  "after_seq": 0}, data=data))
        ordered = sorted(run_file.messages(), key=lambda m: m.sequence)[:messages]
        for seq, msg in enumerate(ordered, start=1):
            record = codec.decode(msg.channel, msg.data)
            writer.append(Entry(MESSAGE, msg.channel, seq, msg.log_time_ns, msg.publish_time_ns, record.episode,
                                record.step, data=msg.data))
    writer.close()
    if info:
        spool.mark_info(run_id)
    when = time.time() - age_s
    for path in [spool.run_dir(run_id), *spool.run_dir(run_id).iterdir()]:
        os.utime(path, (when, when))
    return len(ordered)


def test_list_and_expire_incomplete_runs(tmp_path: Path, make_run) -> None:
    source = make_run(episodes=1, max_steps=30)
    home = tmp_path / "lake"
    spool = Spool(home / "archive", "test")
    kept = _spool_run(spool, "stalled-run", source.path, messages=50, age_s=3 * HOUR_S)
    _spool_run(spool, "junk-run", source.path, messages=5, info=False, age_s=3 * HOUR_S)
    _spool_run(spool, "live-run", source.path, messages=20, age_s=0)

    listed = run_cli("archive", "--list-incomplete", "--home", str(home), env={"DRIVELOG_KAFKA": ""})
    assert listed.returncode == 0, listed.stderr
    rows = [line.split("\t") for line in listed.stdout.splitlines()]
    assert [row[0] for row in rows] == ["junk-run", "live-run", "stalled-run"]
    assert rows[0][3] == "no run metadata" and rows[2][3] == "no end record yet" and rows[2][2] == "idle 3.0 h"
    assert "3 incomplete runs" in listed.stderr

    expired = run_cli("archive", "--list-incomplete", "--expire-incomplete", "2h", "--home", str(home))
    assert expired.returncode == 0, expired.stderr
    first = expired.stdout.splitlines()[0]
    assert first.startswith("expired 2 incomplete runs (nothing spooled for 2.0 h or more): finalised 1: "
                            "stalled-run ("), first
    assert "dropped 1: junk-run (" in first and "lacks run metadata" in first
    assert [line.split("\t")[0] for line in expired.stdout.splitlines()[1:]] == ["live-run"]

    out = home / "runs" / "stalled-run.mcap"  # finalised: what arrived, in order, byte for byte
    with RunFile(source.path) as a, RunFile(out) as b:
        expected = [(m.channel, m.data) for m in sorted(a.messages(), key=lambda m: m.sequence)[:kept]]
        assert [(m.channel, m.data) for m in sorted(b.messages(), key=lambda m: m.sequence)] == expected
        assert b.attachments() == a.attachments()
        assert decode_metadata(b.metadata()[RUN_METADATA])["run_id"] == "stalled-run"
        archive_meta = b.metadata()["drivelog.archive"]
    assert archive_meta["incomplete"] == f"its end record ({kept} messages so far)"
    assert "no run_end event (recording did not finish)" in check_run(out).problems
    assert spool.is_done("stalled-run") and not spool.run_dir("junk-run").exists()
    assert not (home / "runs" / "junk-run.mcap").exists() and spool.run_dir("live-run").exists()


@pytest.mark.parametrize(("flag", "value"), [("--expire-incomplete", "soon"), ("--spool-max", "0"),
                                             ("--spool-max", "12 parsecs")])
def test_bad_spool_flags_are_one_line(tmp_path: Path, flag: str, value: str) -> None:
    done = run_cli("archive", "--list-incomplete", flag, value, "--home", str(tmp_path))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and flag in done.stderr
    assert not (tmp_path / "archive").exists()


def test_spool_bound_drops_junk_first(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "archive", "test")
    blob = b"j" * 10_000
    sizes = {}
    for i, (run_id, info, age_s) in enumerate([("junk-old", False, 300), ("junk-new", False, 10),
                                               ("real-idle", True, 600), ("real-live", True, 0)]):
        writer = spool.part_writer(run_id)
        if info:
            writer.append(Entry(INFO, data=b"{}"))
            spool.mark_info(run_id)
        for part in range(3):
            writer.append(Entry(ATTACHMENT, meta={"index": 0, "part": part, "parts": 9, "name": "x",
                                                  "media_type": "x", "log_time_ns": 0, "after_seq": 0},
                                data=blob * (i + 1)))
        writer.close()
        when = time.time() - age_s
        for path in [spool.run_dir(run_id), *spool.run_dir(run_id).iterdir()]:
            os.utime(path, (when, when))
        sizes[run_id] = sum(p.stat().st_size for p in spool.run_dir(run_id).iterdir())
    total = sum(sizes.values())
    assert enforce_spool_bound(spool, total) == (total, [])  # at the bound: nothing to do

    bound = int((sizes["real-idle"] + sizes["real-live"]) / 0.9) + 1000  # dropping to 90% keeps both real runs
    left, dropped = enforce_spool_bound(spool, bound)
    assert [r.run_id for r in dropped] == ["junk-old", "junk-new"]  # no run metadata first, oldest first
    assert {r.missing for r in dropped} == {"run metadata"} and "over its bound" in dropped[0].reason
    assert left == sizes["real-idle"] + sizes["real-live"] <= 0.9 * bound
    assert [r.run_id for r in spool.runs()] == ["real-idle", "real-live"]

    left, dropped = enforce_spool_bound(spool, sizes["real-live"])  # the bound is a bound: real runs go too
    assert [r.run_id for r in dropped] == ["real-idle", "real-live"] and left == 0


def test_spool_bound_keeps_a_run_whose_metadata_is_still_in_flight(tmp_path: Path) -> None:
    """Topics are consumed in no fixed order: a real run's telemetry can be spooled before its metadata, which
    waits behind a flood on the metadata topic. Junk without telemetry goes first, however recent."""
    spool = Spool(tmp_path / "archive", "test")
    sizes = {}
    for run_id, telemetry, age_s in [("real-early", True, 600), ("junk-late", False, 0)]:
        writer = spool.part_writer(run_id)
        if telemetry:
            writer.append(Entry(MESSAGE, seq=1, data=b"t" * 20_000))
            spool.mark_data(run_id)
        else:
            writer.append(Entry(ATTACHMENT, meta={"index": 0, "part": 0, "parts": 9, "name": "x",
                                                  "media_type": "x", "log_time_ns": 0, "after_seq": 0},
                                data=b"j" * 20_000))
        writer.close()
        when = time.time() - age_s
        for path in [spool.run_dir(run_id), *spool.run_dir(run_id).iterdir()]:
            os.utime(path, (when, when))
        sizes[run_id] = sum(p.stat().st_size for p in spool.run_dir(run_id).iterdir())
    left, dropped = enforce_spool_bound(spool, int(sizes["real-early"] / 0.9) + 100)
    assert [r.run_id for r in dropped] == ["junk-late"]  # by idle time alone, real-early would have gone
    assert [r.run_id for r in spool.runs()] == ["real-early"] and spool.runs()[0].has_data


def test_part_writer_starts_a_new_file_when_its_run_was_removed(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "archive", "a")
    writer = spool.part_writer("r1")
    first, second = (Entry(MESSAGE, None, seq, data=b"x" * seq) for seq in (1, 2))
    writer.append(first)
    writer.sync()
    assert spool.drop("r1") and not spool.run_dir("r1").exists()  # another archiver dropped the run
    writer.append(second)
    writer.sync()
    with open(writer.path, "rb") as f:
        assert [e for e, _offset in read_entries(f)] == [second]
    writer.close()


def test_a_written_out_descriptor_stays_valid_for_its_fsync_until_close(tmp_path: Path) -> None:
    """The archiver's fsync thread may still hold the descriptor of a batch when the next batch finds the run
    removed and starts a new file: the old descriptor must not be closed (or reused) under it."""
    spool = Spool(tmp_path / "archive", "a")
    writer = spool.part_writer("r1")
    writer.append(Entry(MESSAGE, None, 1, data=b"x"))
    old_fd = writer.write_out()
    assert old_fd is not None and writer.write_out() is None  # nothing queued: nothing to fsync
    assert spool.drop("r1")
    writer.append(Entry(MESSAGE, None, 2, data=b"y"))
    new_fd = writer.write_out()
    assert new_fd is not None and new_fd != old_fd
    os.fsync(old_fd)  # still open: the pending fsync of the first batch succeeds
    os.fsync(new_fd)
    writer.close()
    with open(writer.path, "rb") as f:
        assert [e.seq for e, _offset in read_entries(f)] == [2]


# --- the archiver: expiry and the bound while consuming (CI broker) -------------------------------------------


def _produce_junk_attachments(kafka: KafkaConfig, runs: int, part_bytes: int) -> None:
    """Attachment parts of runs that never send metadata or an end: what a foreign producer could flood."""
    with Producer(kafka) as producer:
        for i in range(runs):
            run_id = f"junk-{i:03d}"
            producer.produce(kafka.topic("runmeta"), os.urandom(part_bytes), run_id.encode(), [
                ("run_id", run_id.encode()), ("meta", b"attachment"), ("name", b"x.bin"),
                ("media_type", b"application/octet-stream"), ("log_time_ns", b"0"), ("index", b"0"),
                ("part", b"0"), ("parts", b"2"), ("after_seq", b"0")])


@pytest.mark.kafka
def test_archiver_expires_stalled_runs_and_keeps_its_spool_under_the_bound(tmp_path: Path, kafka: KafkaConfig,
                                                                            make_run) -> None:
    source = make_run(episodes=1, max_steps=30)
    lake = tmp_path / "lake"
    _spool_run(Spool(lake / "archive", "earlier"), "stalled-run", source.path, messages=40, age_s=2 * HOUR_S)
    bound = 4 * source.path.stat().st_size  # room for the real run (uncompressed in the spool) several times
    ensure_topics(kafka, topics(kafka))
    _produce_junk_attachments(kafka, runs=40, part_bytes=bound // 10)  # 4x the bound, never complete
    with KafkaPublisher(kafka) as publisher:
        publish_run_file(publisher, source.path, run_id="zz-real-run")
    done = run_cli("archive", "--kafka", kafka.bootstrap, "--topic-prefix", kafka.topic_prefix, "--group",
                   unique("g-"), "--until-idle", "3", "--home", str(lake), "--quiet", "--expire-incomplete",
                   "1h", "--spool-max", str(bound))
    assert done.returncode == 0, done.stderr
    lines = done.stderr.strip().splitlines()
    assert "Traceback" not in done.stderr
    expired = [line for line in lines if line.startswith("drivelog archive: expired 1 incomplete runs")]
    assert len(expired) == 1 and "finalised 1: stalled-run" in expired[0], done.stderr
    bounded = [line for line in lines if "spool over its bound" in line]
    assert bounded and all("(--spool-max)" in line and "dropped" in line and "lacks run metadata" in line
                           for line in bounded)
    assert "zz-real-run" not in "".join(bounded)  # junk (no metadata) went first
    assert "run zz-real-run:" in done.stdout and "archived 1 runs" in done.stderr, done.stderr
    assert_same_run(source.path, lake / "runs" / "zz-real-run.mcap", run_id="zz-real-run")
    assert (lake / "runs" / "stalled-run.mcap").exists()
    spooled = sum(p.stat().st_size for p in (lake / "archive" / "spool").rglob("*") if p.is_file())
    assert spooled <= bound


# ------------------------------------------------------------- a forged message past the run's end (issue 33)
def _forged_tick(source: Path) -> tuple[codec.Record, bytes, int]:
    """An ego record one tick after the run's last, its payload, and the run's message count N: with seq N+1
    every header of it is right, and no recorder ever sends it."""
    with RunFile(source) as run_file:
        messages = list(run_file.messages())
    last = next(m for m in reversed(sorted(messages, key=lambda m: m.sequence)) if m.channel is Channel.EGO)
    record = codec.decode(Channel.EGO, last.data)
    forged = dataclasses.replace(record, step=record.step + 1, sim_time_ns=record.sim_time_ns + TICK_NS)
    return forged, codec.encode(forged), len(messages)


def test_assembly_drops_messages_past_the_end_records_count(tmp_path: Path, make_run) -> None:
    source = make_run(episodes=1, max_steps=30)
    spool = Spool(tmp_path / "lake" / "archive", "test")
    n = _spool_run(spool, "r", source.path, messages=None)
    forged, payload, total = _forged_tick(source.path)
    assert n == total
    writer = spool.part_writer("r")
    writer.append(Entry(MESSAGE, Channel.EGO, n + 1, forged.sim_time_ns, 0, forged.episode, forged.step,
                        data=payload))
    writer.append(Entry(END, meta={"messages": n, "attachments": 2}))
    writer.close()
    done = assemble(spool.run_dir("r"), tmp_path / "r.mcap", WriterConfig(), {})
    assert (done.messages, done.past_end, done.duplicates) == (n, 1, 0)
    with RunFile(tmp_path / "r.mcap") as out:
        assert sum(out.message_counts().values()) == n
        assert out.metadata()["drivelog.archive"]["past_end_dropped"] == "1"


@pytest.mark.kafka
def test_archiver_drops_a_forged_message_past_the_runs_end(tmp_path: Path, kafka: KafkaConfig, make_run,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    source = make_run(episodes=1, max_steps=30)
    forged, payload, n = _forged_tick(source.path)
    ensure_topics(kafka, topics(kafka))
    seen: list[Received] = []
    with KafkaPublisher(kafka) as publisher:
        ends: list[dict[str, int]] = []
        monkeypatch.setattr(publisher, "publish_end", lambda rid, **counts: ends.append(counts))
        publish_run_file(publisher, source.path)  # everything but the end record, which waits below
        publisher.publish_record(source.run_id, forged, payload, sequence=n + 1)
        publisher.flush()
        worker = ArchiverThread(tmp_path / "lake", ArchiverConfig(kafka=kafka, group=unique("g-")))
        worker.archiver.on_receive = seen.extend
        archived = tmp_path / "lake" / "runs" / f"{source.run_id}.mcap"
        try:  # the forged message is spooled before the end record is even sent: assembly must drop it
            wait_for(lambda: any(m.headers.get("seq") == b"%d" % (n + 1) for m in seen), 60, "the forged message")
            KafkaPublisher.publish_end(publisher, source.run_id, **ends[0])
            publisher.flush()
            wait_for(archived.exists, 60, "the archived file")
        finally:
            stats = worker.stop()
    assert ends == [{"messages": n, "attachments": 2}]
    assert stats.skipped == Counter({PAST_END: 1}) and stats.runs[0].messages == n
    assert_same_run(source.path, archived)
    assert check_run(archived).ok


@pytest.mark.kafka
def test_the_kafka_timestamp_is_the_wall_time_header(tmp_path: Path, kafka: KafkaConfig, make_run) -> None:
    """Even when produce() is called late (another thread held the GIL, a full queue): the timestamp is the
    header's clock reading, not the moment librdkafka was handed the message."""
    source = make_run(episodes=1, max_steps=20)
    ensure_topics(kafka, topics(kafka))
    with KafkaPublisher(kafka) as publisher:
        real = publisher._producer.produce

        def late(*args: object, **kwargs: object) -> None:
            time.sleep(0.003)
            real(*args, **kwargs)  # type: ignore[arg-type]

        publisher._producer.produce = late  # type: ignore[method-assign]
        sink = KafkaRunSink(publisher)  # the recorder's path
        with RunFile(source.path) as run_file:
            sink.start_run("live", run_file.run_info())
            for msg in sorted(run_file.messages(), key=lambda m: m.sequence)[:20]:
                sink.send(msg.channel, codec.decode(msg.channel, msg.data), msg.data)
        publisher.publish_record("republished", codec.decode(msg.channel, msg.data), msg.data, sequence=1)
        publisher.flush()
    seen: list[Received] = []
    worker = ArchiverThread(tmp_path / "lake", ArchiverConfig(kafka=kafka, group=unique("g-")))
    worker.archiver.on_receive = seen.extend
    try:
        wait_for(lambda: sum("wall_time_ns" in m.headers for m in seen) >= 21, 60, "the messages")
    finally:
        worker.stop()
    stamped = [(m.timestamp_ms, int(m.headers["wall_time_ns"]) // 1_000_000) for m in seen
               if "wall_time_ns" in m.headers]
    assert len(stamped) == 21 and all(kafka_ms == wall_ms for kafka_ms, wall_ms in stamped), stamped
