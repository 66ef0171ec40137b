"""A session's data: its settings, one episode's state, and one tick as SUMO gave it and as records.

:class:`SessionConfig` is how a session runs its episodes; :class:`EpisodeState` is one episode's state, split
into the simulation side and the record side; :class:`RawTick` is what one state capture said, and
:class:`Tick` the records :meth:`~drivelog.ingest.sim.session.Session.assemble` built from it. Also the SUMO
options of an episode (:func:`sumo_args`) and the curriculum's draw (:func:`assisted`).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from drivelog.errors import ConfigError, FormatError
from drivelog.ingest.sim.scenarios import EpisodePlan
from drivelog.ingest.sim.shaping import (
    ACTION_SETS,
    GUARDS,
    NO_FOE,
    REWARD_TERMS,
    Foe,
    RewardConfig,
    preset_name,
    reward_of,
)
from drivelog.ingest.sim.sumo import Collision
from drivelog.ingest.sim.tick_records import Record, Series
from drivelog.ingest.sim.tickrules import SERIES, CompiledTicks, PythonTicks
from drivelog.ingest.sim.turnfoe import NO_TURN
from drivelog.store import metrics
from drivelog.store.channels import TICK_S
from drivelog.store.codec import Actors, Ego, Event, Tls
from drivelog.store.tables import MAX_STEPS_LIMIT

SPEED_MODE_CONTROLLED = 32
"""Only bit 5 set: no safe-speed, accel/decel-limit, right-of-way or red-light checks (collisions possible)."""
SPEED_MODE_ASSISTED = 31
"""SUMO's default: safe speed behind leaders, accel/decel limits, right of way, braking for red lights. A guarded
session's ego (``SessionConfig.guard`` sumo) and the curriculum's assisted episodes drive in this mode."""
IDLE_CLEAR_TLS_M = 40.0
"""A red or yellow light closer than this (m) means the ego is waiting, not idling."""
IDLE_CLEAR_LEADER_M = 15.0
"""A leader closer than this (bumper gap, m) means the ego is queuing, not idling."""
FOE_LOOKAHEAD_M = 60.0
"""How far ahead (m of the ego's route) SUMO's junction foes are looked for (:attr:`RawTick.foe`)."""
LANE_CHANGE_MODE_CONTROLLED = 257
"""Strategic changes to stay on the route (bits 0–1 = 1) and collision-free TraCI lane requests (bits 8–9 = 1)."""
LANE_CHANGE_MODE_SUMO = 1621
"""SUMO's default, what its own driver changes lanes by: strategic, cooperative, speed-gain and keep-right
changes (bits 0–7 = 01010101), TraCI requests that respect the others' gaps (bits 8–9 = 2), sublane 1."""
LANE_CHANGES = ("route", "sumo")
"""``SessionConfig.lane_changes``: route (:data:`LANE_CHANGE_MODE_CONTROLLED`: SUMO changes the ego's lane only
to stay on its route) or sumo (:data:`LANE_CHANGE_MODE_SUMO`: every change SUMO's own driver makes)."""

SESSION_FORMAT = 4
"""The shape :meth:`SessionConfig.to_dict` writes, named by its :data:`FORMAT_KEY`. Session data without that key
is older: format 1 when it has ``decision_ticks`` (everything written since decision intervals: checkpoint
configs, recordings' ``run_start``, the policy topic's ``session`` header, dataset manifests), else format 0
(before them)."""
FORMAT_KEY = "session_format"
FORMAT_DEFAULTS: dict[int, dict[str, Any]] = {
    0: {"decision_ticks": 1, "action_set": "accel", "reward": "legacy", "guard": "none"},
    1: {"reward": "progress", "guard": "none"},
    2: {"guard": "none"},
    3: {},
    4: {},
}
"""What a key absent from session data meant, by format; a key absent here too means :class:`SessionConfig`'s
default. Format 0 decided every tick in the ``accel`` set with ``legacy`` rewards; format 1 data without
``reward`` (behaviour-cloning checkpoints) acted in the ``progress`` rewards; formats before 3 had no guard;
formats before 4 had no ``lane_changes`` (their egos changed lanes by route, the default). The one place these live."""
DROPPED_KEYS = frozenset({"leader_lookahead_m"})
"""Keys that data of formats before 2 may carry and no setting reads any more."""
POLICY_FIELDS = ("decision_ticks", "action_set", "guard", "lane_changes", "idle_ticks", "reward")
"""The settings a policy acts in, which travel with it (a checkpoint's, a learner's weights): what its actions
mean (decision interval, action set, guard, lane changes) and what its rewards meant (stall rule, reward weights). The rest (episode
length, recorded radius, insertion wait, assistance) are the episodes' own."""


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    """How a session runs its episodes."""

    max_steps: int = metrics.MAX_EPISODE_TICKS
    """Ticks (0.05 s) before an episode times out (truncated); 2,000 (100 s) is the success deadline."""
    stall_ticks: int = 1200
    """Consecutive ticks below 0.1 m/s after which the episode ends as stalled (60 s): gridlock."""
    idle_ticks: int = 300
    """Ticks below 0.1 m/s with the way free (no red/yellow light within 40 m, no leader within 15 m), counted
    since the ego last moved, after which the episode ends as stalled (15 s): standing in a free road."""
    decision_ticks: int = 10
    """Ticks each decision's action is held (10 = 0.5 s; a policy or random driver decides every this many
    ticks); telemetry stays 20 Hz: every tick is recorded, ego.action_held marks the ticks between decisions."""
    action_set: str = "skills"
    """What action indices mean: skills (stop, stop at the line, follow, target speeds), speed (target
    speeds), gentle (the same target speeds, reached gently) or accel (the original accelerations and lane
    changes)."""
    guard: str = "sumo"
    """What bounds the ego's actions: sumo (SUMO's safety checks, speed mode 31: safe speed behind the leader,
    right of way at junctions, stopping for red lights; the actions themselves brake at most 3.5 m/s²) or none
    (the actions alone: collisions and red lights possible). Session data of formats before 3 means none."""
    lane_changes: str = "route"
    """Which lane changes SUMO makes for a controlled ego: route (only those that keep it on its route; the
    policy's own lane actions aside) or sumo (every change SUMO's own driver makes: also to pass a slower or
    stopped leader, to let others merge, to keep right). Session data of formats before 4 means route."""
    assist: float = 0.0
    """Probability that an episode of a controlled ego is *assisted*: SUMO keeps the ego at a safe speed
    behind leaders and stops it for red lights (speed mode 31). The training curriculum's knob; evaluation
    and recording always run 0 (the real task)."""
    actor_radius_m: float | None = None
    """Record (and observe) only actors within this many metres of the ego (default: all)."""
    insert_timeout_s: float = 60.0
    """How long after its departure time the ego may wait for insertion (s)."""
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.max_steps <= MAX_STEPS_LIMIT:
            raise ConfigError(f"max steps must be in [1, {MAX_STEPS_LIMIT}] (what the store holds), got "
                              f"{self.max_steps}", flag="--max-steps")
        if self.actor_radius_m is not None and self.actor_radius_m <= 0:
            raise ConfigError("actor radius must be positive", flag="--actor-radius")
        if not 1 <= self.decision_ticks <= 200:
            raise ConfigError(f"decision ticks must be in [1, 200], got {self.decision_ticks}",
                              flag="--decision-ticks")
        if self.action_set not in ACTION_SETS:
            raise ConfigError(f"unknown action set {self.action_set!r}; choose one of: {', '.join(ACTION_SETS)}",
                              flag="--action-set")
        if self.guard not in GUARDS:
            raise ConfigError(f"unknown guard {self.guard!r}; choose one of: {', '.join(GUARDS)}", flag="--guard")
        if self.lane_changes not in LANE_CHANGES:
            raise ConfigError(f"unknown lane changes {self.lane_changes!r}; choose one of: {', '.join(LANE_CHANGES)}",
                              flag="--lane-changes")
        if not 0.0 <= self.assist <= 1.0:
            raise ConfigError(f"assist must be in [0, 1], got {self.assist}", flag="--assist")
        if self.stall_ticks < 1 or self.idle_ticks < 1:
            raise ConfigError("stall and idle limits must be at least 1 tick", flag="--idle-ticks")

    def is_decision(self, step: int) -> bool:
        """Whether a controlling driver chooses a new action at episode tick ``step``."""
        return step % self.decision_ticks == 0

    def policy_fields(self) -> dict[str, Any]:
        """The :data:`POLICY_FIELDS` values, for ``replace(other, **config.policy_fields())``."""
        return {name: getattr(self, name) for name in POLICY_FIELDS}

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-able) of format :data:`SESSION_FORMAT`: every field, ``reward`` a preset name where
        it is one (its weights otherwise), and ``session_format``. :meth:`from_dict` reads it back."""
        values: dict[str, Any] = {FORMAT_KEY: SESSION_FORMAT}
        values.update((f.name, getattr(self, f.name)) for f in fields(self))
        values["reward"] = preset_name(self.reward) or asdict(self.reward)
        return values

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SessionConfig:
        """Session data of any format (:data:`SESSION_FORMAT` and older; a key it lacks means what
        :data:`FORMAT_DEFAULTS` says); ``reward`` a preset name, a dict of weights or a ``RewardConfig``.
        FormatError for data no format has: another format, an unknown key, a value out of range."""
        if not isinstance(data, Mapping):
            raise FormatError(f"session settings must be a mapping of names to values, not {type(data).__name__}")
        values = dict(data)
        version = values.pop(FORMAT_KEY, 1 if "decision_ticks" in values else 0)
        if type(version) is not int or version not in FORMAT_DEFAULTS:
            raise FormatError(f"session settings of format {version!r}; this drivelog reads formats 0 to "
                              f"{SESSION_FORMAT}")
        dropped = DROPPED_KEYS if version < 2 else frozenset()
        unknown = sorted(set(values) - {f.name for f in fields(cls)} - dropped)
        if unknown:
            raise FormatError(f"unknown session setting(s) {', '.join(map(repr, unknown))} (format {version})")
        given = {**FORMAT_DEFAULTS[version], **{k: v for k, v in values.items() if k not in dropped}}
        try:
            if "reward" in given:
                given["reward"] = reward_of(given["reward"])
            return cls(**given)
        except (ConfigError, TypeError, ValueError) as exc:
            raise FormatError(f"bad session settings (format {version}): {exc}") from None

    def to_flat(self) -> dict[str, Any]:
        """:meth:`to_dict` without ``assist``, for a config that carries the session's keys flat beside its own
        and whose ``assist`` is its own (a checkpoint's: the training curriculum's)."""
        values = self.to_dict()
        del values["assist"]
        return values

    @classmethod
    def from_flat(cls, data: Mapping[str, Any]) -> SessionConfig:
        """The session in a config of :meth:`to_flat`'s keys and others (a checkpoint's ``config``): the
        session's keys read by :meth:`from_dict`, the rest (``assist`` among them) left alone."""
        return cls.from_dict({k: v for k, v in data.items() if k in FLAT_KEYS})


FLAT_KEYS = frozenset({FORMAT_KEY} | {f.name for f in fields(SessionConfig)} - {"assist"})
"""The keys :meth:`SessionConfig.to_flat` writes."""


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
class EpisodeState:
    """One episode's state. The simulation side (``step`` to ``series``, written by :meth:`Session.step_raw`)
    decides the outcome and every value of the records; the record side (``last``, written by
    :meth:`Session.assemble`) builds them. The two sides may run on different threads, so neither writes the
    other's fields."""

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
    tls_ids: list[str] = field(default_factory=list)
    tls_x: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    tls_y: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    ticks: CompiledTicks | PythonTicks | None = None
    """This episode's ticks (``SumoSim.ticks``: step, state capture and the tick rules)."""
    term_names: tuple[str, ...] = REWARD_TERMS
    term_rows: list[tuple[float, ...]] = field(default_factory=list)
    """Each rewarded tick's reward terms (``RewardConfig.term_values``, in ``term_names`` order); summed at the end."""
    series: list[Series] = field(default_factory=list)
    """Per tick: the :data:`SERIES` values, for the episode's metrics (the tick rules' ``record.series``)."""
    # record side
    last: Tick | None = None
    """The latest tick assembled (under ``lock``)."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def progress_over_m(self) -> float:
        """The length route progress is measured over: the route's, or 1 m when it is not a positive length."""
        total = self.route_total_m
        return total if math.isfinite(total) and total > 0 else 1.0

    def end(self, tick: Tick, outcome: str) -> None:
        """Close the episode on its last tick: ``tick`` gets the outcome, the episode's metrics (from
        :data:`SERIES`), each reward term's sum and the ``episode_end`` event."""
        s = {k: np.array(v, dtype=float) for k, v in zip(SERIES, zip(*self.series))}  # one contiguous array each
        summary = metrics.summarize_episode(
            outcome=outcome, accel_mps2=s["accel"], ttc=s["ttc"], speed_mps=s["speed"], distance_m=s["distance"],
            route_progress=s["progress"], reward=s["reward"], collision=s["collision"].astype(bool),
            red_light=s["red_light"].astype(bool))
        tick.done, tick.outcome, tick.metrics = True, outcome, summary
        tick.reward_terms = {}
        for name, values in zip(self.term_names, zip(*self.term_rows)):
            total = 0.0
            for value in values:  # in tick order, as a running sum: the same float as adding tick by tick
                total += value
            tick.reward_terms[name] = total
        tick.events.append(Event(self.index, tick.ego.step, tick.ego.sim_time_ns, "episode_end", outcome=outcome,
                                 detail_json=json.dumps(summary.to_dict(), sort_keys=True)))


@dataclass(slots=True)
class RawTick:
    """What SUMO said at one tick, gathered on the simulation's thread by :meth:`Session.step_raw` (one state
    capture, ``SumoSim.capture``, which also builds the actor columns and the observation's nearest-actor
    features, and the outcome rule); :meth:`Session.assemble` turns it into a :class:`Tick` (records,
    observation, reward, metrics) without calling libsumo, so it can run on another thread."""

    ep: EpisodeState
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
    foe: Foe = NO_FOE
    """The most urgent crossing/merging vehicle at the ego's next junction (SUMO's junction foes within
    :data:`FOE_LOOKAHEAD_M`): the ego's distance to the conflict (m), the foe's time to it (s), whether the ego
    must yield to it, the ego's distance to the conflict's far end (m), the foe's time to leave it (s)
    (:data:`~drivelog.ingest.sim.shaping.Foe`). :data:`~drivelog.ingest.sim.shaping.NO_FOE` when there is none."""
    turn: tuple[float, float, float] = NO_TURN
    """The foes of the ego's next minor turn, normalised (:meth:`drivelog.ingest.sim.turnfoe.TurnFoes.observe`)."""
    obs: list[float] | None = None
    """The tick's observation when the compiled capture built it (``shaping.observe``'s values); None: the
    session builds it when it is wanted."""
    record: Record | None = None
    """The ego record's values beyond its state, from the tick rules."""




def sumo_args(net: str, routes: str, seed: int, car_follow_model: str | None = None) -> list[str]:
    """The SUMO options of an episode (file names as given). ``car_follow_model`` (SUMO's name, e.g. ``IDM``)
    becomes the default car-following model, which only the ego's vType takes: the background's names its own
    (``scenarios.plan_episode``), so the route file, and with it the traffic, is the same for every driver."""
    model = [] if car_follow_model is None else ["--default.carfollowmodel", car_follow_model]
    return ["-n", net, "-r", routes, "--step-length", str(TICK_S), "--seed", str(seed), *model,
            "--collision.action", "warn", "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
            "--time-to-teleport", "30", "--no-step-log", "true", "--no-warnings", "true",
            "--ignore-route-errors", "true", "--begin", "0"]


def assisted(probability: float, seed: int) -> bool:
    """Whether the episode with SUMO seed ``seed`` is assisted at assist ``probability`` (a pure function of
    both, so a recording's episodes can be replayed with the same assistance)."""
    if probability <= 0.0:
        return False
    if probability >= 1.0:
        return True
    draw = np.random.SeedSequence([seed, 0xA5515]).generate_state(1, dtype=np.uint32)[0]
    return float(draw) / 2**32 < probability
