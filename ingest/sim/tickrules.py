"""The simulation side's rules for one tick: from SUMO's captured state, what the session's raw tick says.

From one :class:`~drivelog.ingest.sim.capture.TickState`: the ego's leader, its next light's state and distance
and that link's countdown over the light's fixed program, the lane with its edge's lane count, the route left,
whether the ego crossed a red light, the stopped and idle counters, the episode's outcome, and the ego record's
values beyond its state (jerk, route progress, TTC, the emergency-brake edge, the reward's terms and the
metrics' row); and before the step, the ego's action for the tick (:func:`drive_accel`). The result is a
:class:`~drivelog.ingest.sim.tick_records.RuledTick`, the same from both paths, bit for bit
(tests/test_tickrules.py):

* :class:`CompiledTicks`: ``drivelog.ingest._capture`` steps SUMO, gathers the state and applies the rules in
  one call with the GIL released (ingest/_capture_rules.h);
* :class:`PythonTicks`: :meth:`SumoSim.step <drivelog.ingest.sim.sumo.SumoSim.step>`, the state capture and
  :class:`PythonRules` (the reference, and the fallback without the extension).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any

import numpy as np

from drivelog.errors import SimulationError
from drivelog.ingest.sim.capture import TickState
from drivelog.ingest.sim.controllers import (
    GENTLE_GAIN,
    GENTLE_SETTLE,
    IDM_COMFORT_DECEL,
    IDM_GAP_M,
    IDM_HEADWAY_S,
    MAX_ACCEL,
    MAX_BRAKE,
    SPEED_GAIN,
    idm_accel,
    skill_accel,
    speed_control,
)
from drivelog.ingest.sim.shaping import (
    FOE_TIME_CAP_S,
    STOP_DECEL_CAP,
    TLS_ETA_CAP_S,
    TTC_CAP_S,
    Action,
    RewardConfig,
    red_ahead_m,
)
from drivelog.ingest.sim.tick_records import Record, RuledTick, Series
from drivelog.store import metrics
from drivelog.store.metrics import Outcome

OUTCOMES: tuple[str | None, ...] = (None, Outcome.COLLISION, Outcome.RED_LIGHT, Outcome.SUCCESS, Outcome.STALLED,
                                    Outcome.TIMEOUT)
"""Outcome by its code in :attr:`RuledTick.outcome` (0: the episode goes on)."""
RULED_FIELDS = RuledTick._fields
"""The ruled tick's fields, in order (:class:`~drivelog.ingest.sim.tick_records.RuledTick`)."""
RECORD_FIELDS = Record._fields
"""The ruled tick's ``record``'s fields (:class:`~drivelog.ingest.sim.tick_records.Record`)."""
SERIES = Series._fields
"""The per-tick values an episode's metrics are computed from (``EpisodeState.series``, :class:`Series`)."""
RULE_CONSTANTS: Mapping[str, float] = MappingProxyType({
    "max_accel": MAX_ACCEL, "max_brake": MAX_BRAKE, "speed_gain": SPEED_GAIN, "gentle_gain": GENTLE_GAIN,
    "gentle_settle": GENTLE_SETTLE, "idm_gap_m": IDM_GAP_M,
    "idm_headway_s": IDM_HEADWAY_S, "idm_comfort_decel": IDM_COMFORT_DECEL,
    "emergency_brake_mps2": metrics.EMERGENCY_BRAKE_MPS2, "leader_lookahead_m": metrics.LEADER_LOOKAHEAD_M,
    "foe_time_cap_s": FOE_TIME_CAP_S, "tls_eta_cap_s": TLS_ETA_CAP_S, "stop_decel_cap": STOP_DECEL_CAP,
    "ttc_cap_s": TTC_CAP_S,
})
"""The named constants the compiled rules use, handed to them at set-up (:func:`compiled_rules`): the C++ states
none of these values itself, so changing one here changes both paths."""
NO_LEADER = ("", math.inf, 0.0)
_NO_ACTORS = np.empty((7, 0), dtype=np.float32)  # no elements, so nothing to share


def signal_change_s(phases: list[tuple[float, str]], link: int, state: str, phase_left_s: float,
                    phase: int) -> float:
    """Seconds until link ``link`` of a fixed signal program (``phases``: duration, state string), now showing
    ``state`` in phase ``phase`` with ``phase_left_s`` of it left, changes colour: the rest of the current phase
    and the following phases' durations in which it keeps its colour (at most 60 s)."""
    left = max(phase_left_s, 0.0)
    if not phases:
        return left
    colour, j = state.lower(), phase
    for _ in range(len(phases)):
        j = (j + 1) % len(phases)
        duration, states = phases[j]
        if left >= 60.0 or not 0 <= link < len(states) or states[link].lower() != colour:
            break
        left += duration
    return min(left, 60.0)


@dataclass(frozen=True, kw_only=True)
class RuleConfig:
    """A session's fixed inputs of the rules: its limits, and its network's lanes and signal programs."""

    stall_ticks: int
    idle_ticks: int
    max_steps: int
    clear_tls_m: float
    """A red or yellow light closer than this (m) means waiting, not idling."""
    clear_leader_m: float
    """A leader closer than this (m) means waiting, not idling."""
    tick_s: float
    lane_counts: Mapping[str, int]
    """Edge id -> its lane count (1 for an edge not listed)."""
    programs: Mapping[str, list[tuple[float, str]]]
    """Light id -> its fixed program's phases (duration s, state string)."""
    reward: RewardConfig = RewardConfig()
    """The reward's weights (the session's)."""
    actions: tuple[Action, ...] = ()
    """What a controlled ego's action indices mean (the session's action set)."""


def drive_accel(spec: Action, speed: float, limit: float, leader: tuple[float, float], tls_m: float,
                tick_s: float) -> float:
    """Action ``spec``'s acceleration for the coming tick from the last tick's values (the ruled tick's
    ``drive``): a skill's IDM, a fixed acceleration, or the controller towards a target speed (behind the
    leader when it follows one), braking at most the action's ``brake_mps2``."""
    if spec.skill:
        accel = skill_accel(spec.skill, speed, limit, *leader, tls_m)
    elif spec.target_speed is None:
        accel = spec.accel_mps2
    else:
        accel = speed_control(spec.target_speed * limit, speed, tick_s, spec.gentle)
        gap, _leader_speed = leader
        if spec.follows_leader and math.isfinite(gap):
            accel = min(accel, idm_accel(speed, limit, *leader))
    return max(accel, -spec.brake_mps2)


def change_lane(vehicle: Any, ego_id: str, lane_counts: Mapping[str, int], delta: int) -> None:
    """Ask SUMO (libsumo's ``vehicle`` domain) for a lane change by ``delta`` lanes when that lane exists and
    the ego is not inside a junction."""
    lane_id = vehicle.getLaneID(ego_id)
    lanes = lane_counts.get(vehicle.getRoadID(ego_id))
    target = vehicle.getLaneIndex(ego_id) + delta
    if lanes is not None and not lane_id.startswith(":") and 0 <= target < lanes:
        vehicle.changeLane(ego_id, target, 1.0)


class PythonRules:
    """The rules over one episode's ticks (their state: the counters and the last tick's light and lane)."""

    def __init__(self, config: RuleConfig, tls_ids: Sequence[str], tls_state: Callable[[str], str],
                 route_m: float = 1.0) -> None:
        """``route_m``: the length route progress is measured over (``EpisodeState.progress_over_m``)."""
        self.config, self.route_m = config, route_m
        self._tls_index = {tls: i for i, tls in enumerate(tls_ids)}
        self._tls_state = tls_state
        self.stopped = self.idle = 0
        self.last_speed, self.last_remaining, self.last_limit = 0.0, math.inf, 0.0
        self.prev_tls: tuple[str, int, float, str] | None = None
        self.prev_lane = ""
        self.prev_accel: float | None = None
        self.prev_distance = 0.0
        self.drive: tuple[float, float, tuple[float, float], float] = (0.0, 0.0, (math.inf, 0.0), math.inf)
        """The ruled tick's ``drive``: the values the next action is computed from."""
        self.last_ego: tuple[Any, ...] | None = None
        """The last ego tick's (accel, jerk, progress, ttc, speed, limit, tls state, tls distance, distance)."""

    def apply(self, s: TickState, step: int, arrived: bool | None = None) -> tuple[Any, ...]:
        """:meth:`rule`'s values as a plain tuple (:data:`RULED_FIELDS` order): what tests/test_tickrules.py
        compares, type for type, with the session's raw tick."""
        return tuple(self.rule(s, step, arrived))

    def rule(self, s: TickState, step: int, arrived: bool | None = None) -> RuledTick:
        """The ruled tick of state ``s`` at episode tick ``step``; ``arrived`` None: as SUMO reports it."""
        c = self.config
        arrived = s.arrived if arrived is None else arrived
        leader, next_tls, lane = NO_LEADER, ("", math.inf), ("", 0, 1)
        distance, speed_limit, red, signal_change = 0.0, 0.0, False, math.inf
        if s.ego is None:  # the ego left between ticks: its last state stands
            speed, remaining = self.last_speed, 0.0 if arrived else self.last_remaining
        else:
            if s.leader is not None:
                leader = s.leader
            if s.next_tls is not None:
                assert s.signal is not None
                tls_id, link, tls_m, state = s.next_tls
                next_tls = (state, tls_m)
                signal_change = signal_change_s(c.programs.get(tls_id, []), link, state, s.signal[0] - s.signal[2],
                                                s.signal[1])
            assert s.lane is not None and s.driving_distance_m is not None
            lane_id, road_id, lane_index = s.lane
            lane = (lane_id, lane_index, c.lane_counts.get(road_id, 1))
            remaining = s.driving_distance_m if s.driving_distance_m >= 0 else math.inf
            assert s.distance_m is not None and s.allowed_speed_mps is not None
            distance, speed_limit, speed = s.distance_m, s.allowed_speed_mps, s.ego[3]
            red = self._crossed_red(lane_id, s.next_tls, s.tls_states)
        stopped = speed < 0.1
        _leader_id, leader_gap, leader_speed = leader
        waiting = (next_tls[0] in ("r", "R", "y", "Y") and next_tls[1] < c.clear_tls_m) or \
            leader_gap < c.clear_leader_m
        idle_free = stopped and not waiting and s.ego is not None
        self.stopped = self.stopped + 1 if stopped else 0
        self.idle = 0 if not stopped else self.idle + int(idle_free)
        self.last_speed, self.last_remaining = speed, remaining
        if speed_limit > 0:
            self.last_limit = speed_limit
        outcome = self._outcome(bool(s.hits), red, arrived or remaining <= max(3.0, 2 * speed * c.tick_s),
                                s.ego is None, s.teleporting, step)
        if s.ego is not None:
            accel = s.ego[4]
            self.last_ego = (accel, metrics.jerk_mps3(accel, self.prev_accel),
                             min(1.0, max(0.0, 1.0 - remaining / self.route_m)) if math.isfinite(remaining) else 0.0,
                             metrics.ttc_s(leader_gap, speed, leader_speed), speed, speed_limit, *next_tls, distance)
        record = None if self.last_ego is None else self._record(
            step, bool(s.hits), red, OUTCOMES[outcome], idle_free, signal_change, s.ego is not None)
        self.drive = (speed, self.last_limit, (leader_gap, leader_speed), next_tls[1])
        return RuledTick(
            actor_ids=s.actor_ids, actor_count=len(s.actor_ids), near=s.near, ego=s.ego, leader=leader,
            next_tls=next_tls, lane=lane, remaining_m=remaining, distance_m=distance, speed_limit_mps=speed_limit,
            tls_states=s.tls_states, hits=s.hits, red_light=red, outcome=outcome, idle_free=idle_free,
            signal_change_s=signal_change, foe=s.foe, drive=self.drive, obs=None, turn=None, record=record)

    def _record(self, step: int, hit: bool, red: bool, outcome: str | None, idle_free: bool, signal_change: float,
                has_ego: bool) -> Record:
        """The tick's ``record`` from :attr:`last_ego` (this tick's, or without an ego
        the last one's: its jerk and TTC stand, it made no progress, and its brake edge is not a new one)."""
        assert self.last_ego is not None
        accel, jerk, progress, ttc, speed, limit, tls_state, tls_m, distance = self.last_ego
        prev_accel = self.prev_accel if has_ego else accel
        brake = metrics.emergency_brake_edge(accel, prev_accel)
        after = 0.0 if hit else ttc  # a collision's TTC is 0
        reward, terms = 0.0, None
        if step or outcome is not None:
            w = self.config.reward
            terms = w.term_values(
                progress_m=max(0.0, distance - self.prev_distance) if step and has_ego else 0.0, jerk_mps3=jerk,
                ttc_s=after, speed_mps=speed, speed_limit_mps=limit, emergency_brake=brake, outcome=outcome,
                idle_free=idle_free, red_ahead_m=red_ahead_m(tls_state, tls_m, speed, signal_change,
                                                             yellow=w.red_approach_yellow))
            for value in terms:  # in order from 0.0, as sum() adds floats up to Python 3.11 (and the C++ rules)
                reward += value
        self.prev_accel, self.prev_distance = accel, distance
        return Record(jerk_mps3=jerk, route_progress=progress, ttc_s=ttc, emergency_brake=brake, reward=reward,
                      terms=terms, series=Series(accel=accel, ttc=after, speed=speed, distance=distance,
                                                 progress=progress, reward=reward, collision=hit, red_light=red))

    def _crossed_red(self, lane_id: str, next_tls: tuple[str, int, float, str] | None,
                     tls_states: list[str]) -> bool:
        """True on the tick the ego enters a junction (normal lane -> internal lane) through a link whose light
        was red on the tick before and is red now."""
        prev, prev_lane = self.prev_tls, self.prev_lane
        self.prev_tls, self.prev_lane = next_tls, lane_id
        if prev is None or prev_lane.startswith(":") or not lane_id.startswith(":") or prev[2] > 20.0:
            return False
        i = self._tls_index.get(prev[0])
        state = tls_states[i] if i is not None else self._tls_state(prev[0])
        return prev[3] in "rR" and 0 <= prev[1] < len(state) and state[prev[1]] in "rR"

    def _outcome(self, collision: bool, red_light: bool, reached: bool, vanished: bool, teleporting: bool,
                 step: int) -> int:
        """The outcome's code in :data:`OUTCOMES` (the C++ rules' ``Outcome`` enum has the same order)."""
        c = self.config
        outcome: str | None = None
        if collision:
            outcome = Outcome.COLLISION
        elif red_light:
            outcome = Outcome.RED_LIGHT
        elif reached:
            outcome = Outcome.SUCCESS
        elif vanished or self.stopped >= c.stall_ticks or self.idle >= c.idle_ticks or teleporting:
            outcome = Outcome.STALLED
        elif step >= c.max_steps - 1:
            outcome = Outcome.TIMEOUT
        return OUTCOMES.index(outcome)


class PythonTicks:
    """An episode's ticks through ``step`` and ``capture`` (libsumo's Python getters, or the compiled capture
    in tests) and :class:`PythonRules`; ``set_accel`` and ``lane_change`` (:func:`change_lane`) drive the ego."""

    def __init__(self, step: Callable[[], None], capture: Callable[[], TickState], rules: PythonRules,
                 set_accel: Callable[[float], None], lane_change: Callable[[int], None]) -> None:
        self._step, self._capture, self.rules = step, capture, rules
        self._set_accel, self._lane_change = set_accel, lane_change

    def first(self, step: int) -> tuple[RuledTick, np.ndarray]:
        """The episode's first tick (no simulation step; the ego has not arrived): ruled tick, actor columns."""
        s = self._capture()
        return self.rules.rule(s, step, False), s.actors

    def advance(self, step: int, action: int | None = None, decision: bool = False, observe: bool = True,
                lean: bool = False) -> tuple[RuledTick, np.ndarray]:
        """The ego's ``action`` for the coming tick (an index into the rules' action set, None: SUMO drives; a
        lane change only on a ``decision`` tick), one simulation step, then tick ``step``'s ruled tick and
        actor columns (``observe`` and ``lean`` are the compiled path's: here the session observes, and every
        tick is whole)."""
        if action is not None:
            c = self.rules.config
            spec = c.actions[action]
            if spec.lane_change and decision:
                self._lane_change(spec.lane_change)
            self._set_accel(drive_accel(spec, *self.rules.drive, c.tick_s))
        self._step()
        s = self._capture()
        return self.rules.rule(s, step), s.actors


class CompiledTicks:
    """The same through ``drivelog.ingest._capture`` (``module``): one call per tick, the GIL released."""

    def __init__(self, module: Any, handle: Any, rules: Any, observing: tuple[Any, ...]) -> None:
        """``observing``: the minor turn's caches (``CompiledTurnFoes.handle``), the network's bounds and the
        episode's route length, the observation's inputs beyond the tick's state."""
        self._m, self._h = module, handle
        module.attach_rules(handle, rules)
        module.attach_observe(handle, *observing)

    def first(self, step: int) -> tuple[RuledTick, np.ndarray]:
        try:
            r = self._m.collect(self._h, step, 0)
        except RuntimeError as exc:  # a libsumo getter's C++ exception
            raise SimulationError(f"SUMO state capture failed: {exc}") from exc
        return self._out(r)

    def advance(self, step: int, action: int | None = None, decision: bool = False, observe: bool = True,
                lean: bool = False) -> tuple[RuledTick, np.ndarray]:
        """``lean``: a tick whose records nobody builds (not observed): SUMO is asked only for what the tick
        rules use (the ego's own values, its leader, next light and lane; no other vehicle, light state or
        junction foe), so no actors, nearest-actor features, light states or foe (empty) unless the tick ends
        the episode, which is then read whole. The ruled values are the same either way."""
        try:
            r = self._m.advance(self._h, step, -1 if action is None else action, decision, observe, lean)
        except RuntimeError as exc:  # libsumo's step or a getter raised in C++
            raise SimulationError(f"SUMO simulationStep failed: {exc}") from exc
        return self._out(r)

    def _out(self, r: RuledTick) -> tuple[RuledTick, np.ndarray]:
        actors = _NO_ACTORS
        if r.actor_count:
            actors = np.empty((7, r.actor_count), dtype=np.float32)
            self._m.columns(self._h, actors)
        return r, actors


def compiled_rules(module: Any, config: RuleConfig) -> Any:
    """``config`` as the extension's rules capsule (made once per session; every episode's capture uses it).
    The weights and :data:`RULE_CONSTANTS` go by name; the extension requires each name it reads, and no other."""
    w = config.reward
    weights = {f.name: float(getattr(w, f.name)) for f in fields(w) if f.name != "red_approach_yellow"}
    actions = [(float(a.accel_mps2), math.nan if a.target_speed is None else float(a.target_speed),
                a.follows_leader, a.lane_change, 1 if a.skill == "line" else 2 if a.skill else 0, float(a.brake_mps2),
                a.gentle)
               for a in config.actions]
    return module.rules_new(config.stall_ticks, config.idle_ticks, config.max_steps, config.clear_tls_m,
                            config.clear_leader_m, config.tick_s, dict(config.lane_counts),
                            {k: [(float(d), s) for d, s in v] for k, v in config.programs.items()},
                            weights, w.red_approach_yellow, actions,
                            {k: float(v) for k, v in RULE_CONSTANTS.items()})
