"""Actor radius: what recording only the actors near the ego buys a training rollout, in ticks/s and bytes.

Issue 30's product question: training rollouts could record only the actors within the observation's reach
plus a margin (``--actor-radius``), since any episode re-simulates in full from its recording's provenance. This
bench records the same urban episodes (the random driver inside the ``sumo`` guard, as a policy acts in
training; the same run seed, so the same simulation vehicle for vehicle: the radius changes what is captured
and written, never what SUMO computes) twice per round, back to back and in alternating order:

(a) every actor recorded (``actor_radius_m`` None, the default);
(b) the actors within ``--radius`` m of the ego (default: the leader lookahead, the observation's farthest
    reach, 100 m, plus a 20 m margin).

Prints the ticks/s and the MCAP bytes per tick of both, the speed-up ticks/s(b) / ticks/s(a) (the median of the
rounds' ratios), the size ratio, and a JSON last line. The decision to make it the default rests on the speed-up.

    python bench/actor_radius.py                 # 5 rounds x 3 urban episodes x up to 2,000 ticks
    python bench/actor_radius.py --quick         # CI: 1 round, 1 episode of 200 ticks
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.home import Home
from drivelog.store.metrics import LEADER_LOOKAHEAD_M

MARGIN_M = 20.0


def record(home: Home, seed: int, episodes: int, max_steps: int, radius: float | None, run_id: str
           ) -> tuple[float, int, int, int]:
    """Seconds, ticks, actor states and file bytes of one recording."""
    config = RunConfig(scenario="urban", driver="random", seed=seed, episodes=episodes, run_id=run_id,
                       session=SessionConfig(max_steps=max_steps, guard="sumo", actor_radius_m=radius),
                       overwrite=True)
    started = time.perf_counter()
    summary = Recorder(home, config, make_driver("random")).record()
    elapsed = time.perf_counter() - started
    assert summary.path is not None
    return elapsed, summary.ticks, summary.actor_states, summary.path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--radius", type=float, default=LEADER_LOOKAHEAD_M + MARGIN_M, help="metres (default 120)")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    rounds, episodes, max_steps = (1, 1, 200) if args.quick else (5, 3, 2000)
    rows: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        record(home, args.seed, 1, 20, None, "warm")  # build the network, warm caches
        for r in range(rounds):
            arms = [("all", None), ("near", args.radius)]
            got = {}
            for name, radius in arms if r % 2 == 0 else arms[::-1]:
                got[name] = record(home, args.seed, episodes, max_steps, radius, f"r{r}-{name}")
            (ta, na, sa, ba), (tb, nb, sb, bb) = got["all"], got["near"]
            if na != nb:
                raise SystemExit(f"actor_radius: the arms recorded {na} and {nb} ticks: not the same simulation")
            rows.append({"all_tps": na / ta, "near_tps": nb / tb, "speedup": ta / tb,
                         "all_bytes_per_tick": ba / na, "near_bytes_per_tick": bb / nb,
                         "all_actors_per_tick": sa / na, "near_actors_per_tick": sb / nb})
            row = rows[-1]
            print(f"round {r}: all actors {row['all_tps']:,.0f} ticks/s, {row['all_bytes_per_tick']:,.0f} B/tick, "
                  f"{row['all_actors_per_tick']:.1f} actors/tick; within {args.radius:g} m {row['near_tps']:,.0f} "
                  f"ticks/s, {row['near_bytes_per_tick']:,.0f} B/tick, {row['near_actors_per_tick']:.1f} actors/tick;"
                  f" speed-up {row['speedup']:.3f}", flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    size_ratio = med["near_bytes_per_tick"] / med["all_bytes_per_tick"]
    print(f"within {args.radius:g} m: speed-up {med['speedup']:.3f} in ticks/s (median of {rounds} rounds), "
          f"{size_ratio:.2f}x the bytes per tick")
    print(json.dumps({"bench": "actor_radius", "quick": args.quick, "radius_m": args.radius, "rounds": rounds,
                      "episodes": episodes, "all_ticks_per_s": round(med["all_tps"]),
                      "near_ticks_per_s": round(med["near_tps"]), "speedup": round(med["speedup"], 4),
                      "round_speedups": [round(r["speedup"], 4) for r in rows],
                      "all_bytes_per_tick": round(med["all_bytes_per_tick"]),
                      "near_bytes_per_tick": round(med["near_bytes_per_tick"]), "size_ratio": round(size_ratio, 4),
                      "all_actors_per_tick": round(med["all_actors_per_tick"], 1),
                      "near_actors_per_tick": round(med["near_actors_per_tick"], 1), "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
