"""A scenario session: episodes of one ego among background traffic, stepped tick by tick (0.05 s).

The session owns the simulation (one per process), turns raw SUMO state into drivelog records with the store's
metric definitions, and decides episode outcomes. Recorders and training environments both drive a session.
Its data types (settings, episode state, raw and assembled ticks) live in :mod:`.session_types`, exported here.
"""

from __future__ import annotations

import atexit
import gc
import json
import math
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

import numpy as np

from drivelog.errors import ConfigError, SimulationError
from drivelog.ingest.sim.networks import NetworkFiles
from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.ingest.sim.scenarios import EGO_ID, EpisodePlan, Scenario, plan_episode
from drivelog.ingest.sim.scratch import ScratchDir
from drivelog.ingest.sim.session_types import (
    FOE_LOOKAHEAD_M,
    IDLE_CLEAR_LEADER_M,
    IDLE_CLEAR_TLS_M,
    LANE_CHANGE_MODE_CONTROLLED,
    LANE_CHANGE_MODE_SUMO,
    SPEED_MODE_ASSISTED,
    SPEED_MODE_CONTROLLED,
    EpisodeState,
    RawTick,
    SessionConfig,
    Tick,
    assisted,
    sumo_args,
)
from drivelog.ingest.sim.shaping import NO_FOE, session_actions
from drivelog.ingest.sim.shaping import observe as observe_tick
from drivelog.ingest.sim.sumo import CaptureSpec, SumoSim
from drivelog.ingest.sim.tickrules import OUTCOMES, RuleConfig
from drivelog.ingest.sim.turnfoe import NO_TURN
from drivelog.store import metrics
from drivelog.store.channels import TICK_NS, TICK_S
from drivelog.store.codec import Actors, Ego, Event, Tls
from drivelog.store.metrics import Outcome

__all__ = ["FOE_LOOKAHEAD_M", "SPEED_MODE_ASSISTED", "SPEED_MODE_CONTROLLED", "RawTick", "Session", "SessionConfig",
           "Tick", "assisted", "sumo_args"]


def _freeze_heap() -> None:
    """Move everything alive now (the parsed network, libsumo's wrappers, numpy, torch...) out of the collector's
    generations for the session's life, so its full collections, which otherwise traverse those ~200k objects for
    ~90 ms every few seconds of stepping, no longer do (tests/test_env.py).

    Frozen objects are never collected, not even by the collection the interpreter runs as it shuts down, so they
    go back to the collector when the session closes and, for one never closed, before the interpreter finalises
    (atexit). Otherwise the cycles among triton's modules (torch imports triton with its optimisers) outlive the
    interpreter and nanobind prints ~40 lines of "leaked instances" at every exit (tests/test_clean_exit.py)."""
    gc.freeze()
    atexit.unregister(gc.unfreeze)  # registered once however many sessions a process opens
    atexit.register(gc.unfreeze)


class Session:
    """Runs episodes of ``scenario`` on ``network``. Context manager around the one libsumo simulation."""

    def __init__(self, scenario: Scenario, network: NetworkFiles, config: SessionConfig | None = None, *,
                 scratch_root: Path | None = None) -> None:
        """``scratch_root``: where the session's scratch folder (the running episode's route file) goes, e.g. the
        data home's ``tmp/``; default the system temp dir. Removed at close; one left by a killed process is
        swept by the next session made there (:mod:`.scratch`)."""
        self.scenario, self.network, self.config = scenario, network, config or SessionConfig()
        self.roadnet = RoadNet.cached(network.path, network.sha256)
        self._sim = SumoSim()
        self._tmp = ScratchDir(scratch_root)
        self._routes: Path | None = None  # the running episode's route file, removed when the episode ends
        self._tick = 0  # run-wide tick counter: sim_time_ns = tick * TICK_NS, never goes back
        self._ep: EpisodeState | None = None
        self._route_cache: dict[tuple[str, str], float] = {}
        self._rules: RuleConfig | None = None  # the tick rules' inputs, once the network is loaded
        self._actions = session_actions(self.config.action_set, self.config.guard)
        self._turns = self._sim.turn_foes()
        self._entered = self._frozen = False
        self._prepared: tuple[tuple[int, int, bool, str | None], RawTick] | None = None

    def _route_lengths(self, a: str, b: str) -> float:
        key = (a, b)
        if key not in self._route_cache:
            self._route_cache[key] = self.route_length_m(a, b)
        return self._route_cache[key]

    def __enter__(self) -> Session:
        """Start the simulation; a session already entered (handed over open) is returned as it is."""
        if self._entered:
            return self
        self._sim.__enter__()
        self._entered = True
        try:  # the network alone, so the planner can ask SUMO's router for route lengths
            self._sim.load(["-n", str(self.network.path), "--no-step-log", "true", "--no-warnings", "true"])
        except BaseException:
            self._sim.close()
            raise
        _freeze_heap()
        self._frozen = True
        return self

    def hold_yielding(self, release: Callable[[], None] | None) -> None:
        """This session is open only ahead of its use: a simulation entered meanwhile in this process first calls
        ``release`` (which must close this session) instead of failing (``SumoSim.hold_yielding``)."""
        self._sim.hold_yielding(release)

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
        self._prepared = None
        self._routes = None
        self._tmp.close()
        if self._frozen:
            gc.unfreeze()  # see _freeze_heap
            self._frozen = False

    def _drop_routes(self) -> None:
        if self._routes is not None:
            self._routes.unlink(missing_ok=True)
            self._routes = None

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

    def step(self, action: int | None, *, observe: bool = True) -> Tick:
        """Apply ``action`` (an index into the session's action set, or None to let SUMO drive), advance one tick.
        ``observe=False``: ``ego.obs`` empty unless the tick ends the episode (``DriveEnv``'s held ticks)."""
        return self.assemble(self.step_raw(action, observe=observe), observe=observe)

    # The simulation side: libsumo calls and the outcome rule, on the thread that owns the session.

    def prepare_episode(self, episode: int, seed: int, *, controlled: bool,
                        car_follow_model: str | None = None) -> None:
        """Do the SUMO half of :meth:`begin_episode_raw` now (load, warm-up, first capture); the call with the
        same arguments then returns it at once. For work done ahead, on another thread, while the caller waits on
        something else (``SimSource``: the next rollout's first episode during the PPO update); the same state
        and ticks as without it. Nothing may use the session in between."""
        raw = self.begin_episode_raw(episode, seed, controlled=controlled, car_follow_model=car_follow_model)
        self._prepared = ((episode, seed, controlled, car_follow_model), raw)

    def begin_episode_raw(self, episode: int, seed: int, *, controlled: bool,
                          car_follow_model: str | None = None) -> RawTick:
        """:meth:`begin_episode` without :meth:`assemble`."""
        prepared, self._prepared = self._prepared, None
        if prepared is not None:
            if prepared[0] != (episode, seed, controlled, car_follow_model):
                raise SimulationError(f"episode {prepared[0][:2]} was prepared, not {(episode, seed)}")
            return prepared[1]
        plan = plan_episode(self.scenario, self.roadnet, seed, self._route_lengths)
        self._drop_routes()  # an episode left before its end
        routes = self._routes = self._tmp.path / f"episode-{episode:04d}.rou.xml"
        routes.write_text(plan.routes_xml)
        self._sim.load(sumo_args(str(self.network.path), str(routes), seed, car_follow_model))
        if self._ep is not None:
            self._tick += 1  # the next episode's first tick follows the last one's: time never repeats
        ep = self._ep = EpisodeState(episode, seed, plan, controlled, assisted=controlled and assisted(
            self.config.assist, seed), car_follow_model=car_follow_model)
        t = self._sim.t
        deadline = self.scenario.warmup_s + self.config.insert_timeout_s
        # The ego departs at warmup_s (plan_episode): until two ticks before, SUMO steps in one call (the same
        # ticks; no Python, no GIL per tick); from there each tick is checked for the ego as before.
        self._sim.step_to(round(self.scenario.warmup_s - 2 * TICK_S, 2))
        while EGO_ID not in t.vehicle.getIDList():
            if self._sim.time_s() > deadline:
                raise SimulationError(f"ego could not be inserted within {deadline:.0f} s (seed {seed})")
            self._sim.step()
        if controlled:
            guarded = ep.assisted or self.config.guard == "sumo"
            t.vehicle.setSpeedMode(EGO_ID, SPEED_MODE_ASSISTED if guarded else SPEED_MODE_CONTROLLED)
            t.vehicle.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_SUMO if self.config.lane_changes == "sumo"
                                        else LANE_CHANGE_MODE_CONTROLLED)
        ep.tls_ids = self._sim.tls_ids()
        xy = np.array([self.roadnet.tls_position(i) for i in ep.tls_ids], dtype=np.float32).reshape(-1, 2)
        ep.tls_x, ep.tls_y = xy[:, 0].copy(), xy[:, 1].copy()  # contiguous: encoded every tick
        to = self.roadnet.edges[plan.ego_to]
        ep.route_total_m = self._remaining_m()
        ep.ticks = self._sim.ticks(CaptureSpec(
            ego_id=EGO_ID, to_edge=to.id, to_pos_m=to.length_m, leader_lookahead_m=metrics.LEADER_LOOKAHEAD_M,
            foe_lookahead_m=FOE_LOOKAHEAD_M, radius_m=self.config.actor_radius_m, tls_ids=tuple(ep.tls_ids)),
            self._rule_config(ep.tls_ids), self.roadnet.bounds, ep.progress_over_m)
        start = Event(episode, 0, self.sim_time_ns, "episode_start", detail_json=json.dumps({
            "seed": seed, "ego_from": plan.ego_from, "ego_to": plan.ego_to, "controlled": controlled,
            "assisted": ep.assisted,
            "route_length_m": round(ep.route_total_m, 3), "sumo_args": self.episode_args(episode),
        }, sort_keys=True))
        return self._collect([start], first=True)

    def step_raw(self, action: int | None, *, observe: bool = True, lean: bool = False) -> RawTick:
        """:meth:`step` without :meth:`assemble`: the raw tick is complete, and whether it ends the episode
        (``outcome``) is known, before any record is built. ``observe=False``: no ``turn`` unless it ends it.
        ``lean``: for a tick that will not be assembled (``DriveEnv``'s held ticks): the compiled capture reads
        only what the tick rules use and leaves actors, light states and the junction foe out (empty) unless the
        tick ends the episode; its ego values, reward and outcome are all there, the same as a whole tick's.
        The action is applied for one tick (its acceleration from the last tick's state, ``tickrules``
        ``drive_accel``); the same action is applied on every tick of its interval, a lane change asked for
        only on the decision tick."""
        ep = self._ep
        if ep is None or ep.over:
            raise SimulationError("step() called without a running episode; call begin_episode() first")
        if action is not None and not 0 <= action < len(self._actions):
            raise ConfigError(f"action {action} out of range 0..{len(self._actions) - 1}")
        decision = self.config.is_decision(ep.step)
        self._tick += 1
        ep.step += 1
        return self._collect([], observe=observe, action=action, decision=decision, lean=lean)

    @property
    def decision_due(self) -> bool:
        """Whether the next :meth:`step` is a decision tick (a controlling driver chooses a new action)."""
        assert self._ep is not None
        return self.config.is_decision(self._ep.step)

    def _remaining_m(self) -> float:
        assert self._ep is not None
        to = self.roadnet.edges[self._ep.plan.ego_to]
        d = float(self._sim.t.vehicle.getDrivingDistance(EGO_ID, to.id, to.length_m))
        return d if d >= 0 else math.inf

    def _rule_config(self, tls_ids: list[str]) -> RuleConfig:
        """The tick rules' inputs: the session's limits, every edge's lane count, every light's fixed program
        (read once per session: the network does not change)."""
        if self._rules is None:
            programs = {}
            for tls in tls_ids:
                logics = self._sim.t.trafficlight.getAllProgramLogics(tls)
                programs[tls] = [(float(p.duration), p.state) for p in logics[0].phases] if logics else []
            c = self.config
            self._rules = RuleConfig(
                stall_ticks=c.stall_ticks, idle_ticks=c.idle_ticks, max_steps=c.max_steps,
                clear_tls_m=IDLE_CLEAR_TLS_M, clear_leader_m=IDLE_CLEAR_LEADER_M, tick_s=TICK_S,
                lane_counts={eid: len(e.lanes) for eid, e in self.roadnet.edges.items()}, programs=programs,
                reward=c.reward, actions=self._actions)
        return self._rules

    def _collect(self, events: list[Event], *, first: bool = False, observe: bool = True,
                 action: int | None = None, decision: bool = False, lean: bool = False) -> RawTick:
        """The raw tick: on ``first`` the episode's first (no step, the ego has not arrived), else the ego's
        ``action`` for one tick (None: SUMO drives), one simulation step and the tick after it, through the
        episode's ticks (:mod:`.tickrules`)."""
        ep = self._ep
        assert ep is not None and ep.ticks is not None
        r, actors = ep.ticks.first(ep.step) if first else ep.ticks.advance(ep.step, action, decision, observe, lean)
        outcome = OUTCOMES[r.outcome]
        ep.over = outcome is not None
        if ep.over:
            self._drop_routes()  # SUMO reads no more of it: the episode steps no further
        turn = r.turn  # the compiled path's, with its observation; else the turn's foes for one here
        if turn is None:
            turn = self._turns(EGO_ID, r.lane[0]) if r.ego is not None and (observe or ep.over) else NO_TURN
        record = r.record
        if record is not None:  # the episode's metrics and reward terms, in tick order on this side
            ep.series.append(record.series)
            if record.terms is not None:
                ep.term_rows.append(record.terms)
        return RawTick(
            ep=ep, step=ep.step, sim_time_ns=self.sim_time_ns, events=events, ego_state=r.ego,
            actor_ids=r.actor_ids, actors=actors, near=r.near, leader=r.leader, next_tls=r.next_tls, lane=r.lane,
            remaining_m=r.remaining_m, distance_m=r.distance_m, speed_limit_mps=r.speed_limit_mps,
            tls_states=r.tls_states, hits=r.hits, red_light=r.red_light, outcome=outcome, idle_free=r.idle_free,
            signal_change_s=r.signal_change_s, foe=NO_FOE if r.foe is None else r.foe, turn=turn, obs=r.obs,
            record=record)

    # The record side: no libsumo calls and no state of its own, so ticks may be built on any thread, in any
    # order, or not at all; an episode's last tick after the others (see assemble).

    def assemble(self, raw: RawTick, *, observe: bool = True) -> Tick:
        """The tick's records from ``raw``: ego (with observation, reward, flags), actors, lights, events, and on
        the episode's last tick its metrics and ``episode_end`` event. Every value comes from ``raw`` (its
        ``record``: the tick rules'), so ticks may be assembled on any thread, and need not all be, but each at
        most once and the episode's last after the others (its ``vanished`` copy repeats the last assembled).
        ``observe=False``: no observation (``ego.obs`` empty) unless the tick ends the episode."""
        if raw.ego_state is None:
            return self._vanished(raw)
        ep, record = raw.ep, raw.record
        assert record is not None
        x, y, z, ego_speed, ego_accel, ego_angle = raw.ego_state
        leader_id, gap, leader_speed = raw.leader
        lane_id, lane_index, lane_count = raw.lane
        ego = Ego(
            episode=ep.index, step=raw.step, sim_time_ns=raw.sim_time_ns,
            x_m=x, y_m=y, z_m=z, heading_deg=ego_angle, speed_mps=ego_speed, accel_mps2=ego_accel,
            jerk_mps3=record.jerk_mps3, lane_id=lane_id, lane_index=lane_index, route_progress=record.route_progress,
            distance_m=raw.distance_m, route_remaining_m=raw.remaining_m,
            leader_id=leader_id, leader_gap_m=gap, leader_speed_mps=leader_speed, ttc_s=record.ttc_s,
            tls_state=raw.next_tls[0], tls_distance_m=raw.next_tls[1], speed_limit_mps=raw.speed_limit_mps,
        )
        ego.red_light = raw.red_light
        actors = Actors(ep.index, raw.step, raw.sim_time_ns, raw.actor_ids, *raw.actors)
        tls = Tls(ep.index, raw.step, raw.sim_time_ns, ep.tls_ids, raw.tls_states, ep.tls_x, ep.tls_y)
        if observe or raw.outcome is not None:  # raw.obs: built by the compiled capture
            ego.obs = raw.obs if raw.obs is not None else observe_tick(
                ego, lane_count, self.roadnet.bounds, actors.x_m, actors.y_m, actors.speed_mps, actors.distance_m,
                signal_change_s=raw.signal_change_s, foe=raw.foe, turn=raw.turn, near=raw.near)
        return self._finish_tick(raw, ego, actors, tls)

    def _finish_tick(self, raw: RawTick, ego: Ego, actors: Actors, tls: Tls) -> Tick:
        ep, events, hits, outcome, record = raw.ep, raw.events, raw.hits, raw.outcome, raw.record
        assert record is not None
        ego.collision = bool(hits)
        if hits:
            ego.ttc_s = 0.0
            other = hits[0].victim if hits[0].collider == EGO_ID else hits[0].collider
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "collision", other_id=other,
                                detail_json=json.dumps({"type": hits[0].kind}, sort_keys=True)))
        ego.emergency_brake = record.emergency_brake
        if ego.emergency_brake:
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "emergency_brake",
                                detail_json=json.dumps({"accel_mps2": round(ego.accel_mps2, 3)})))
        if ego.red_light:
            events.append(Event(ep.index, raw.step, ego.sim_time_ns, "red_light"))
        ego.reward = record.reward
        ego.terminated = outcome not in (None, Outcome.TIMEOUT)
        ego.truncated = outcome == Outcome.TIMEOUT
        tick = Tick(ego, actors, tls, events)
        if outcome is not None:
            ep.end(tick, outcome)
        with ep.lock:  # ticks may be assembled on two threads (the recorder's): the latest stands
            if ep.last is None or ep.last.ego.step < raw.step:
                ep.last = tick
        return tick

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
