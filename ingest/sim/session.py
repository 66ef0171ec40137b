"""A scenario session: episodes of one ego among background traffic, stepped tick by tick (0.05 s).

The session owns the simulation (one per process), turns raw SUMO state into drivelog records with the store's
metric definitions, and decides episode outcomes. Recorders and training environments both drive a session.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

from drivelog.errors import ConfigError, SimulationError
from drivelog.ingest.sim.networks import NetworkFiles
from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.ingest.sim.scenarios import EGO_ID, EpisodePlan, Scenario, plan_episode
from drivelog.ingest.sim.shaping import (
    ACTION_SETS,
    MAX_BRAKE,
    RewardConfig,
    idm_accel,
    observe,
    red_ahead_m,
    skill_accel,
    speed_control,
)
from drivelog.ingest.sim.sumo import CaptureSpec, Collision, SumoSim, TickState
from drivelog.store import metrics
from drivelog.store.channels import TICK_NS, TICK_S
from drivelog.store.codec import Actors, Ego, Event, Tls
from drivelog.store.metrics import Outcome

SPEED_MODE_CONTROLLED = 32
"""Only bit 5 set: no safe-speed, accel/decel-limit, right-of-way or red-light checks (collisions possible)."""
SPEED_MODE_ASSISTED = 31
"""SUMO's default: safe speed behind leaders, accel/decel limits, right of way, braking for red lights. The
training curriculum's assisted episodes give the ego this mode; evaluation never does."""
IDLE_CLEAR_TLS_M = 40.0
"""A red or yellow light closer than this (m) means the ego is waiting, not idling."""
IDLE_CLEAR_LEADER_M = 15.0
"""A leader closer than this (bumper gap, m) means the ego is queuing, not idling."""
FOE_LOOKAHEAD_M = 60.0
"""How far ahead (m of the ego's route) SUMO's junction foes are looked for (:attr:`RawTick.foe`)."""
LANE_CHANGE_MODE_CONTROLLED = 257
"""Strategic changes to stay on the route (bits 0–1 = 1) and collision-free TraCI lane requests (bits 8–9 = 1)."""


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    """How a session runs its episodes."""

    max_steps: int = metrics.MAX_EPISODE_TICKS
    """Ticks before an episode times out (truncated)."""
    stall_ticks: int = 1200
    """Consecutive ticks below 0.1 m/s after which the episode ends as stalled (60 s): gridlock."""
    idle_ticks: int = 300
    """Ticks below 0.1 m/s with the way free (no red/yellow light within 40 m, no leader within 15 m), counted
    since the ego last moved, after which the episode ends as stalled (15 s): standing in a free road."""
    decision_ticks: int = 10
    """A controlling driver decides every this many ticks (10 = 0.5 s) and its action is held in between;
    every tick is still recorded, and ``ego.action_held`` marks the ticks that were not decisions."""
    action_set: str = "skills"
    """What action indices mean: ``skills`` (stop, stop at the line, follow, target speeds), ``speed`` (target
    speeds) or ``accel`` (the original accelerations and lane changes)."""
    assist: float = 0.0
    """Probability that an episode of a controlled ego is *assisted*: SUMO keeps the ego at a safe speed
    behind leaders and stops it for red lights (speed mode 31). The training curriculum's knob; evaluation
    and recording always run 0 (the real task)."""
    actor_radius_m: float | None = None
    """Record only actors within this distance of the ego; None records every vehicle."""
    insert_timeout_s: float = 60.0
    """How long after its departure time the ego may wait for insertion (s)."""
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ConfigError("max steps must be at least 1", flag="--max-steps")
        if self.actor_radius_m is not None and self.actor_radius_m <= 0:
            raise ConfigError("actor radius must be positive", flag="--actor-radius")
        if not 1 <= self.decision_ticks <= 200:
            raise ConfigError(f"decision ticks must be in [1, 200], got {self.decision_ticks}",
                              flag="--decision-ticks")
        if self.action_set not in ACTION_SETS:
            raise ConfigError(f"unknown action set {self.action_set!r}; choose one of: {', '.join(ACTION_SETS)}",
                              flag="--action-set")
        if not 0.0 <= self.assist <= 1.0:
            raise ConfigError(f"assist must be in [0, 1], got {self.assist}", flag="--assist")
        if self.stall_ticks < 1 or self.idle_ticks < 1:
            raise ConfigError("stall and idle limits must be at least 1 tick", flag="--idle-ticks")

    def is_decision(self, step: int) -> bool:
        """Whether a controlling driver chooses a new action at episode tick ``step``."""
        return step % self.decision_ticks == 0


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
    reward_terms: dict[str, float] | None = None
    """On the episode's last tick: each reward term summed over the episode (``RewardConfig.terms``)."""


@dataclass
class _Episode:
    """One episode's state. The simulation side (``step`` and below, written by :meth:`Session.step_raw`) decides
    the outcome; the record side (``prev_accel`` and below, written by :meth:`Session.assemble`) builds records.
    The two sides may run on different threads, so neither writes the other's fields."""

    index: int
    seed: int
    plan: EpisodePlan
    controlled: bool
    assisted: bool = False
    car_follow_model: str | None = None
    """The ego's car-following model when SUMO drives it (``sumo_args``); None: SUMO's default."""
    route_total_m: float = 0.0
    # simulation side
    step: int = 0
    over: bool = False
    stopped_ticks: int = 0
    idle_ticks: int = 0
    last_limit: float = 0.0
    last_leader: tuple[float, float] = (math.inf, 0.0)
    last_tls_m: float = math.inf
    prev_tls: tuple[str, int, float, str] | None = None
    prev_lane: str = ""
    last_speed: float = 0.0
    last_remaining_m: float = math.inf
    tls_ids: list[str] = field(default_factory=list)
    tls_x: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    tls_y: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    capture: Callable[[], TickState] | None = None
    """This episode's state capture (``SumoSim.capture``)."""
    # record side
    prev_accel: float | None = None
    prev_distance_m: float = 0.0
    last: Tick | None = None
    term_names: tuple[str, ...] = ()
    term_rows: list[tuple[float, ...]] = field(default_factory=list)
    """Each rewarded tick's reward terms (``RewardConfig.terms``, in ``term_names`` order); summed at the end."""
    series: list[tuple[float, ...]] = field(default_factory=list)
    """Per tick: the :data:`_SERIES` values, for the episode's metrics."""


@dataclass(slots=True)
class RawTick:
    """What SUMO said at one tick, gathered on the simulation's thread by :meth:`Session.step_raw` (one state
    capture, ``SumoSim.capture``, which also builds the actor columns and the observation's nearest-actor
    features, and the outcome rule); :meth:`Session.assemble` turns it into a :class:`Tick` (records,
    observation, reward, metrics) without calling libsumo, so it can run on another thread."""

    ep: _Episode
    step: int
    sim_time_ns: int
    events: list[Event]
    ego_state: tuple[float, float, float, float, float, float] | None
    """The ego's x, y, z (m), speed (m/s), acceleration (m/s²), angle (deg); None when it left the network."""
    actor_ids: list[str]
    actors: np.ndarray
    """float32 [7, len(actor_ids)]: the actors record's columns (``capture.ACTOR_ROWS``), this tick's own."""
    near: list[float] | None
    """The observation's nearest-actor features (``shaping.near_features``), from the capture."""
    leader: tuple[str, float, float]
    """Leader id ("" for none), bumper gap incl. min gap (m), leader speed (m/s); none beyond
    ``metrics.LEADER_LOOKAHEAD_M``."""
    next_tls: tuple[str, float]
    """State of the ego's next signal link ("" for none) and its distance (m)."""
    lane: tuple[str, int, int]
    """Lane id, lane index, lane count of the edge."""
    remaining_m: float
    distance_m: float
    speed_limit_mps: float
    tls_states: list[str]
    hits: list[Collision]
    red_light: bool
    outcome: str | None
    idle_free: bool = False
    """Stopped with the way free (see ``SessionConfig.idle_ticks``)."""
    signal_change_s: float = math.inf
    """Seconds until the ego's next signal link changes colour (its SPaT countdown); inf with no light ahead."""
    foe: tuple[float, float, bool] = (math.inf, math.inf, False)
    """The most urgent crossing/merging vehicle at the ego's next junction (SUMO's junction foes within
    :data:`FOE_LOOKAHEAD_M`): the ego's distance to the conflict (m), the foe's time to it (s), whether the ego
    must yield to it. (inf, inf, False) when there is none."""


_SERIES = ("accel", "ttc", "speed", "distance", "progress", "reward", "collision", "red_light")
"""The per-tick values an episode's metrics are computed from (``_Episode.series``)."""


def sumo_args(net: str, routes: str, seed: int, car_follow_model: str | None = None) -> list[str]:
    """The SUMO options of an episode (file names as given). ``car_follow_model`` (SUMO's name, e.g. ``IDM``)
    becomes the default car-following model, which only the ego's vType takes: the background's names its own
    (``scenarios.plan_episode``), so the route file, and with it the traffic, is the same for every driver."""
    model = [] if car_follow_model is None else ["--default.carfollowmodel", car_follow_model]
    return ["-n", net, "-r", routes, "--step-length", str(TICK_S), "--seed", str(seed), *model,
            "--collision.action", "warn", "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
            "--time-to-teleport", "30", "--no-step-log", "true", "--no-warnings", "true",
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
        self._tls_index: dict[str, int] = {}
        self._route_cache: dict[tuple[str, str], float] = {}
        self._tls_programs: dict[str, list[tuple[float, str]]] = {}  # the network's fixed programs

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
    def releases_gil(self) -> bool:
        """Whether stepping lets other Python threads run while SUMO computes (see ``SumoSim.releases_gil``)."""
        return self._sim.releases_gil

    @property
    def sim_time_ns(self) -> int:
        return self._tick * TICK_NS

    def episode_args(self, episode: int, routes_name: str | None = None) -> list[str]:
        """SUMO options of an episode with file names as attached to a recording."""
        assert self._ep is not None
        return sumo_args(self.network.path.name, routes_name or f"episode-{episode:04d}.rou.xml", self._ep.seed,
                         self._ep.car_follow_model)

    @property
    def plan(self) -> EpisodePlan:
        assert self._ep is not None
        return self._ep.plan

    def begin_episode(self, episode: int, seed: int, *, controlled: bool,
                      car_follow_model: str | None = None) -> Tick:
        """Load the episode's traffic, run the warm-up until the ego is in the network, return tick 0.
        ``car_follow_model``: the ego's car-following model (SUMO's name: ``IDM``, ``Krauss``), for a driver that
        lets SUMO drive (``drivers.car_follow_model``); None: SUMO's default, Krauss."""
        return self.assemble(self.begin_episode_raw(episode, seed, controlled=controlled,
                                                    car_follow_model=car_follow_model))

    def step(self, action: int | None) -> Tick:
        """Apply ``action`` (an index into :data:`ACTIONS`, or None to let SUMO drive), advance one tick."""
        return self.assemble(self.step_raw(action))

    # The simulation side: libsumo calls and the outcome rule, on the thread that owns the session.

    def begin_episode_raw(self, episode: int, seed: int, *, controlled: bool,
                          car_follow_model: str | None = None) -> RawTick:
        """:meth:`begin_episode` without :meth:`assemble`."""
        plan = plan_episode(self.scenario, self.roadnet, seed, self._route_lengths)
        routes = Path(self._tmp.name) / f"episode-{episode:04d}.rou.xml"
        routes.write_text(plan.routes_xml)
        self._sim.load(sumo_args(str(self.network.path), str(routes), seed, car_follow_model))
        if self._ep is not None:
            self._tick += 1  # the next episode's first tick follows the last one's: time never repeats
        ep = self._ep = _Episode(episode, seed, plan, controlled, assisted=controlled and assisted(
            self.config.assist, seed), car_follow_model=car_follow_model)
        t = self._sim.t
        deadline = self.scenario.warmup_s + self.config.insert_timeout_s
        while EGO_ID not in t.vehicle.getIDList():
            if self._sim.time_s() > deadline:
                raise SimulationError(f"ego could not be inserted within {deadline:.0f} s (seed {seed})")
            self._sim.step()
        if controlled:
            t.vehicle.setSpeedMode(EGO_ID, SPEED_MODE_ASSISTED if ep.assisted else SPEED_MODE_CONTROLLED)
            t.vehicle.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_CONTROLLED)
        ep.tls_ids = self._sim.tls_ids()
        self._tls_index = {tls: i for i, tls in enumerate(ep.tls_ids)}
        xy = np.array([self.roadnet.tls_position(i) for i in ep.tls_ids], dtype=np.float32).reshape(-1, 2)
        ep.tls_x, ep.tls_y = xy[:, 0].copy(), xy[:, 1].copy()  # contiguous: encoded every tick
        to = self.roadnet.edges[plan.ego_to]
        ep.capture = self._sim.capture(CaptureSpec(
            ego_id=EGO_ID, to_edge=to.id, to_pos_m=to.length_m, leader_lookahead_m=metrics.LEADER_LOOKAHEAD_M,
            foe_lookahead_m=FOE_LOOKAHEAD_M, radius_m=self.config.actor_radius_m, tls_ids=tuple(ep.tls_ids)))
        ep.route_total_m = self._remaining_m()
        ep.prev_distance_m = float(t.vehicle.getDistance(EGO_ID))
        start = Event(episode, 0, self.sim_time_ns, "episode_start", detail_json=json.dumps({
            "seed": seed, "ego_from": plan.ego_from, "ego_to": plan.ego_to, "controlled": controlled,
            "assisted": ep.assisted,
            "route_length_m": round(ep.route_total_m, 3), "sumo_args": self.episode_args(episode),
        }, sort_keys=True))
        return self._collect([start], arrived=False)

    def step_raw(self, action: int | None) -> RawTick:
        """:meth:`step` without :meth:`assemble`: the raw tick is complete, and whether it ends the episode
        (``outcome``) is known, before any record is built."""
        ep = self._ep
        if ep is None or ep.over:
            raise SimulationError("step() called without a running episode; call begin_episode() first")
        if action is not None:
            self._apply(action)
        self._sim.step()
        self._tick += 1
        ep.step += 1
        return self._collect([], arrived=None)

    @property
    def decision_due(self) -> bool:
        """Whether the next :meth:`step` is a decision tick (a controlling driver chooses a new action)."""
        assert self._ep is not None
        return self.config.is_decision(self._ep.step)

    def _apply(self, action: int) -> None:
        """Apply ``action`` for one tick: its acceleration (fixed, a skill's IDM, or the controller towards a
        target speed) from this tick's state. The same action is applied on every tick of its interval; a lane
        change (``accel`` set) is asked for only on the decision tick."""
        actions = ACTION_SETS[self.config.action_set]
        if not 0 <= action < len(actions):
            raise ConfigError(f"action {action} out of range 0..{len(actions) - 1}")
        ep = self._ep
        assert ep is not None
        spec, v = actions[action], self._sim.t.vehicle
        decision = self.config.is_decision(ep.step)
        if spec.skill:
            accel = skill_accel(spec.skill, ep.last_speed, ep.last_limit, *ep.last_leader, ep.last_tls_m)
        elif spec.target_speed is None:
            accel = spec.accel_mps2
        else:
            accel = speed_control(spec.target_speed * ep.last_limit, ep.last_speed, TICK_S)
            if spec.follows_leader and math.isfinite(ep.last_leader[0]):
                accel = min(accel, idm_accel(ep.last_speed, ep.last_limit, *ep.last_leader))
        v.setAcceleration(EGO_ID, max(accel, -MAX_BRAKE), TICK_S)
        if spec.lane_change and decision:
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

    def _collect(self, events: list[Event], *, arrived: bool | None) -> RawTick:
        """The raw tick from this tick's capture; ``arrived`` None: as SUMO reports it."""
        ep = self._ep
        assert ep is not None and ep.capture is not None
        state = ep.capture()
        arrived = state.arrived if arrived is None else arrived
        leader, next_tls, lane = ("", math.inf, 0.0), ("", math.inf), ("", 0, 1)
        distance = speed_limit = 0.0
        red = False
        signal_change, foe = math.inf, (math.inf, math.inf, False)
        if state.ego is None:  # the ego left between ticks: its last state stands (see _vanished)
            speed, remaining = ep.last_speed, 0.0 if arrived else ep.last_remaining_m
        else:
            if state.leader is not None:
                leader = state.leader
            tls_ahead = state.next_tls
            if tls_ahead is not None:
                assert state.signal is not None
                next_tls = (tls_ahead[3], tls_ahead[2])
                signal_change = self._signal_change_s(tls_ahead[0], tls_ahead[1], tls_ahead[3], *state.signal)
            if state.foe is not None:
                foe = state.foe
            assert state.lane is not None and state.driving_distance_m is not None
            lane_id, road_id, lane_index = state.lane
            edge = self.roadnet.edges.get(road_id)
            lane = (lane_id, lane_index, len(edge.lanes) if edge else 1)
            d = state.driving_distance_m
            remaining = d if d >= 0 else math.inf
            assert state.distance_m is not None and state.allowed_speed_mps is not None
            distance, speed_limit = state.distance_m, state.allowed_speed_mps
            speed = state.ego[3]
            red = self._crossed_red(lane_id, tls_ahead, state.tls_states)
        stopped = speed < 0.1
        waiting = (next_tls[0] in ("r", "R", "y", "Y") and next_tls[1] < IDLE_CLEAR_TLS_M) or \
            leader[1] < IDLE_CLEAR_LEADER_M
        idle_free = stopped and not waiting and state.ego is not None
        ep.stopped_ticks = ep.stopped_ticks + 1 if stopped else 0
        ep.idle_ticks = 0 if not stopped else ep.idle_ticks + int(idle_free)
        ep.last_speed, ep.last_remaining_m = speed, remaining
        if speed_limit > 0:
            ep.last_limit = speed_limit
        ep.last_leader, ep.last_tls_m = (leader[1], leader[2]), next_tls[1]
        outcome = self._outcome(bool(state.hits), red, arrived or remaining <= max(3.0, 2 * speed * TICK_S),
                                state.ego is None, state.teleporting)
        ep.over = outcome is not None
        return RawTick(ep, ep.step, self.sim_time_ns, events, state.ego, state.actor_ids, state.actors,
                       state.near, leader, next_tls, lane, remaining, distance, speed_limit, state.tls_states,
                       state.hits, red, outcome, idle_free, signal_change, foe)

    def _signal_change_s(self, tls_id: str, link: int, state: str, next_switch_s: float, phase: int,
                         now_s: float) -> float:
        """Seconds until link ``link`` of ``tls_id`` (now showing ``state``, in phase ``phase`` until
        ``next_switch_s``) changes colour: the rest of the current phase and the following phases' durations
        in which it keeps its colour (at most 60 s)."""
        phases = self._tls_programs.get(tls_id)
        if phases is None:
            logics = self._sim.t.trafficlight.getAllProgramLogics(tls_id)
            phases = self._tls_programs[tls_id] = [(float(p.duration), p.state) for p in logics[0].phases] \
                if logics else []
        left = max(next_switch_s - now_s, 0.0)
        if not phases:
            return left
        colour, j = state.lower(), phase
        for _ in range(len(phases)):
            j = (j + 1) % len(phases)
            duration, states = phases[j]
            if left >= 60.0 or link >= len(states) or states[link].lower() != colour:
                break
            left += duration
        return min(left, 60.0)

    def _crossed_red(self, lane_id: str, next_tls: tuple[str, int, float, str] | None,
                     tls_states: list[str]) -> bool:
        """True on the tick the ego enters a junction (normal lane -> internal lane) through a link whose light
        was red on the tick before and is red now."""
        ep = self._ep
        assert ep is not None
        prev, prev_lane = ep.prev_tls, ep.prev_lane
        ep.prev_tls, ep.prev_lane = next_tls, lane_id
        if prev is None or prev_lane.startswith(":") or not lane_id.startswith(":") or prev[2] > 20.0:
            return False
        i = self._tls_index.get(prev[0])
        state = tls_states[i] if i is not None else self._sim.t.trafficlight.getRedYellowGreenState(prev[0])
        return prev[3] in "rR" and prev[1] < len(state) and state[prev[1]] in "rR"

    def _outcome(self, collision: bool, red_light: bool, reached: bool, vanished: bool,
                 teleporting: bool) -> str | None:
        ep = self._ep
        assert ep is not None
        if collision:
            return Outcome.COLLISION
        if red_light:
            return Outcome.RED_LIGHT
        if reached:
            return Outcome.SUCCESS
        if vanished or ep.stopped_ticks >= self.config.stall_ticks or ep.idle_ticks >= self.config.idle_ticks \
                or teleporting:
            return Outcome.STALLED
        if ep.step >= self.config.max_steps - 1:
            return Outcome.TIMEOUT
        return None

    # The record side: no libsumo calls, so it may run on another thread (one at a time, in tick order).

    def assemble(self, raw: RawTick) -> Tick:
        """The tick's records from ``raw``: ego (with observation, reward, flags), actors, lights, events, and on
        the episode's last tick its metrics and ``episode_end`` event. Call once per raw tick, in order."""
        if raw.ego_state is None:
            return self._vanished(raw)
        ep = raw.ep
        x, y, z, ego_speed, ego_accel, ego_angle = raw.ego_state
        leader_id, gap, leader_speed = raw.leader
        lane_id, lane_index, lane_count = raw.lane
        remaining = raw.remaining_m
        total = ep.route_total_m if math.isfinite(ep.route_total_m) and ep.route_total_m > 0 else 1.0
        ego = Ego(
            episode=ep.index, step=raw.step, sim_time_ns=raw.sim_time_ns,
            x_m=x, y_m=y, z_m=z, heading_deg=ego_angle, speed_mps=ego_speed, accel_mps2=ego_accel,
            jerk_mps3=metrics.jerk_mps3(ego_accel, ep.prev_accel), lane_id=lane_id, lane_index=lane_index,
            route_progress=min(1.0, max(0.0, 1.0 - remaining / total)) if math.isfinite(remaining) else 0.0,
            distance_m=raw.distance_m, route_remaining_m=remaining,
            leader_id=leader_id, leader_gap_m=gap, leader_speed_mps=leader_speed,
            ttc_s=metrics.ttc_s(gap, ego_speed, leader_speed), tls_state=raw.next_tls[0],
            tls_distance_m=raw.next_tls[1], speed_limit_mps=raw.speed_limit_mps,
        )
        ego.red_light = raw.red_light
        actors = Actors(ep.index, raw.step, raw.sim_time_ns, raw.actor_ids, *raw.actors)
        tls = Tls(ep.index, raw.step, raw.sim_time_ns, ep.tls_ids, raw.tls_states, ep.tls_x, ep.tls_y)
        ego.obs = observe(ego, lane_count, self.roadnet.bounds, actors.x_m, actors.y_m, actors.speed_mps,
                          actors.distance_m, signal_change_s=raw.signal_change_s, foe=raw.foe,
                          near=raw.near)
        return self._finish_tick(raw, ego, actors, tls)

    def _finish_tick(self, raw: RawTick, ego: Ego, actors: Actors, tls: Tls) -> Tick:
        ep, events, hits, outcome = raw.ep, raw.events, raw.hits, raw.outcome
        ego.collision = bool(hits)
        if hits:
            ego.ttc_s = 0.0
            other = hits[0].victim if hits[0].collider == EGO_ID else hits[0].collider
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "collision", other_id=other,
                                detail_json=json.dumps({"type": hits[0].kind}, sort_keys=True)))
        ego.emergency_brake = metrics.emergency_brake_edge(ego.accel_mps2, ep.prev_accel)
        if ego.emergency_brake:
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "emergency_brake",
                                detail_json=json.dumps({"accel_mps2": round(ego.accel_mps2, 3)})))
        if ego.red_light:
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "red_light"))
        progress_m = max(0.0, ego.distance_m - ep.prev_distance_m) if raw.step else 0.0
        if raw.step == 0 and outcome is None:
            ego.reward = 0.0
        else:
            terms = self.config.reward.terms(
                progress_m=progress_m, jerk_mps3=ego.jerk_mps3, ttc_s=ego.ttc_s, speed_mps=ego.speed_mps,
                speed_limit_mps=ego.speed_limit_mps, emergency_brake=ego.emergency_brake, outcome=outcome,
                idle_free=raw.idle_free,
                red_ahead_m=red_ahead_m(ego.tls_state, ego.tls_distance_m, ego.speed_mps, raw.signal_change_s,
                                        yellow=self.config.reward.red_approach_yellow))
            ego.reward = sum(terms.values())
            if not ep.term_names:
                ep.term_names = tuple(terms)
            ep.term_rows.append(tuple(terms.values()))
        ego.terminated = outcome not in (None, Outcome.TIMEOUT)
        ego.truncated = outcome == Outcome.TIMEOUT
        ep.prev_accel, ep.prev_distance_m = ego.accel_mps2, ego.distance_m
        ep.series.append((ego.accel_mps2, ego.ttc_s, ego.speed_mps, ego.distance_m, ego.route_progress, ego.reward,
                          ego.collision, ego.red_light))
        tick = Tick(ego, actors, tls, events)
        if outcome is not None:
            self._end(ep, tick, outcome)
        ep.last = tick
        return tick

    def _end(self, ep: _Episode, tick: Tick, outcome: str) -> None:
        s = {k: np.array(v, dtype=float) for k, v in zip(_SERIES, zip(*ep.series))}  # one contiguous array each
        summary = metrics.summarize_episode(
            outcome=outcome, accel_mps2=s["accel"], ttc=s["ttc"], speed_mps=s["speed"], distance_m=s["distance"],
            route_progress=s["progress"], reward=s["reward"], collision=s["collision"].astype(bool),
            red_light=s["red_light"].astype(bool))
        tick.done, tick.outcome, tick.metrics = True, outcome, summary
        tick.reward_terms = {}
        for name, values in zip(ep.term_names, zip(*ep.term_rows)):
            total = 0.0
            for value in values:  # in tick order, as a running sum: the same float as adding tick by tick
                total += value
            tick.reward_terms[name] = total
        tick.events.append(Event(ep.index, tick.ego.step, tick.ego.sim_time_ns, "episode_end", outcome=outcome,
                                 detail_json=json.dumps(summary.to_dict(), sort_keys=True)))

    def _vanished(self, raw: RawTick) -> Tick:
        """The ego left the network between ticks: arrived (success) or removed/teleported (stalled). Its last
        state is repeated as the episode's final tick."""
        ep, last = raw.ep, raw.ep.last
        if last is None:
            raise SimulationError("the ego left the network before its first tick")
        ego = Ego(**{name: getattr(last.ego, name) for name in last.ego.__slots__})  # type: ignore[attr-defined]
        ego.step, ego.sim_time_ns, ego.action = raw.step, raw.sim_time_ns, -1
        ego.route_remaining_m = raw.remaining_m
        actors = Actors(ep.index, raw.step, raw.sim_time_ns, [], *([np.zeros(0, np.float32)] * 7))
        tls = Tls(ep.index, raw.step, raw.sim_time_ns, ep.tls_ids, raw.tls_states, ep.tls_x, ep.tls_y)
        return self._finish_tick(raw, ego, actors, tls)


def assisted(probability: float, seed: int) -> bool:
    """Whether the episode with SUMO seed ``seed`` is assisted at assist ``probability`` (a pure function of
    both, so a recording's episodes can be replayed with the same assistance)."""
    if probability <= 0.0:
        return False
    if probability >= 1.0:
        return True
    draw = np.random.SeedSequence([seed, 0xA5515]).generate_state(1, dtype=np.uint32)[0]
    return float(draw) / 2**32 < probability
