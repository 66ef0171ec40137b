"""Scenarios: a road network plus seeded background traffic and a seeded ego route.

Everything an episode needs is derived from ``(scenario, episode_seed)``, written as a SUMO route file, and
attached to the recording, so SUMO alone can re-simulate the traffic (``sumo -n NET -r ROUTES ...``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivelog.errors import NotFoundError, SimulationError
from drivelog.ingest.sim.networks import NetworkFiles, build_network
from drivelog.ingest.sim.roadnet import RoadNet

EGO_ID = "ego"


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A named, seeded traffic scenario."""

    name: str
    description: str
    builder: str
    """Network builder: ``grid`` (netgenerate) or ``suburban`` (plain XML + netconvert)."""
    network_params: dict[str, float] = field(default_factory=dict)
    initial_vehicles: int
    """Background vehicles departing during the warm-up."""
    inflow_per_s: float
    """Background vehicles departing per second after the warm-up."""
    horizon_s: float = 130.0
    """Background departures are generated up to this simulation time (s)."""
    warmup_s: float = 8.0
    """The ego departs at this simulation time (s); ticks before it are not recorded."""
    ego_route_m: tuple[float, float]
    """Driving-distance range (m) of the ego's route, from the start of its first edge to its end."""

    def network(self, cache_dir: Path) -> NetworkFiles:
        return build_network(self.name, self.builder, self.network_params, cache_dir)


SCENARIOS: dict[str, Scenario] = {
    s.name: s for s in (
        Scenario(
            name="urban",
            description="CARLA Town 10 analogue: dense 5x5 signalised grid, 110 m blocks, 2 lanes, 50 km/h, "
                        "heavy traffic",
            builder="grid",
            network_params={"blocks": 5, "block_m": 110.0, "lanes": 2, "speed_mps": 13.89},
            initial_vehicles=70, inflow_per_s=1.1, ego_route_m=(300.0, 600.0),
        ),
        Scenario(
            name="suburban",
            description="CARLA Town 5 analogue: 3x3 arterials, 400 m spacing, 70 km/h, a roundabout, "
                        "signalised and priority junctions, lighter traffic",
            builder="suburban",
            network_params={"spacing_m": 400.0, "speed_mps": 19.44},
            initial_vehicles=40, inflow_per_s=0.6, ego_route_m=(400.0, 800.0),
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise NotFoundError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}",
                            flag="--scenario") from None


MAX_RUN_SEED = (2**31 - 1 - 999) // 1000
"""Largest run seed whose 1,000 episode seeds all fit SUMO's 32-bit ``--seed`` (2,147,482)."""


def episode_seed(run_seed: int, episode: int) -> int:
    """The seed of one episode: distinct for every (run seed, episode < 1000)."""
    return run_seed * 1000 + episode


@dataclass(frozen=True, slots=True)
class EpisodePlan:
    """One episode's traffic: the route file text and the ego's origin/destination edges."""

    seed: int
    routes_xml: str
    ego_from: str
    ego_to: str


RouteLength = Callable[[str, str], float]
"""Driving distance (m) from the start of one edge to the end of another; inf when unreachable."""


def plan_episode(scenario: Scenario, net: RoadNet, seed: int, route_length: RouteLength) -> EpisodePlan:
    """Seeded background trips and ego route for one episode (pure function of its inputs)."""
    rng = np.random.default_rng(seed)
    edges = sorted(e for e, edge in net.edges.items() if edge.length_m > 20.0)
    lo, hi = scenario.ego_route_m
    for _ in range(10_000):
        i, j = rng.integers(len(edges), size=2)
        if i != j and lo <= route_length(edges[i], edges[j]) <= hi:
            ego_from, ego_to = edges[i], edges[j]
            break
    else:
        raise SimulationError(f"no ego route of {lo:.0f}-{hi:.0f} m in scenario {scenario.name}")
    n_later = int(scenario.inflow_per_s * (scenario.horizon_s - scenario.warmup_s))
    departs = np.concatenate([
        np.sort(rng.uniform(0.0, scenario.warmup_s, scenario.initial_vehicles)),
        np.sort(rng.uniform(scenario.warmup_s, scenario.horizon_s, n_later)),
    ])
    trips = []
    for k, depart in enumerate(departs):
        a, b = rng.choice(len(edges), size=2, replace=False)
        trips.append((round(float(depart), 2), f'    <trip id="bg{k}" type="car" depart="{depart:.2f}" '
                      f'from="{edges[a]}" to="{edges[b]}" departLane="best" departPos="random_free" '
                      f'departSpeed="max"/>'))
    ego_depart = round(scenario.warmup_s, 2)
    trips.append((ego_depart, f'    <trip id="{EGO_ID}" type="ego" depart="{ego_depart:.2f}" from="{ego_from}" '
                  f'to="{ego_to}" departLane="best" departSpeed="0"/>'))
    trips.sort(key=lambda t: t[0])
    body = "\n".join(t[1] for t in trips)
    # The background names its car-following model (SUMO's default, Krauss) and the ego's vType does not: a
    # driver's model reaches the ego alone, as SUMO's default (``session.sumo_args``), and this file is the same
    # whoever drives.
    xml = ("<routes>\n"
           '    <vType id="car" carFollowModel="Krauss" accel="2.6" decel="4.5" sigma="0.5" length="4.5" '
           'minGap="2.5" maxSpeed="40" speedDev="0.1"/>\n'
           '    <vType id="ego" accel="3.0" decel="6.0" emergencyDecel="9.0" sigma="0" length="4.5" '
           'minGap="2.5" maxSpeed="40" color="1,0,0"/>\n'
           f"{body}\n</routes>\n")
    return EpisodePlan(seed, xml, ego_from, ego_to)
