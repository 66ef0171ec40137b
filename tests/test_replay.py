"""Replay: selection and order against the file itself, pacing (fake clock and a real few-second run), loops,
sinks (stdout JSON, a swapped Kafka publisher, the real broker when ``DRIVELOG_KAFKA`` is set), bad input."""

from __future__ import annotations

import io
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivelog.cli import main
from drivelog.errors import ConfigError, NotFoundError, UsageError
from drivelog.replay import (
    KafkaReplaySink,
    NullSink,
    Pacer,
    PacerConfig,
    ReplayRecord,
    RunSource,
    Selection,
    StdoutSink,
    open_replay,
    parse_rate,
)
from drivelog.store import codec
from drivelog.store.channels import TICK_NS, Channel
from drivelog.store.mcap_io import RunFile

from .support import record_run, run_cli

RUN_ID = "replay-test-run"


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("replay-home")
    record_run(root, episodes=2, max_steps=80, run_id=RUN_ID)
    return root


@pytest.fixture(scope="module")
def run_path(home: Path) -> Path:
    return home / "runs" / f"{RUN_ID}.mcap"


def _key(rec: ReplayRecord) -> tuple[str, int, int, bytes]:
    return rec.channel.value, rec.original_log_time_ns, rec.sequence, rec.payload


def _file_messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    with RunFile(path) as run:
        return [(m.channel.value, m.log_time_ns, m.sequence, m.data) for m in run.messages()]


def _episode_of(channel: str, data: bytes) -> int:
    return codec.decode(Channel(channel), data).episode


# ----------------------------------------------------------------------------------- selection and order
def test_replay_yields_every_record_in_recorded_order(home: Path, run_path: Path) -> None:
    expected = _file_messages(run_path)
    with open_replay(RUN_ID, home=home) as replay:
        got = [_key(r) for r in replay]
        assert replay.run_id == RUN_ID
    assert got == expected
    assert [k[2] for k in got] == sorted(k[2] for k in got)  # write order = log-time order here


@pytest.mark.parametrize(("channels", "episodes", "start_s", "end_s"), [
    (["ego", "actors"], None, None, None),
    (None, [1], None, None),
    (["events"], [0], None, None),
    (None, None, 1.0, 2.5),
    (["ego"], [1], 4.5, None),
])
def test_selection_matches_a_filter_of_the_file(run_path: Path, channels: list[str] | None,
                                                 episodes: list[int] | None, start_s: float | None,
                                                 end_s: float | None) -> None:
    lo = -1 if start_s is None else round(start_s * 1e9)
    hi = 1 << 62 if end_s is None else round(end_s * 1e9)
    expected = [m for m in _file_messages(run_path)
                if (channels is None or m[0] in channels) and lo <= m[1] < hi
                and (episodes is None or _episode_of(m[0], m[3]) in episodes)]
    assert expected
    with open_replay(run_path, channels=channels, episodes=episodes, start_s=start_s, end_s=end_s) as replay:
        assert [_key(r) for r in replay] == expected


def test_typed_records_and_lazy_decode(run_path: Path) -> None:
    with open_replay(run_path, channels=["actors"], episodes=[0]) as replay:
        records = list(replay.records())
    assert records and all(isinstance(r, codec.Actors) and r.episode == 0 for r in records)
    assert records[5].x_m.dtype == np.float32 and len(records[5].id) == len(records[5].x_m)


def test_paced_and_max_yield_the_same_records(run_path: Path) -> None:
    with open_replay(run_path, end_s=1.0) as fast:
        unpaced = [_key(r) for r in fast]
        assert fast.stats.rate is None and not len(fast.stats.lateness_ns)
    with open_replay(run_path, end_s=1.0, rate=10.0) as slow:
        paced = [_key(r) for r in slow]
    assert paced == unpaced
    assert slow.stats.deadlines == len({k[1] for k in paced})


def test_loop_keeps_time_moving_forward(run_path: Path) -> None:
    with open_replay(run_path, channels=["ego"], episodes=[0], loop=3) as replay:
        recs = list(replay)
    one = len(recs) // 3
    times = [r.log_time_ns for r in recs]
    assert len(recs) == 3 * one and all(b > a for a, b in itertools.pairwise(times))
    span = recs[one - 1].log_time_ns - recs[0].log_time_ns
    for i in range(3):
        part = recs[i * one:(i + 1) * one]
        assert {r.loop for r in part} == {i}
        assert [r.payload for r in part] == [r.payload for r in recs[:one]]
        assert all(r.log_time_ns == r.original_log_time_ns + i * (span + TICK_NS) for r in part)
        assert all(r.record.sim_time_ns == r.original_log_time_ns for r in part)


# --------------------------------------------------------------------------------------------- pacing
class FakeClock:
    """Monotonic ns clock that sleep() advances exactly and each read advances by ``tick_ns``."""

    def __init__(self, tick_ns: int = 10_000) -> None:
        self.now, self.tick_ns, self.sleeps = 1_000_000_000, tick_ns, 0

    def clock(self) -> int:
        self.now += self.tick_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.now += round(seconds * 1e9)


def _recs(times_ns: list[int]) -> list[ReplayRecord]:
    return [ReplayRecord("r", Channel.EGO, t, 0, i, b"", t) for i, t in enumerate(times_ns)]


def test_pacer_deadlines_are_absolute_so_a_slow_consumer_does_not_drift() -> None:
    fake = FakeClock()
    pacer = Pacer(PacerConfig(rate=2.0, spin_ns=1_000_000), clock=fake.clock, sleep=fake.sleep)
    times = [k * TICK_NS for k in range(21)]
    released: list[int] = []
    t0 = None
    for k, _rec in enumerate(pacer.pace(_recs(times))):
        released.append(fake.now)
        t0 = fake.now if t0 is None else t0
        if k == 3:
            fake.now += 200_000_000  # the consumer stalls for 8 ticks' worth at 2x
    # after the stall the pacer catches up and then holds the absolute schedule: no accumulated delay
    last_deadline = t0 + 20 * TICK_NS // 2
    assert 0 <= released[-1] - last_deadline < 200_000
    stats = pacer.stats
    assert stats.records == 21 and stats.deadlines == 21 and stats.replayed_ns == 20 * TICK_NS
    assert stats.lateness_ns.max() >= 100_000_000  # the stalled ticks were late, and said so
    assert np.median(stats.lateness_ns) < 100_000
    assert abs(stats.achieved_rate - 2.0) < 0.01


def test_records_sharing_a_tick_share_one_deadline() -> None:
    fake = FakeClock()
    pacer = Pacer(PacerConfig(rate=1.0), clock=fake.clock, sleep=fake.sleep)
    assert len(list(pacer.pace(_recs([0, 0, 0, TICK_NS, TICK_NS, 2 * TICK_NS])))) == 6
    assert pacer.stats.deadlines == 3 and len(pacer.stats.lateness_ns) == 2 and fake.sleeps == 2


def test_a_paced_replay_takes_its_sim_time() -> None:
    """With the real clock: 3 s of ticks at rate 1.5 are never released early (tick k not before k × 50 ms /
    1.5 after the start, so the whole takes at least 2 s) and in order; a loaded machine may make them late,
    so the upper bound is generous (a quarter of the rate asked), not a window."""
    rate, times = 1.5, [k * TICK_NS for k in range(61)]
    pacer = Pacer(PacerConfig(rate=rate))
    started = time.perf_counter_ns()  # the pacer's clock; its first deadline is at or after this
    released = [time.perf_counter_ns() - started for _rec in pacer.pace(_recs(times))]
    assert len(released) == 61 and released == sorted(released)
    early = [(k, got) for k, (got, t) in enumerate(zip(released, times)) if got < t / rate]
    assert not early, early[:3]
    assert released[-1] >= 2_000_000_000
    assert released[-1] < 4 * 2_000_000_000, released[-1]
    stats = pacer.stats
    assert stats.deadlines == 61 and len(stats.lateness_ns) == 60 and stats.lateness_ns.min() >= 0
    assert rate / 4 < stats.achieved_rate <= rate * (1 + 1e-6)
    assert stats.jitter_ms(50) is not None


@pytest.mark.parametrize(("text", "rate"), [("1.0", 1.0), ("max", None), ("MAX", None), ("0.5", 0.5)])
def test_parse_rate(text: str, rate: float | None) -> None:
    assert parse_rate(text) == rate


@pytest.mark.parametrize("text", ["0", "-1", "nan", "inf", "fast"])
def test_parse_rate_rejects(text: str) -> None:
    with pytest.raises(UsageError, match="--rate"):
        parse_rate(text)


def test_selection_validation(run_path: Path) -> None:
    with pytest.raises(ConfigError, match="--end"):
        Selection(start_s=3.0, end_s=1.0)
    with pytest.raises(ConfigError, match="--loop"):
        Selection(loop=0)
    with pytest.raises(NotFoundError, match="episode"):
        RunSource(run_path, Selection(episodes=(7,)))
    with pytest.raises(UsageError, match="empty"), RunSource(run_path, Selection(start_s=1e6)) as source:
        list(source)


# ---------------------------------------------------------------------------------------------- sinks
def _strict_json(line: str) -> dict[str, Any]:
    def refuse(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(line, parse_constant=refuse)


def test_stdout_sink_writes_strict_json_lines(run_path: Path) -> None:
    out = io.StringIO()
    with open_replay(run_path, episodes=[0], end_s=2.0) as replay, StdoutSink(out) as sink:
        for rec in replay:
            sink.send(rec)
        count = sink.records
    lines = [_strict_json(line) for line in out.getvalue().splitlines()]
    assert len(lines) == count > 0
    ego = next(x for x in lines if x["channel"] == "ego")
    assert ego["run_id"] == RUN_ID and isinstance(ego["obs"], list) and "ttc_s" in ego
    actors = next(x for x in lines if x["channel"] == "actors")
    assert isinstance(actors["x_m"], list) and len(actors["x_m"]) == len(actors["id"])
    assert any(x["channel"] == "ego" and x["leader_gap_m"] is None for x in lines)  # +inf became null


class FakePublisher:
    """Stands in for ingest's KafkaPublisher: records every call."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []

    def __getattr__(self, name: str) -> Any:
        def record(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args, kwargs))
        return record


def test_kafka_sink_republishes_recorded_bytes_and_headers(run_path: Path) -> None:
    publisher = FakePublisher()
    with RunSource(run_path) as source:
        with KafkaReplaySink(publisher, info=source.info, attachments=source.attachments()) as sink:
            for rec in source:
                sink.send(rec)
        attachments = source.attachments()
    names = [c[0] for c in publisher.calls]
    assert names[0] == "publish_info" and names[-2:] == ["publish_end", "flush"]
    published = [(c[1][1].value, c[2]["sim_time_ns"], c[2]["sequence"], c[1][2])
                 for c in publisher.calls if c[0] == "publish"]
    assert published == _file_messages(run_path)
    with RunFile(run_path) as run:
        walls = [m.publish_time_ns for m in run.messages()]
    assert [c[2]["wall_time_ns"] for c in publisher.calls if c[0] == "publish"] == walls
    sent = [c[2] for c in publisher.calls if c[0] == "publish_attachment"]
    assert sorted(a["name"] for a in sent) == sorted(attachments)
    assert [a["index"] for a in sent] == list(range(len(attachments)))
    assert sent[0]["name"].endswith(".net.xml") and sent[0]["after_sequence"] == 0
    end = next(c for c in publisher.calls if c[0] == "publish_end")
    assert end[2] == {"messages": len(published), "attachments": len(attachments)}


def test_kafka_sink_numbers_partial_and_looped_replays_as_complete_runs(run_path: Path) -> None:
    publisher = FakePublisher()
    with (RunSource(run_path, Selection(episodes=(1,), loop=2)) as source,
          KafkaReplaySink(publisher, info=source.info, attachments=source.attachments()) as sink):
        for rec in source:
            sink.send(rec)
    infos = [c for c in publisher.calls if c[0] == "publish_info"]
    assert [c[1][0] for c in infos] == [RUN_ID, f"{RUN_ID}+loop1"]
    assert infos[1][1][1]["replay_of"] == RUN_ID and infos[1][1][1]["loop"] == 1
    for run_id in (RUN_ID, f"{RUN_ID}+loop1"):
        seqs = [c[2]["sequence"] for c in publisher.calls if c[0] == "publish" and c[1][0] == run_id]
        assert seqs == list(range(1, len(seqs) + 1))
        end = next(c for c in publisher.calls if c[0] == "publish_end" and c[1][0] == run_id)
        assert end[2]["messages"] == len(seqs)
        routes = [c[2] for c in publisher.calls if c[0] == "publish_attachment" and c[1][0] == run_id]
        assert [a["name"] for a in routes][1:] == ["episode-0001.rou.xml"]  # after the network


@pytest.mark.skipif(not os.environ.get("DRIVELOG_KAFKA"), reason="DRIVELOG_KAFKA is not set (drivelog kafka up)")
def test_replay_to_kafka_then_archive_gives_back_the_recording(run_path: Path, tmp_path: Path) -> None:
    """Integration with the broker: replay --to kafka, archive the topics, compare with the original file."""
    from drivelog.ingest.kafka.client import delete_topics
    from drivelog.ingest.kafka.sink import topics

    from .support.kafka import archive, assert_same_run, prefixed

    kafka = prefixed(os.environ["DRIVELOG_KAFKA"])
    try:
        result = run_cli("replay", str(run_path), "--to", "kafka", "--rate", "max", "--quiet",
                         "--kafka", kafka.bootstrap, *_prefix_args(kafka.topic_prefix))
        assert result.returncode == 0, result.stderr
        archive(tmp_path / "archive-home", kafka, [RUN_ID])
        assert_same_run(run_path, tmp_path / "archive-home" / "runs" / f"{RUN_ID}.mcap")
    finally:
        delete_topics(kafka, topics(kafka))


def _prefix_args(prefix: str) -> list[str]:
    return ["--topic-prefix", prefix]


# ----------------------------------------------------------------------------------------- bad input
def _one_line(capsys: pytest.CaptureFixture[str], code: int, needle: str) -> None:
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err and needle in err, err


@pytest.mark.parametrize(("extra", "needle"), [
    (["--rate", "0"], "--rate"),
    (["--rate", "-2"], "--rate"),
    (["--rate", "fast"], "--rate"),
    (["--start", "1000"], "selection is empty"),
    (["--episodes", "9"], "not in this run"),
    (["--channels", "ego,lidar"], "unknown channel 'lidar'"),
    (["--loop", "0"], "--loop"),
    (["--to", "kafka"], "--kafka"),
])
def test_replay_bad_options(home: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                            needle: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DRIVELOG_KAFKA", raising=False)
    args = ["replay", RUN_ID, "--home", str(home), "--to", "null", "--quiet", *extra]
    _one_line(capsys, main(args), needle)


def test_replay_bad_sources(home: Path, tmp_path: Path, run_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _one_line(capsys, main(["replay", "no-such-run", "--home", str(home), "--to", "null"]), "unknown run")
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"definitely not mcap" * 50)
    _one_line(capsys, main(["replay", str(bogus), "--to", "null"]), "not an MCAP file")
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(run_path.read_bytes()[: run_path.stat().st_size // 2])
    _one_line(capsys, main(["replay", str(torn), "--to", "null"]), "doctor --recover")


def test_replay_cli_stdout_end_to_end(home: Path) -> None:
    """The real command in a subprocess: JSON lines on stdout, the summary on stderr, exit 0."""
    result = run_cli("replay", RUN_ID, "--home", str(home), "--to", "stdout", "--rate", "max",
                     "--channels", "ego,events", "--episodes", "1")
    assert result.returncode == 0, result.stderr
    lines = [_strict_json(line) for line in result.stdout.splitlines()]
    assert lines and {x["channel"] for x in lines} == {"ego", "events"} and {x["episode"] for x in lines} == {1}
    assert "achieved rate" in result.stderr
    bad = run_cli("replay", "missing-run", "--home", str(home), "--to", "null")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "unknown run" in bad.stderr


def test_null_sink_counts(run_path: Path) -> None:
    with open_replay(run_path, channels=["tls"]) as replay, NullSink() as sink:
        for rec in replay:
            sink.send(rec)
    with RunFile(run_path) as run:
        assert sink.records == run.message_counts()[Channel.TLS]
