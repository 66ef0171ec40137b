"""Replay benchmarks: paced jitter, unpaced throughput, and the rerun view, each next to its baseline.

(1) pacing: replay >= 60 s of ticks at rate 1.0 into a null sink with drivelog's absolute-deadline pacer, and
    with a naive pacer (sleep one tick after each tick, the common loop); lateness of every tick against the
    absolute 20 Hz schedule -> p50/p99/max (target: drivelog p99 < 2 ms) and the naive loop's final drift;
(2) throughput: the whole file unpaced into a null sink vs a bare MCAP read of the same file (mcap reader,
    CRCs on, log-time order), in ticks/s and actor-states/s (target throughput_ratio >= 0.8); plus the same
    with every record decoded on both sides (decoded_throughput_ratio);
(3) view: ``drivelog view``'s work (read, collect, send_columns, write .rrd) for a ~10-minute urban run vs
    reading the same run and logging the same entities with per-tick ``rr.log`` calls
    (view_speedup_ratio = per-tick time / view time).
The recording is made once and cached under ~/.cache/drivelog/bench-replay. Rounds alternate baseline and
drivelog; the best round of each is reported. The last line is JSON.

    python bench/replay.py            # 11 urban episodes (~12,000 ticks), 60 s paced each way (~3 minutes)
    python bench/replay.py --quick    # CI: one episode of up to 300 ticks, 3 s paced each way (< 60 s)
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "false")

import numpy as np

from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig
from drivelog.replay import NullSink, Pacer, PacerConfig, RunSource, Selection
from drivelog.store import codec
from drivelog.store.channels import TICK_NS, TICK_S, Channel
from drivelog.store.home import Home

CACHE = Path(os.environ.get("DRIVELOG_BENCH_CACHE", Path.home() / ".cache" / "drivelog" / "bench-replay"))
FULL = {"episodes": 11, "max_steps": 2000, "paced_s": 60.0, "rounds": 3}
QUICK = {"episodes": 1, "max_steps": 300, "paced_s": 3.0, "rounds": 1}


def ensure_run(episodes: int, max_steps: int) -> Path:
    """The cached urban/idm/seed-7 recording with these settings; recorded on first use."""
    home = Home(CACHE)
    run_id = f"bench-urban-idm-s7-e{episodes}x{max_steps}"
    path = home.run_file(run_id)
    if not path.exists():
        print(f"recording {run_id} into {CACHE} (once) ...", flush=True)
        config = RunConfig(scenario="urban", driver="idm", seed=7, episodes=episodes,
                           session=SessionConfig(max_steps=max_steps), run_id=run_id)
        Recorder(home, config, make_driver("idm")).record()
    return path


# ---------------------------------------------------------------------------------------------- pacing
def paced_drivelog(path: Path, seconds: float) -> np.ndarray:
    """Per-tick lateness (ns) of drivelog's pacer at rate 1.0 over the first ``seconds`` of the run."""
    pacer = Pacer(PacerConfig(rate=1.0))
    with RunSource(path, Selection(end_s=seconds)) as source, NullSink() as sink:
        for rec in pacer.pace(source):
            sink.send(rec)
    return pacer.stats.lateness_ns


def paced_naive(path: Path, seconds: float) -> np.ndarray:
    """The common loop: send a tick's records, then ``time.sleep(0.05)``; lateness vs the absolute schedule."""
    lateness: list[int] = []
    with RunSource(path, Selection(end_s=seconds)) as source, NullSink() as sink:
        t0 = current = None
        for rec in source:
            if rec.log_time_ns != current:
                if current is not None:
                    time.sleep(TICK_S)
                now = time.perf_counter_ns()
                if t0 is None:
                    t0 = now - rec.log_time_ns
                else:
                    lateness.append(now - (t0 + rec.log_time_ns))
                current = rec.log_time_ns
            sink.send(rec)
    return np.asarray(lateness, dtype=np.int64)


# ------------------------------------------------------------------------------------------ throughput
def bare_read(path: Path, decode: bool) -> tuple[float, int]:
    """Seconds and ticks for a bare mcap read of the file (and codec.decode of each message when asked)."""
    from mcap.reader import make_reader

    ticks = 0
    started = time.perf_counter()
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
            if decode:
                codec.decode(Channel(channel.topic), message.data)
            if channel.topic == "ego":
                ticks += 1
    return time.perf_counter() - started, ticks


def replay_max(path: Path, decode: bool) -> tuple[float, int]:
    """Seconds and ticks for drivelog's unpaced replay of the whole file into a null sink."""
    pacer = Pacer(PacerConfig(rate=None))
    ticks = 0
    started = time.perf_counter()
    with RunSource(path) as source, NullSink() as sink:
        for rec in pacer.pace(source):
            if decode:
                rec.record  # noqa: B018 - the decode is the point
            if rec.channel is Channel.EGO:
                ticks += 1
            sink.send(rec)
    return time.perf_counter() - started, ticks


def actor_states(path: Path) -> int:
    with RunSource(path, Selection(channels=(Channel.ACTORS,))) as source:
        return sum(len(rec.record) for rec in source)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ view
def view_drivelog(path: Path, out: Path) -> float:
    from drivelog.replay.rerun_view import write_view
    from drivelog.replay.view_data import collect

    started = time.perf_counter()
    with RunSource(path) as source:
        series = collect(source.run_id, source, source.attachments())
    write_view([series], out=out)
    return time.perf_counter() - started


def view_per_tick(path: Path, out: Path) -> float:
    """The same entities logged tick by tick with ``rr.log`` (map static once, as a fair baseline)."""
    import rerun as rr

    from drivelog.replay.rerun_view import TLS_COLORS, TTC_PLOT_MAX_S, tls_class
    from drivelog.replay.view_data import event_text, load_lanes

    started = time.perf_counter()
    rec = rr.RecordingStream("drivelog-bench", recording_id="per-tick")
    rec.save(out)
    with RunSource(path) as source:
        _, lanes = load_lanes(source.attachments())
        rec.log("run/world/map", rr.LineStrips2D(lanes), static=True)
        for r in source:
            rec.set_time("sim_time", duration=np.timedelta64(r.log_time_ns, "ns"))
            x = r.record
            if isinstance(x, codec.Ego):
                rec.log("run/world/ego", rr.Points2D([[x.x_m, x.y_m]]))
                for name in ("speed_mps", "accel_mps2", "jerk_mps3"):
                    rec.log(f"run/plots/{name}", rr.Scalars(getattr(x, name)))
                rec.log("run/plots/ttc_s", rr.Scalars(min(x.ttc_s, TTC_PLOT_MAX_S)))
            elif isinstance(x, codec.Actors):
                rec.log("run/world/actors", rr.Points2D(np.column_stack([x.x_m, x.y_m])))
            elif isinstance(x, codec.Tls):
                colors = [TLS_COLORS[tls_class(s)] for s in x.state]
                rec.log("run/world/tls", rr.Points2D(np.column_stack([x.x_m, x.y_m]), colors=colors))
            elif isinstance(x, codec.Event):
                rec.log("run/events", rr.TextLog(event_text(x)))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - started


# ------------------------------------------------------------------------------------------------ main
def _ms(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) / 1e6 if len(values) else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short recording, 3 s paced (CI)")
    cfg = QUICK if parser.parse_args().quick else FULL
    path = ensure_run(int(cfg["episodes"]), int(cfg["max_steps"]))
    states = actor_states(path)
    seconds = float(cfg["paced_s"])

    naive = paced_naive(path, seconds)
    ours = paced_drivelog(path, seconds)
    print(f"pacing over {len(ours) + 1} ticks ({seconds:g} s at 20 Hz):")
    print(f"  naive sleep loop   p50 {_ms(naive, 50):8.3f} ms  p99 {_ms(naive, 99):8.3f} ms  "
          f"drift at end {naive[-1] / 1e6 if len(naive) else float('nan'):8.1f} ms")
    print(f"  drivelog pacer     p50 {_ms(ours, 50):8.3f} ms  p99 {_ms(ours, 99):8.3f} ms  "
          f"max {_ms(ours, 100):.3f} ms   (target p99 < 2 ms)")

    best: dict[str, tuple[float, int]] = {}
    for _ in range(int(cfg["rounds"])):
        for name, fn, decode in (("bare", bare_read, False), ("ours", replay_max, False),
                                 ("bare_dec", bare_read, True), ("ours_dec", replay_max, True)):
            took = fn(path, decode)
            if name not in best or took[0] < best[name][0]:
                best[name] = took
    ticks = best["ours"][1]
    rate = {name: ticks / took for name, (took, _) in best.items()}
    ratio, ratio_dec = rate["ours"] / rate["bare"], rate["ours_dec"] / rate["bare_dec"]
    per_tick_states = states / ticks if ticks else 0.0
    print(f"throughput over {ticks} ticks, {states} actor states ({path.stat().st_size / 1e6:.1f} MB):")
    for label, key in (("bare MCAP read", "bare"), ("drivelog replay max", "ours"),
                       ("bare read + decode", "bare_dec"), ("replay max + decode", "ours_dec")):
        print(f"  {label:<22} {rate[key]:10.0f} ticks/s  {rate[key] * per_tick_states:12.0f} actor-states/s")
    print(f"  throughput_ratio {ratio:.2f} (target >= 0.8), decoded {ratio_dec:.2f}")

    with tempfile.TemporaryDirectory(prefix="drivelog-bench-view-") as tmp:
        per_tick_s = view_per_tick(path, Path(tmp) / "per_tick.rrd")
        view_s = view_drivelog(path, Path(tmp) / "view.rrd")
    print(f"view of {ticks} ticks ({ticks * TICK_NS / 60e9:.1f} min of sim time):")
    print(f"  per-tick rr.log {per_tick_s:7.2f} s   drivelog view (send_columns) {view_s:7.2f} s   "
          f"speed-up {per_tick_s / view_s:.1f}x")
    print(json.dumps({
        "bench": "replay", "quick": cfg is QUICK, "ticks": ticks, "actor_states": states,
        "paced_ticks": int(len(ours) + 1), "jitter_p50_ms": round(_ms(ours, 50), 4),
        "jitter_p99_ms": round(_ms(ours, 99), 4), "jitter_max_ms": round(_ms(ours, 100), 4),
        "naive_jitter_p99_ms": round(_ms(naive, 99), 3),
        "naive_drift_ms": round(float(naive[-1]) / 1e6, 3) if len(naive) else None,
        "ticks_per_s": round(rate["ours"]), "actor_states_per_s": round(rate["ours"] * per_tick_states),
        "bare_ticks_per_s": round(rate["bare"]), "throughput_ratio": round(ratio, 3),
        "decoded_throughput_ratio": round(ratio_dec, 3), "view_s": round(view_s, 3),
        "per_tick_log_s": round(per_tick_s, 3), "view_speedup_ratio": round(per_tick_s / view_s, 2),
    }))


if __name__ == "__main__":
    main()
