"""Kafka producer throughput and produce -> archiver latency: raw confluent-kafka vs drivelog's publisher.

(a) raw: a bare ``confluent_kafka.Producer`` with drivelog's producer settings (idempotent, acks=all,
    drivelog's linger.ms (1 ms), zstd, poll(0) per message, a counting delivery callback) producing the same
    messages drivelog sends: same payload bytes, same key, the nine contract headers built inline per message;
(a0) bare: the same producer with payload and key only, no headers (what the headers themselves cost);
(b) drivelog: ``KafkaRunSink.send`` -> ``KafkaPublisher`` -> ``drivelog.ingest.kafka.client.Producer`` (the recorder's path).
    Rounds (5; 2 in --quick) run a0, a, b in turn; each produces 40,000 messages (8,000 in --quick) and
    flushes (drained = delivered); ``--linger-ms`` sets every round's linger.ms.
    throughput_ratio = b/a msg/s, median over rounds (target >= 0.9); bare_throughput_ratio = b/a0.
(c) latency: the same sink paced at 20 Hz (ego + actors + tls [+ events] per tick) into an Archiver running
    in this process; latency = the archiver consumer's receipt time - the ``wall_time_ns`` header
    (p50/p99/max and the stalls, receipts over STALL_MS; targets p99 < 10 ms, max < 50 ms), for ``--minutes``
    of 20 Hz ticks (default 0.5; issue 14's check is ``--minutes 10``). The archived run must come out complete.
    Beside it, the archiver's own slow operations, timed in this process: every ``os.fsync`` (the spool's
    durability before each commit) and every spool sweep, with their p99/max and how many took over STALL_MS.
    ``--inline-fsync`` runs the archiver with its fsync in the poll loop (``ArchiverConfig.fsync_thread=False``,
    the design before issue 14), to compare.

Payloads are real: a short urban recording, its actor columns widened to --actors vehicles per tick (copies
of the recorded vehicles, offset a few metres) to match a dense Town-10-like tick.

    python bench/kafka.py                          # uses $DRIVELOG_KAFKA, else starts its own broker
    python bench/kafka.py --bootstrap 127.0.0.1:19092
    python bench/kafka.py --minutes 10             # the 10-minute latency run (12,000 ticks)
    python bench/kafka.py --quick                  # CI: < 60 s
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivelog.ingest.kafka import broker
from drivelog.ingest.kafka.archiver import Archiver, ArchiverConfig
from drivelog.ingest.kafka.client import KafkaConfig, delete_topics, ensure_topics
from drivelog.ingest.kafka.consumer import Received
from drivelog.ingest.kafka.sink import KafkaPublisher, KafkaRunSink, topics
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile

WARM_UP_TICKS = 20
"""Warm-up ticks (1 s) after the archiver's first receipt, before latency counts."""
STALL_MS = 50.0
"""A receipt later than this after its send is a stall (issue 14: none may be)."""
EPISODE_TICKS = 2000


@dataclass(frozen=True)
class Message:
    channel: Channel
    record: codec.Record
    payload: bytes


def widen(actors: codec.Actors, n: int) -> codec.Actors:
    """The tick's actors tiled to ``n`` vehicles: copies get ids ``<id>~k`` and are offset by 3.7 m × k."""
    if not len(actors) or len(actors) >= n:
        return actors
    idx = np.resize(np.arange(len(actors)), n)
    copy = np.repeat(np.arange(-(-n // len(actors))), len(actors))[:n]
    shift = (copy * 3.7).astype(np.float32)
    ids = [actors.id[i] if c == 0 else f"{actors.id[i]}~{c}" for i, c in zip(idx.tolist(), copy.tolist())]
    return codec.Actors(actors.episode, actors.step, actors.sim_time_ns, ids, actors.x_m[idx] + shift,
                        actors.y_m[idx] + shift, actors.z_m[idx], actors.speed_mps[idx], actors.accel_mps2[idx],
                        actors.angle_deg[idx], actors.distance_m[idx])


def urban_ticks(root: Path, steps: int, n_actors: int) -> tuple[list[list[Message]], dict[str, object]]:
    """A real urban recording of at least ``steps`` ticks (episodes of up to EPISODE_TICKS, as many as it
    takes) as ticks of messages in write order, plus the run's metadata."""
    episodes = 1 if steps <= EPISODE_TICKS else -(-steps // 800)  # an idm episode is rarely under 800 ticks
    config = RunConfig(scenario="urban", driver="idm", seed=7, episodes=episodes,
                       session=SessionConfig(max_steps=min(steps, EPISODE_TICKS)))
    summary = Recorder(Home(root), config, make_driver("idm")).record()
    assert summary.path is not None
    ticks: list[list[Message]] = []
    with RunFile(summary.path) as run_file:
        info = run_file.run_info()
        for msg in sorted(run_file.messages(), key=lambda m: m.sequence):
            record = codec.decode(msg.channel, msg.data)
            payload = msg.data
            if isinstance(record, codec.Actors):
                record = widen(record, n_actors)
                payload = codec.encode(record)
            if msg.channel is Channel.EGO or not ticks:
                ticks.append([])
            ticks[-1].append(Message(msg.channel, record, payload))
    if len(ticks) < steps:
        raise SystemExit(f"the urban recording has {len(ticks)} ticks, fewer than the {steps} asked for")
    return ticks, info


def raw_round(kafka: KafkaConfig, stream: list[Message], run_id: str, *, headers: bool) -> float:
    """(a) seconds to produce and flush ``stream`` with a bare confluent-kafka producer: with ``headers``, the
    same messages drivelog sends (key and the nine contract headers, built inline); without, payload and key."""
    from confluent_kafka import Producer

    producer = Producer({"bootstrap.servers": kafka.bootstrap, "enable.idempotence": True, "acks": "all",
                         "linger.ms": kafka.linger_ms, "compression.type": kafka.compression,
                         "message.timeout.ms": int(kafka.message_timeout_s * 1000),
                         "log_level": 3})  # errors only: a fresh broker's "coordinator load" notices are noise
    names = {c: kafka.topic(c.value) for c in Channel}
    schemas = {c: codec.schema_name(c).encode() for c in Channel}
    failed = [0]

    def on_delivery(err: object, _msg: object) -> None:
        if err is not None:
            failed[0] += 1

    producer.produce(names[Channel.EVENTS], b"warm-up", b"warm-up", on_delivery=on_delivery)
    producer.flush(30)
    rid, version = run_id.encode(), codec.FORMAT_VERSION.encode()
    began = time.perf_counter()
    for seq, m in enumerate(stream, start=1):
        r = m.record
        hdrs = [("run_id", rid), ("episode", b"%d" % r.episode), ("step", b"%d" % r.step),
                ("sim_time_ns", b"%d" % r.sim_time_ns), ("wall_time_ns", b"%d" % time.time_ns()),
                ("schema", schemas[m.channel]), ("encoding", b"protobuf"), ("format", version),
                ("seq", b"%d" % seq)] if headers else None
        while True:
            try:
                producer.produce(names[m.channel], m.payload, b"%s/%d" % (rid, r.episode), headers=hdrs,
                                 on_delivery=on_delivery)
                break
            except BufferError:
                producer.poll(0.05)
        producer.poll(0)
    left = producer.flush(120)
    elapsed = time.perf_counter() - began
    assert left == 0 and failed[0] == 0, f"raw producer lost {left + failed[0]} messages"
    return elapsed


def drivelog_round(kafka: KafkaConfig, stream: list[Message], run_id: str) -> float:
    """(b) seconds to send and flush ``stream`` through the recorder's Kafka sink."""
    with KafkaPublisher(kafka, create_topics=False) as publisher:
        sink = KafkaRunSink(publisher)
        sink.start_run(run_id, {"run_id": run_id})
        publisher.flush(30)
        began = time.perf_counter()
        for m in stream:
            sink.send(m.channel, m.record, m.payload)
        publisher.flush(120)
        return time.perf_counter() - began


def paced(sink: KafkaRunSink, ticks: list[list[Message]], done: Callable[[int], bool]) -> int:
    """Send ticks at 20 Hz until ``done(ticks sent)`` or the ticks run out; return how many were sent."""
    t0 = time.perf_counter()
    for k, tick in enumerate(ticks):
        if done(k):
            return k
        pause = t0 + k * 0.05 - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
        for m in tick:
            sink.send(m.channel, m.record, m.payload)
    return len(ticks)


class Probe:
    """Durations (ms) of calls to a function, for the latency run's attribution of stalls."""

    def __init__(self) -> None:
        self.ms: list[float] = []

    def wrap(self, fn: Callable[..., object]) -> Callable[..., object]:
        def timed(*args: object, **kwargs: object) -> object:
            began = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ms.append((time.perf_counter() - began) * 1e3)
        return timed

    def summary(self) -> dict[str, float]:
        if not self.ms:
            return {"n": 0.0, "p99_ms": 0.0, "max_ms": 0.0, "over_stall": 0.0}
        return {"n": float(len(self.ms)), "p99_ms": float(np.percentile(self.ms, 99)), "max_ms": max(self.ms),
                "over_stall": float(sum(x > STALL_MS for x in self.ms))}


def latency(kafka: KafkaConfig, ticks: list[list[Message]], info: dict[str, object], home: Path,
            seconds: float, *, fsync_thread: bool = True) -> dict[str, float]:
    """(c) produce -> archiver receipt latency (ms) at 20 Hz; checks the archived run is complete.

    A warm-up run (not counted, never ended) goes first until the archiver has received messages for
    WARM_UP_TICKS ticks: a new producer, consumer or broker still resolves metadata, PIDs and offsets.
    """
    run_id, warm_id = (f"bench-{kind}-{uuid.uuid4().hex[:8]}" for kind in ("latency", "warm-up"))
    samples: list[float] = []
    warm_received = [0]

    def on_receive(batch: list[Received]) -> None:
        for m in batch:
            if m.headers.get("run_id") == run_id.encode() and "wall_time_ns" in m.headers:  # not runmeta
                samples.append((m.receipt_ns - int(m.headers["wall_time_ns"])) / 1e6)
            elif m.headers.get("run_id") == warm_id.encode():
                warm_received[0] += 1

    archiver = Archiver(Home(home), ArchiverConfig(kafka=kafka, group=f"bench-{uuid.uuid4().hex[:8]}",
                                                   fsync_thread=fsync_thread), on_receive=on_receive)
    fsyncs, sweeps = Probe(), Probe()
    real_fsync = os.fsync
    os.fsync = fsyncs.wrap(real_fsync)  # type: ignore[assignment]  # this process: only the archiver fsyncs
    archiver._sweep = sweeps.wrap(archiver._sweep)  # type: ignore[method-assign]
    stop = threading.Event()
    worker = threading.Thread(target=archiver.run, args=(stop,), daemon=True)
    worker.start()
    deadline = time.monotonic() + 60
    while len(archiver.assignment) < kafka.partitions * len(topics(kafka)) and time.monotonic() < deadline:
        time.sleep(0.05)
    n_ticks = min(len(ticks), int(seconds * 20))
    with KafkaPublisher(kafka, create_topics=False) as publisher:
        sink = KafkaRunSink(publisher)
        sink.start_run(warm_id, {**info, "run_id": warm_id})
        seen_at: list[int] = []

        def warmed(k: int) -> bool:
            if warm_received[0] and not seen_at:
                seen_at.append(k)
            return bool(seen_at) and k - seen_at[0] >= WARM_UP_TICKS or time.monotonic() > deadline

        paced(sink, ticks, warmed)
        sink.start_run(run_id, {**info, "run_id": run_id})
        paced(sink, ticks[:n_ticks], lambda k: False)
        sink.end_run(run_id)
    out = home / "runs" / f"{run_id}.mcap"
    while not out.exists() and time.monotonic() < deadline + seconds + 60:
        time.sleep(0.05)
    stop.set()
    worker.join(30)
    os.fsync = real_fsync
    with RunFile(out) as run_file:
        archived = sum(run_file.message_counts().values())
    assert archived == sink.messages, f"archive holds {archived} of {sink.messages} messages"
    q = np.percentile(np.array(samples), [50, 99])
    return {"n": float(len(samples)), "p50_ms": float(q[0]), "p99_ms": float(q[1]), "max_ms": max(samples),
            "ticks": float(n_ticks), "stalls": float(sum(x > STALL_MS for x in samples)),
            **{f"fsync_{k}": v for k, v in fsyncs.summary().items()},
            **{f"sweep_{k}": v for k, v in sweeps.summary().items()}}




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bootstrap", default=None, help="broker to use (default $DRIVELOG_KAFKA, else own)")
    parser.add_argument("--quick", action="store_true", help="CI mode: fewer messages and a 4 s latency run")
    parser.add_argument("--actors", type=int, default=150, help="actors per tick (default 150)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="minutes of the 20 Hz latency run (default 0.5; --quick 4 s)")
    parser.add_argument("--linger-ms", type=float, default=None,
                        help="producer linger.ms for every round (default: drivelog's, KafkaConfig.linger_ms)")
    parser.add_argument("--inline-fsync", action="store_true",
                        help="the archiver fsyncs in its poll loop (the design before issue 14), to compare")
    args = parser.parse_args()
    rounds, messages, steps, lat_s = (2, 8_000, 100, 4.0) if args.quick else (5, 40_000, 600, 30.0)
    if args.minutes is not None:
        if not 0 < args.minutes <= 120:
            parser.error("--minutes must be in (0, 120]")
        lat_s = 60.0 * args.minutes
        steps = max(steps, int(lat_s * 20) + 10 * WARM_UP_TICKS)
    with ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="drivelog-bench-kafka-")))
        bootstrap = args.bootstrap or os.environ.get("DRIVELOG_KAFKA")
        if not bootstrap:
            port, controller = broker.free_port_pair(35092)
            own = broker.start(broker.BrokerConfig(data_dir=tmp / "kafka", port=port, controller_port=controller))
            stack.callback(broker.stop, own.config)
            bootstrap = own.bootstrap
            print(f"started a broker at {bootstrap} (ready in {own.ready_s:.1f} s)")
        ticks, info = urban_ticks(tmp / "rec", steps, args.actors)
        flat = [m for tick in ticks for m in tick]
        stream = (flat * (messages // len(flat) + 1))[:messages]
        mean_bytes = statistics.fmean(len(m.payload) for m in stream)
        actors = statistics.fmean(len(m.record) for m in flat if isinstance(m.record, codec.Actors))
        tag = uuid.uuid4().hex[:8]
        linger = {} if args.linger_ms is None else {"linger_ms": args.linger_ms}
        raw_cfg, ours_cfg, lat_cfg = (KafkaConfig(bootstrap=bootstrap, topic_prefix=f"drivelog.bench{tag}{v}.",
                                                  **linger)
                                      for v in ("a", "b", "c"))
        for cfg in (raw_cfg, ours_cfg, lat_cfg):
            ensure_topics(cfg, topics(cfg))
            stack.callback(delete_topics, cfg, topics(cfg))
        print(f"bootstrap {bootstrap}; {len(stream)} messages per round, mean {mean_bytes:,.0f} B "
              f"({actors:.0f} actors per tick)")
        rates: dict[str, list[float]] = {"bare": [], "raw": [], "drivelog": []}
        for r in range(rounds):
            times = {"bare": raw_round(raw_cfg, stream, f"bare-{tag}-{r}", headers=False),
                     "raw": raw_round(raw_cfg, stream, f"raw-{tag}-{r}", headers=True),
                     "drivelog": drivelog_round(ours_cfg, stream, f"ours-{tag}-{r}")}
            for name, seconds in times.items():
                rates[name].append(len(stream) / seconds)
            print(f"round {r}: " + ", ".join(f"{k} {v[-1]:,.0f} msg/s" for k, v in rates.items())
                  + f", ratio {rates['drivelog'][-1] / rates['raw'][-1]:.3f}")
        bare, a, b = (statistics.median(rates[k]) for k in ("bare", "raw", "drivelog"))
        lat = latency(lat_cfg, ticks, info, tmp / "lake", lat_s, fsync_thread=not args.inline_fsync)
    ratio, bare_ratio = b / a, b / bare
    print(f"(a) raw, same messages {a:,.0f} msg/s ({a * mean_bytes / 1e6:.1f} MB/s); (b) drivelog {b:,.0f} msg/s "
          f"({b * mean_bytes / 1e6:.1f} MB/s): throughput ratio b/a {ratio:.3f} (target >= 0.9)")
    print(f"(a0) raw, payload and key only (no headers) {bare:,.0f} msg/s: b/a0 {bare_ratio:.3f} "
          f"(the nine contract headers' own cost)")
    print(f"produce -> archiver receipt at 20 Hz over {lat['ticks']:.0f} ticks ({lat['n']:.0f} messages, after "
          f"a warm-up run): p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms, "
          f"{lat['stalls']:.0f} stalls over {STALL_MS:.0f} ms (targets p99 < 10 ms, max < 50 ms); archiver fsync "
          f"{'inline' if args.inline_fsync else 'on its own thread'}")
    for name in ("fsync", "sweep"):
        print(f"  archiver {name}: {lat[name + '_n']:.0f} calls, p99 {lat[name + '_p99_ms']:.1f} ms, max "
              f"{lat[name + '_max_ms']:.1f} ms, {lat[name + '_over_stall']:.0f} over {STALL_MS:.0f} ms")
    print(json.dumps({"bench": "kafka", "quick": args.quick, "messages_per_round": len(stream), "rounds": rounds,
                      "mean_payload_bytes": round(mean_bytes), "actors_per_tick": round(actors),
                      "raw_msgs_per_s": round(a), "drivelog_msgs_per_s": round(b), "bare_msgs_per_s": round(bare),
                      "throughput_ratio": round(ratio, 4), "target_throughput_ratio": 0.9,
                      "bare_throughput_ratio": round(bare_ratio, 4),
                      "latency_p50_ms": round(lat["p50_ms"], 3), "latency_p99_ms": round(lat["p99_ms"], 3),
                      "latency_max_ms": round(lat["max_ms"], 3), "latency_messages": int(lat["n"]),
                      "latency_stalls": int(lat["stalls"]), "latency_seconds": lat["ticks"] / 20,
                      "target_latency_p99_ms": 10.0, "target_latency_max_ms": STALL_MS,
                      "fsync_thread": not args.inline_fsync, "linger_ms": lat_cfg.linger_ms,
                      "fsync_calls": int(lat["fsync_n"]), "fsync_p99_ms": round(lat["fsync_p99_ms"], 3),
                      "fsync_max_ms": round(lat["fsync_max_ms"], 3), "fsync_over_stall": int(lat["fsync_over_stall"]),
                      "sweep_max_ms": round(lat["sweep_max_ms"], 3)}))


if __name__ == "__main__":
    main()
