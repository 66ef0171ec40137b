"""Recorder overhead: a bare capture loop vs the full recorder to MCAP, same scenario, seed and ticks.

(a) bare: load the same episode files (the same SUMO options: the ego driven by SUMO's IDM as in (b), so the
    same simulation vehicle for vehicle, same_vehicle_states), warm up, then per tick the SUMO step and the
    session's state capture (``SumoSim.capture``: every vehicle's columns, the ego's leader/lights/lane/route
    values, all light states, collisions, arrivals, teleports — the compiled ``_capture`` when built, as the
    session runs it), for exactly the ticks the recorder recorded;
(b) drivelog: Recorder -> MCAP (records, metrics, observation, reward, encode, write), every vehicle captured.
    With the compiled step (ingest/_sumostep.cpp) and two CPUs, the recorder builds, encodes and writes each
    tick on a writer thread while SUMO computes the next one; the JSON says which path ran (writer_thread).
Each round runs (b), then (a) over the ticks (b) recorded, back to back. Prints vehicle-states/s of both and
overhead_ratio = time(b) / time(a) per vehicle-state, the median of the rounds' ratios (target <= 1.05). With
``--busy`` every round is also run with one core kept busy by a child process (a Python spin loop, like
``yes >/dev/null``) that the bench starts before and stops after those measurements: busy_overhead_ratio
(target <= 1.3). The last line is JSON.

    python bench/record_overhead.py                   # 5 rounds x 3 urban episodes x up to 2,000 ticks
    python bench/record_overhead.py --busy            # the same, then each round again beside a busy core
    python bench/record_overhead.py --quick [--busy]  # CI: 1 round, 1 episode of 200 ticks
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from drivelog.ingest.recorder import Recorder, RunConfig, uses_writer_thread
from drivelog.ingest.sim.drivers import car_follow_model, make_driver
from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.ingest.sim.scenarios import EGO_ID, episode_seed, get_scenario, plan_episode
from drivelog.ingest.sim.session import FOE_LOOKAHEAD_M, SessionConfig, sumo_args
from drivelog.ingest.sim.sumo import CaptureSpec, SumoSim
from drivelog.store.home import Home
from drivelog.store.metrics import LEADER_LOOKAHEAD_M

DRIVER = "idm"
"""SUMO drives the ego (its IDM car-following model), in the recorder and in the bare loop alike, so both are the
same simulation, vehicle for vehicle."""


def bare_loop(home: Home, scenario_name: str, seed: int, ticks_per_episode: list[int]) -> tuple[float, int]:
    """Seconds and vehicle-states for the bare loop over the same episodes and tick counts."""
    scenario = get_scenario(scenario_name)
    net = scenario.network(home.networks)
    roadnet = RoadNet.load(net.path)
    states = 0
    elapsed = 0.0
    with SumoSim() as sim, tempfile.TemporaryDirectory() as tmp:
        t = sim.t
        sim.load(["-n", str(net.path), "--no-step-log", "true", "--no-warnings", "true"])

        def length(a: str, b: str) -> float:
            try:
                st = t.simulation.findRoute(a, b)
                return float(st.length) if st.edges else float("inf")
            except Exception:  # noqa: BLE001
                return float("inf")

        for k, n_ticks in enumerate(ticks_per_episode):
            s = episode_seed(seed, k)
            plan = plan_episode(scenario, roadnet, s, length)
            routes = Path(tmp) / f"e{k}.rou.xml"
            routes.write_text(plan.routes_xml)
            start = time.perf_counter()
            sim.load(sumo_args(str(net.path), str(routes), s, car_follow_model(make_driver(DRIVER))))
            while EGO_ID not in t.vehicle.getIDList():
                t.simulationStep()
            to = roadnet.edges[plan.ego_to]
            capture = sim.capture(CaptureSpec(
                ego_id=EGO_ID, to_edge=to.id, to_pos_m=to.length_m, leader_lookahead_m=LEADER_LOOKAHEAD_M,
                foe_lookahead_m=FOE_LOOKAHEAD_M, radius_m=None, tls_ids=tuple(sim.tls_ids())))
            for step in range(n_ticks):
                if step:
                    sim.step()
                state = capture()
                if state.ego is None:
                    break
                states += len(state.actor_ids) + 1
            elapsed += time.perf_counter() - start
    return elapsed, states


def recorder_run(home: Home, scenario: str, seed: int, episodes: int, max_steps: int) -> tuple[float, int, list[int]]:
    config = RunConfig(scenario=scenario, driver=DRIVER, seed=seed, episodes=episodes,
                       session=SessionConfig(max_steps=max_steps))
    start = time.perf_counter()
    summary = Recorder(home, config, make_driver(DRIVER)).record()
    elapsed = time.perf_counter() - start
    # vehicle-states: actors plus the ego, per tick
    return elapsed, summary.actor_states + summary.ticks, [e.metrics.steps for e in summary.episodes]


@contextmanager
def busy_core() -> Iterator[None]:
    """One CPU kept busy by a child process for the duration (started here, stopped on exit)."""
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it get going
        yield
    finally:
        child.terminate()
        child.wait(timeout=10)


SAME_STATES: list[bool] = []
"""Per measured round: whether the bare loop saw exactly the recorder's vehicle-states (the same simulation)."""


def measure(home: Home, scenario: str, seed: int, episodes: int, max_steps: int, label: str) -> tuple[float, float]:
    """(bare, recorder) vehicle-states/s of one round."""
    tb, nb, ticks = recorder_run(home, scenario, seed, episodes, max_steps)
    ta, na = bare_loop(home, scenario, seed, ticks)
    SAME_STATES.append(na == nb)
    print(f"{label}: bare {na / ta:,.0f} vehicle-states/s ({na} in {ta:.2f} s), "
          f"recorder {nb / tb:,.0f} vehicle-states/s ({nb} in {tb:.2f} s), ratio {(tb / nb) / (ta / na):.3f}",
          flush=True)
    return na / ta, nb / tb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--busy", action="store_true", help="also measure beside a core kept busy")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    rounds, episodes, max_steps = (1, 1, 200) if args.quick else (5, 3, 2000)
    quiet: list[tuple[float, float]] = []
    busy: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        recorder_run(home, args.scenario, args.seed, 1, 20)  # build the network, warm caches
        for r in range(rounds):
            quiet.append(measure(home, args.scenario, args.seed, episodes, max_steps, f"round {r}"))
            if args.busy:
                with busy_core():
                    busy.append(measure(home, args.scenario, args.seed, episodes, max_steps, f"round {r}, busy"))
    a, b = statistics.median(x for x, _ in quiet), statistics.median(y for _, y in quiet)
    ratio = statistics.median(x / y for x, y in quiet)  # each round's pair ran back to back
    sim = SumoSim()
    result = {"bench": "record_overhead", "scenario": args.scenario, "quick": args.quick,
              "bare_vehicle_states_per_s": round(a), "recorder_vehicle_states_per_s": round(b),
              "overhead_ratio": round(ratio, 4), "target_ratio": 1.05,
              "round_ratios": [round(x / y, 4) for x, y in quiet],
              "writer_thread": uses_writer_thread(sim.releases_gil), "capture_compiled": sim.captures_compiled,
              "same_vehicle_states": all(SAME_STATES), "cpus": os.cpu_count()}
    print(f"bare {a:,.0f} vehicle-states/s, recorder {b:,.0f} vehicle-states/s, "
          f"overhead ratio (time per state, b/a) {ratio:.3f} (target <= 1.05)")
    if busy:
        ab, bb = statistics.median(x for x, _ in busy), statistics.median(y for _, y in busy)
        busy_ratio = statistics.median(x / y for x, y in busy)
        print(f"beside a busy core: bare {ab:,.0f} vehicle-states/s, recorder {bb:,.0f} vehicle-states/s, "
              f"overhead ratio {busy_ratio:.3f} (target <= 1.3)")
        result.update({"busy_bare_vehicle_states_per_s": round(ab), "busy_recorder_vehicle_states_per_s": round(bb),
                       "busy_overhead_ratio": round(busy_ratio, 4), "busy_target_ratio": 1.3,
                       "busy_round_ratios": [round(x / y, 4) for x, y in busy]})
    print(json.dumps(result))


if __name__ == "__main__":
    main()
