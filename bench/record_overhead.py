"""Recorder overhead: a bare libsumo loop vs the full recorder to MCAP, same scenario, seed and ticks.

(a) bare: load the same episode files, warm up, then per tick the same libsumo calls the recorder makes
    (simulationStep, getIDList, 4 getters per vehicle, the ego's leader/TLS/lane/route getters, all TLS states,
    collisions, arrivals, teleports), for exactly the ticks the recorder recorded;
(b) drivelog: Recorder -> MCAP (encode, metrics, observation, reward, write), every vehicle captured. With the
    compiled step (ingest/_sumostep.cpp) and two CPUs, the recorder builds, encodes and writes each tick on a
    writer thread while SUMO computes the next one; the JSON says which path ran (writer_thread).
Rounds alternate a and b. Prints vehicle-states/s of both and overhead_ratio = time(b) / time(a) per
vehicle-state (target <= 1.25). The last line is JSON.

    python bench/record_overhead.py            # 3 rounds x 3 urban episodes (a few minutes)
    python bench/record_overhead.py --quick    # CI: 1 round, 1 short episode
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from drivelog.ingest.drivers import make_driver
from drivelog.ingest.recorder import Recorder, RunConfig, uses_writer_thread
from drivelog.ingest.roadnet import RoadNet
from drivelog.ingest.scenarios import EGO_ID, episode_seed, get_scenario, plan_episode
from drivelog.ingest.session import SessionConfig, sumo_args
from drivelog.ingest.sumo import SumoSim
from drivelog.store.home import Home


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
            sim.load(sumo_args(str(net.path), str(routes), s))
            while EGO_ID not in t.vehicle.getIDList():
                t.simulationStep()
            tls_ids = list(t.trafficlight.getIDList())
            v = t.vehicle
            for step in range(n_ticks):
                if step:
                    t.simulationStep()
                ids = v.getIDList()
                if EGO_ID not in ids:
                    break
                _p = [v.getPosition3D(i) for i in ids]
                _s = [v.getSpeed(i) for i in ids]
                _a = [v.getAcceleration(i) for i in ids]
                _g = [v.getAngle(i) for i in ids]
                leader = v.getLeader(EGO_ID, 100.0)
                if leader and leader[0]:
                    v.getMinGap(EGO_ID)
                    v.getSpeed(leader[0])
                v.getNextTLS(EGO_ID), v.getLaneID(EGO_ID), v.getLaneIndex(EGO_ID), v.getRoadID(EGO_ID)
                v.getDrivingDistance(EGO_ID, plan.ego_to, roadnet.edges[plan.ego_to].length_m)
                v.getDistance(EGO_ID), v.getAllowedSpeed(EGO_ID)
                _l = [t.trafficlight.getRedYellowGreenState(i) for i in tls_ids]
                t.simulation.getCollisions(), t.simulation.getArrivedIDList()
                t.simulation.getStartingTeleportIDList()
                states += len(ids)
            elapsed += time.perf_counter() - start
    return elapsed, states


def recorder_run(home: Home, scenario: str, seed: int, episodes: int, max_steps: int) -> tuple[float, int, list[int]]:
    config = RunConfig(scenario=scenario, driver="idm", seed=seed, episodes=episodes,
                       session=SessionConfig(max_steps=max_steps))
    start = time.perf_counter()
    summary = Recorder(home, config, make_driver("idm")).record()
    elapsed = time.perf_counter() - start
    # vehicle-states: actors plus the ego, per tick
    return elapsed, summary.actor_states + summary.ticks, [e.metrics.steps for e in summary.episodes]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    rounds, episodes, max_steps = (1, 1, 200) if args.quick else (3, 3, 2000)
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        recorder_run(home, args.scenario, args.seed, 1, 20)  # build the network, warm caches
        a_rates, b_rates = [], []
        for r in range(rounds):
            tb, nb, ticks = recorder_run(home, args.scenario, args.seed, episodes, max_steps)
            ta, na = bare_loop(home, args.scenario, args.seed, ticks)
            a_rates.append(na / ta)
            b_rates.append(nb / tb)
            print(f"round {r}: bare {na / ta:,.0f} vehicle-states/s ({na} in {ta:.2f} s), "
                  f"recorder {nb / tb:,.0f} vehicle-states/s ({nb} in {tb:.2f} s), ratio {ta and (tb / nb) / (ta / na):.3f}")
    a, b = statistics.median(a_rates), statistics.median(b_rates)
    ratio = a / b
    print(f"bare {a:,.0f} vehicle-states/s, recorder {b:,.0f} vehicle-states/s, "
          f"overhead ratio (time per state, b/a) {ratio:.3f} (target <= 1.25)")
    print(json.dumps({"bench": "record_overhead", "scenario": args.scenario, "quick": args.quick,
                      "bare_vehicle_states_per_s": round(a), "recorder_vehicle_states_per_s": round(b),
                      "overhead_ratio": round(ratio, 4), "target_ratio": 1.25,
                      "writer_thread": uses_writer_thread(SumoSim().releases_gil), "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
