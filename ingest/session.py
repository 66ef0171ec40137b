"""A scenario session: episodes of one ego among background traffic, stepped tick by tick (0.05 s).

The session owns the simulation (one per process), turns raw SUMO state into drivelog records with the store's
metric definitions, and decides episode outcomes. Recorders and training environments both drive a session.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

from drivelog.errors import ConfigError, SimulationError
from drivelog.ingest.networks import NetworkFiles
from drivelog.ingest.roadnet import RoadNet
from drivelog.ingest.scenarios import EGO_ID, EpisodePlan, Scenario, plan_episode
from drivelog.ingest.shaping import ACTIONS, RewardConfig, observe
from drivelog.ingest.sumo import SumoSim, VehicleStates
from drivelog.store import metrics
from drivelog.store.channels import TICK_NS, TICK_S
from drivelog.store.codec import Actors, Ego, Event, Tls

SPEED_MODE_CONTROLLED = 32
"""Only bit 5 set: no safe-speed, accel/decel-limit, right-of-way or red-light checks (collisions possible)."""
LANE_CHANGE_MODE_CONTROLLED = 257
"""Strategic changes to stay on the route (bits 0–1 = 1) and collision-free TraCI lane requests (bits 8–9 = 1)."""


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    """How a session runs its episodes."""

    max_steps: int = metrics.MAX_EPISODE_TICKS
    """Ticks before an episode times out (truncated)."""
    stall_ticks: int = 1200
    """Consecutive ticks below 0.1 m/s after which the episode ends as stalled (60 s)."""
    actor_radius_m: float | None = None
    """Record only actors within this distance of the ego; None records every vehicle."""
    leader_lookahead_m: float = 100.0
    """How far ahead SUMO looks for a leader (m)."""
    insert_timeout_s: float = 60.0
    """How long after its departure time the ego may wait for insertion (s)."""
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ConfigError("max steps must be at least 1", flag="--max-steps")
        if self.actor_radius_m is not None and self.actor_radius_m <= 0:
            raise ConfigError("actor radius must be positive", flag="--actor-radius")


@dataclass(slots=True)
class Tick:
    """One tick's records. ``ego.action`` is filled by whoever chooses the action (the recorder or env)."""

    ego: Ego
    actors: Actors
    tls: Tls
    events: list[Event]
    done: bool = False
    outcome: str | None = None
    metrics: metrics.EpisodeMetrics | None = None


@dataclass
class _Episode:
    index: int
    seed: int
    plan: EpisodePlan
    controlled: bool
    route_total_m: float = 0.0
    step: int = 0
    prev_accel: float | None = None
    prev_distance_m: float = 0.0
    prev_tls: tuple[str, int, float, str] | None = None
    prev_lane: str = ""
    stopped_ticks: int = 0
    series: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in (
        "accel", "ttc", "speed", "distance", "progress", "reward", "collision", "red_light")})


def sumo_args(net: str, routes: str, seed: int) -> list[str]:
    """The SUMO options of an episode (file names as given)."""
    return ["-n", net, "-r", routes, "--step-length", str(TICK_S), "--seed", str(seed),
            "--collision.action", "warn", "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
            "--time-to-teleport", "120", "--no-step-log", "true", "--no-warnings", "true",
            "--ignore-route-errors", "true", "--begin", "0"]


class Session:
    """Runs episodes of ``scenario`` on ``network``. Context manager around the one libsumo simulation."""

    def __init__(self, scenario: Scenario, network: NetworkFiles, config: SessionConfig = SessionConfig()) -> None:
        self.scenario = scenario
        self.network = network
        self.config = config
        self.roadnet = RoadNet.load(network.path)
        self._sim = SumoSim()
        self._tmp = tempfile.TemporaryDirectory(prefix="drivelog-session-")
        self._tick = 0  # run-wide tick counter: sim_time_ns = tick * TICK_NS, never goes back
        self._ep: _Episode | None = None
        self._tls_ids: list[str] = []
        self._tls_x = self._tls_y = np.zeros(0, dtype=np.float32)
        self._last: Tick | None = None
        self._route_cache: dict[tuple[str, str], float] = {}

    def _route_lengths(self, a: str, b: str) -> float:
        key = (a, b)
        if key not in self._route_cache:
            self._route_cache[key] = self.route_length_m(a, b)
        return self._route_cache[key]

    def __enter__(self) -> Session:
        self._sim.__enter__()
        try:  # the network alone, so the planner can ask SUMO's router for route lengths
            self._sim.load(["-n", str(self.network.path), "--no-step-log", "true", "--no-warnings", "true"])
        except BaseException:
            self._sim.close()
            raise
        return self

    def route_length_m(self, from_edge: str, to_edge: str) -> float:
        """Driving distance of SUMO's fastest route between two edges (m), inf when none."""
        try:
            stage = self._sim.t.simulation.findRoute(from_edge, to_edge)
        except Exception:  # noqa: BLE001 - libsumo raises TraCIException for unreachable pairs
            return math.inf
        return float(stage.length) if stage.edges else math.inf

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self._sim.close()
        self._tmp.cleanup()

    @property
    def sim_time_ns(self) -> int:
        return self._tick * TICK_NS

    def episode_args(self, episode: int, routes_name: str | None = None) -> list[str]:
        """SUMO options of an episode with file names as attached to a recording."""
        assert self._ep is not None
        return sumo_args(self.network.path.name, routes_name or f"episode-{episode:04d}.rou.xml", self._ep.seed)

    @property
    def plan(self) -> EpisodePlan:
        assert self._ep is not None
        return self._ep.plan

    def begin_episode(self, episode: int, seed: int, *, controlled: bool) -> Tick:
        """Load the episode's traffic, run the warm-up until the ego is in the network, return tick 0."""
        plan = plan_episode(self.scenario, self.roadnet, seed, self._route_lengths)
        routes = Path(self._tmp.name) / f"episode-{episode:04d}.rou.xml"
        routes.write_text(plan.routes_xml)
        self._sim.load(sumo_args(str(self.network.path), str(routes), seed))
        if self._ep is not None:
            self._tick += 1  # the next episode's first tick follows the last one's: time never repeats
        self._ep = _Episode(episode, seed, plan, controlled)
        self._last = None
        t = self._sim.t
        deadline = self.scenario.warmup_s + self.config.insert_timeout_s
        while EGO_ID not in t.vehicle.getIDList():
            if self._sim.time_s() > deadline:
                raise SimulationError(f"ego could not be inserted within {deadline:.0f} s (seed {seed})")
            self._sim.step()
        if controlled:
            t.vehicle.setSpeedMode(EGO_ID, SPEED_MODE_CONTROLLED)
            t.vehicle.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_CONTROLLED)
        self._tls_ids = self._sim.tls_ids()
        xy = np.array([self.roadnet.tls_position(i) for i in self._tls_ids], dtype=np.float32).reshape(-1, 2)
        self._tls_x, self._tls_y = xy[:, 0].copy(), xy[:, 1].copy()  # contiguous: encoded every tick
        self._ep.route_total_m = self._remaining_m()
        self._ep.prev_distance_m = float(t.vehicle.getDistance(EGO_ID))
        start = Event(episode, 0, self.sim_time_ns, "episode_start", detail_json=json.dumps({
            "seed": seed, "ego_from": plan.ego_from, "ego_to": plan.ego_to, "controlled": controlled,
            "route_length_m": round(self._ep.route_total_m, 3), "sumo_args": self.episode_args(episode),
        }, sort_keys=True))
        return self._observe([start], arrived=False)

    def step(self, action: int | None) -> Tick:
        """Apply ``action`` (an index into :data:`ACTIONS`, or None to let SUMO drive), advance one tick."""
        ep = self._ep
        if ep is None or (self._last is not None and self._last.done):
            raise SimulationError("step() called without a running episode; call begin_episode() first")
        if action is not None:
            self._apply(action)
        self._sim.step()
        self._tick += 1
        ep.step += 1
        return self._observe([], arrived=EGO_ID in self._sim.arrived_ids())

    def _apply(self, action: int) -> None:
        if not 0 <= action < len(ACTIONS):
            raise ConfigError(f"action {action} out of range 0..{len(ACTIONS) - 1}")
        spec, v = ACTIONS[action], self._sim.t.vehicle
        v.setAcceleration(EGO_ID, spec.accel_mps2, TICK_S)
        if spec.lane_change:
            lane_id = v.getLaneID(EGO_ID)
            edge = self.roadnet.edges.get(v.getRoadID(EGO_ID))
            target = v.getLaneIndex(EGO_ID) + spec.lane_change
            if edge is not None and not lane_id.startswith(":") and 0 <= target < len(edge.lanes):
                v.changeLane(EGO_ID, target, 1.0)

    def _remaining_m(self) -> float:
        assert self._ep is not None
        to = self.roadnet.edges[self._ep.plan.ego_to]
        d = float(self._sim.t.vehicle.getDrivingDistance(EGO_ID, to.id, to.length_m))
        return d if d >= 0 else math.inf

    def _observe(self, events: list[Event], *, arrived: bool) -> Tick:
        ep = self._ep
        assert ep is not None
        ids = self._sim.vehicle_ids()
        try:
            k = ids.index(EGO_ID)
        except ValueError:
            return self._vanished(events, arrived)
        states = self._sim.vehicle_states(ids)
        ego, lane_count = self._ego_record(states, k)
        actors = self._actors_record(states, k, ego)
        tls = Tls(ep.index, ep.step, self.sim_time_ns, self._tls_ids, self._sim.tls_states(self._tls_ids),
                  self._tls_x, self._tls_y)
        ego.obs = observe(ego, lane_count, self.roadnet.bounds, actors.x_m, actors.y_m, actors.speed_mps,
                          actors.distance_m)
        return self._finish_tick(ego, actors, tls, events, arrived)

    def _ego_record(self, states: VehicleStates, k: int) -> tuple[Ego, int]:
        """The ego's record (without obs/action) and the lane count of its edge."""
        ep = self._ep
        assert ep is not None
        v = self._sim.t.vehicle
        x, y, z, speed, accel, angle = states.block[:, k].tolist()
        leader = v.getLeader(EGO_ID, self.config.leader_lookahead_m)
        leader_id, gap, leader_speed = "", math.inf, 0.0
        if leader and leader[0]:
            leader_id, gap = leader[0], float(leader[1]) + float(v.getMinGap(EGO_ID))
            leader_speed = float(v.getSpeed(leader_id))
        next_tls = v.getNextTLS(EGO_ID)
        tls_state, tls_dist = (next_tls[0][3], float(next_tls[0][2])) if next_tls else ("", math.inf)
        lane_id, lane_index = v.getLaneID(EGO_ID), int(v.getLaneIndex(EGO_ID))
        edge = self.roadnet.edges.get(v.getRoadID(EGO_ID))
        remaining = self._remaining_m()
        total = ep.route_total_m if math.isfinite(ep.route_total_m) and ep.route_total_m > 0 else 1.0
        ego = Ego(
            episode=ep.index, step=ep.step, sim_time_ns=self.sim_time_ns,
            x_m=x, y_m=y, z_m=z, heading_deg=angle, speed_mps=speed, accel_mps2=accel,
            jerk_mps3=metrics.jerk_mps3(accel, ep.prev_accel), lane_id=lane_id, lane_index=lane_index,
            route_progress=min(1.0, max(0.0, 1.0 - remaining / total)) if math.isfinite(remaining) else 0.0,
            distance_m=float(v.getDistance(EGO_ID)), route_remaining_m=remaining,
            leader_id=leader_id, leader_gap_m=gap, leader_speed_mps=leader_speed,
            ttc_s=metrics.ttc_s(gap, speed, leader_speed), tls_state=tls_state, tls_distance_m=tls_dist,
            speed_limit_mps=float(v.getAllowedSpeed(EGO_ID)),
        )
        ego.red_light = self._crossed_red(lane_id, next_tls)
        return ego, len(edge.lanes) if edge else 1

    def _crossed_red(self, lane_id: str, next_tls: list) -> bool:  # type: ignore[type-arg]
        """True on the tick the ego enters a junction (normal lane -> internal lane) through a link whose light
        was red on the tick before and is red now."""
        ep = self._ep
        assert ep is not None
        prev, prev_lane = ep.prev_tls, ep.prev_lane
        ep.prev_tls, ep.prev_lane = (tuple(next_tls[0]) if next_tls else None), lane_id  # type: ignore[assignment]
        if prev is None or prev_lane.startswith(":") or not lane_id.startswith(":") or prev[2] > 20.0:
            return False
        state = self._sim.t.trafficlight.getRedYellowGreenState(prev[0])
        return prev[3] in "rR" and prev[1] < len(state) and state[prev[1]] in "rR"

    def _actors_record(self, states: VehicleStates, k: int, ego: Ego) -> Actors:
        ep = self._ep
        assert ep is not None
        src = states.block
        block = np.empty((7, src.shape[1]), dtype=np.float32)  # x y z speed accel angle distance
        block[:6] = src
        block[6] = np.hypot(src[0] - ego.x_m, src[1] - ego.y_m)
        ids = states.ids[:k] + states.ids[k + 1:]
        block = np.concatenate((block[:, :k], block[:, k + 1:]), axis=1)  # all but the ego, rows contiguous
        if self.config.actor_radius_m is not None:
            keep = np.flatnonzero(block[6] <= self.config.actor_radius_m)
            block, ids = block[:, keep], [ids[i] for i in keep.tolist()]
        return Actors(ep.index, ep.step, self.sim_time_ns, ids, *block)

    def _finish_tick(self, ego: Ego, actors: Actors, tls: Tls, events: list[Event], arrived: bool,
                     vanished: bool = False) -> Tick:
        ep = self._ep
        assert ep is not None
        hits = [c for c in self._sim.collisions() if EGO_ID in (c.collider, c.victim)]
        ego.collision = bool(hits)
        if hits:
            ego.ttc_s = 0.0
            other = hits[0].victim if hits[0].collider == EGO_ID else hits[0].collider
            events.append(Event(ep.index, ep.step, ego.sim_time_ns, "collision", other_id=other,
                                detail_json=json.dumps({"type": hits[0].kind}, sort_keys=True)))
        ego.emergency_brake = metrics.emergency_brake_edge(ego.accel_mps2, ep.prev_accel)
        if ego.emergency_brake:
            events.append(Event(ep.index, ep.step, ego.sim_time_ns, "emergency_brake",
                                detail_json=json.dumps({"accel_mps2": round(ego.accel_mps2, 3)})))
        if ego.red_light:
            events.append(Event(ep.index, ep.step, ego.sim_time_ns, "red_light"))
        ep.stopped_ticks = ep.stopped_ticks + 1 if ego.speed_mps < 0.1 else 0
        outcome = self._outcome(ego, arrived, vanished)
        progress_m = max(0.0, ego.distance_m - ep.prev_distance_m) if ep.step else 0.0
        ego.reward = 0.0 if ep.step == 0 and outcome is None else self.config.reward.tick_reward(
            progress_m=progress_m, jerk_mps3=ego.jerk_mps3, ttc_s=ego.ttc_s, speed_mps=ego.speed_mps,
            speed_limit_mps=ego.speed_limit_mps, emergency_brake=ego.emergency_brake, outcome=outcome)
        ego.terminated = outcome not in (None, "timeout")
        ego.truncated = outcome == "timeout"
        ep.prev_accel, ep.prev_distance_m = ego.accel_mps2, ego.distance_m
        s = ep.series
        for key, val in (("accel", ego.accel_mps2), ("ttc", ego.ttc_s), ("speed", ego.speed_mps),
                         ("distance", ego.distance_m), ("progress", ego.route_progress), ("reward", ego.reward),
                         ("collision", ego.collision), ("red_light", ego.red_light)):
            s[key].append(float(val))
        tick = Tick(ego, actors, tls, events)
        if outcome is not None:
            self._end(tick, outcome)
        self._last = tick
        return tick

    def _outcome(self, ego: Ego, arrived: bool, vanished: bool) -> str | None:
        ep = self._ep
        assert ep is not None
        if ego.collision:
            return "collision"
        if ego.red_light:
            return "red_light"
        if arrived or ego.route_remaining_m <= max(3.0, 2 * ego.speed_mps * TICK_S):
            return "success"
        if vanished or ep.stopped_ticks >= self.config.stall_ticks or EGO_ID in self._sim.teleporting_ids():
            return "stalled"
        if ep.step >= self.config.max_steps - 1:
            return "timeout"
        return None

    def _end(self, tick: Tick, outcome: str) -> None:
        ep = self._ep
        assert ep is not None
        s = {k: np.array(v) for k, v in ep.series.items()}
        summary = metrics.summarize_episode(
            outcome=outcome, accel_mps2=s["accel"], ttc=s["ttc"], speed_mps=s["speed"], distance_m=s["distance"],
            route_progress=s["progress"], reward=s["reward"], collision=s["collision"].astype(bool),
            red_light=s["red_light"].astype(bool))
        tick.done, tick.outcome, tick.metrics = True, outcome, summary
        tick.events.append(Event(ep.index, ep.step, tick.ego.sim_time_ns, "episode_end", outcome=outcome,
                                 detail_json=json.dumps(summary.to_dict(), sort_keys=True)))

    def _vanished(self, events: list[Event], arrived: bool) -> Tick:
        """The ego left the network between ticks: arrived (success) or removed/teleported (stalled). Its last
        state is repeated as the episode's final tick."""
        ep, last = self._ep, self._last
        assert ep is not None
        if last is None:
            raise SimulationError("the ego left the network before its first tick")
        ego = Ego(**{name: getattr(last.ego, name) for name in last.ego.__slots__})  # type: ignore[attr-defined]
        ego.step, ego.sim_time_ns, ego.action = ep.step, self.sim_time_ns, -1
        ego.route_remaining_m = 0.0 if arrived else ego.route_remaining_m
        actors = Actors(ep.index, ep.step, self.sim_time_ns, [], *([np.zeros(0, np.float32)] * 7))
        tls = Tls(ep.index, ep.step, self.sim_time_ns, self._tls_ids, self._sim.tls_states(self._tls_ids),
                  self._tls_x, self._tls_y)
        return self._finish_tick(ego, actors, tls, events, arrived, vanished=True)
