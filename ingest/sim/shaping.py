"""Actions, observations and rewards: the interface between a driver (or policy) and the simulated ego.

Defined here, below ``train``, because the recorder logs observations, actions and rewards in every tick, and
the training environment must see exactly what was recorded. The action sets (:data:`ACTION_SETS`: ``skills``,
``speed``, ``accel``), the observation (:data:`OBS_FIELDS`) and the reward presets (:data:`REWARD_PRESETS`, per
tick; a decision's reward is the sum over its ticks) are explained in docs/training.md ("The task")."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from drivelog.ingest.sim.controllers import (  # noqa: F401  (re-exported: the controllers' home before)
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
from drivelog.ingest.sim.turnfoe import NO_TURN
from drivelog.store.codec import Ego
from drivelog.store.metrics import LEADER_LOOKAHEAD_M, Outcome


@dataclass(frozen=True, slots=True)
class Action:
    name: str
    accel_mps2: float
    lane_change: int  # +1 left, -1 right, 0 stay
    target_speed: float | None = None
    """``speed``/``skills`` sets: target as a fraction of the speed limit (None: not a target-speed action)."""
    skill: str = ""
    """``skills`` set: "follow" (IDM behind the ego's leader at the lane's limit) or "line" (IDM towards a stop
    at the next signal's stop line, and behind the leader); "" for the other actions."""
    follows_leader: bool = False
    """A target-speed action that also keeps IDM's distance to the ego's leader (an ACC-style controller: the
    lower of the two accelerations)."""
    gentle: bool = False
    """A target-speed action of the ``gentle`` set (:func:`speed_control`'s ``gentle`` controller)."""
    brake_mps2: float = MAX_BRAKE
    """The hardest braking the action itself asks for (m/s²): ``MAX_BRAKE``, or ``GUARDED_BRAKE`` in a guarded
    session (:func:`session_actions`), where SUMO's safety checks do any harder braking."""


ACCEL_ACTIONS: tuple[Action, ...] = (
    Action("brake_hard", -6.0, 0),
    Action("brake", -3.0, 0),
    Action("ease", -1.0, 0),
    Action("keep", 0.0, 0),
    Action("accel", 1.0, 0),
    Action("accel_hard", 2.5, 0),
    Action("lane_left", 0.0, +1),
    Action("lane_right", 0.0, -1),
)
"""The ``accel`` set: brake levels, keep speed, accelerate levels, lane left/right (held accelerations)."""
SPEED_ACTIONS: tuple[Action, ...] = tuple(
    Action(f"v{round(100 * f):03d}", 0.0, 0, f) for f in (0.0, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9, 1.0))
"""The ``speed`` set: eight target speeds, 0 to 100% of the lane's limit (v000 ... v100); lanes are SUMO's
(its strategic lane changes keep the ego on its route)."""
GENTLE_ACTIONS: tuple[Action, ...] = tuple(replace(a, gentle=True) for a in SPEED_ACTIONS)
"""The ``gentle`` set: the ``speed`` set's eight targets, each reached by the gentle controller (gain
``GENTLE_GAIN``, settling at ``GENTLE_SETTLE``): a change of target asks for a third of the acceleration, and the
arrival has no jump, so the ego's jerk is lower for the same decisions."""
SKILL_ACTIONS: tuple[Action, ...] = (
    Action("stop", 0.0, 0, 0.0),
    Action("line", 0.0, 0, skill="line"),
    Action("follow", 0.0, 0, skill="follow"),
    *(Action(f"v{round(100 * f):03d}", 0.0, 0, f, follows_leader=True) for f in (0.2, 0.4, 0.6, 0.8, 1.0)),
)
"""The ``skills`` set: stop; stop at the next signal's line; follow the leader; five target speeds, each
behind the leader as "follow" is (so no action drives into the car ahead; lights and crossing traffic are the
policy's)."""
ACTION_SETS: dict[str, tuple[Action, ...]] = {"skills": SKILL_ACTIONS, "speed": SPEED_ACTIONS,
                                              "gentle": GENTLE_ACTIONS, "accel": ACCEL_ACTIONS}
ACTIONS = SKILL_ACTIONS
"""The default action set (names for docs and views; a session uses its config's set)."""
N_ACTIONS = len(ACTIONS)
assert all(len(s) == N_ACTIONS for s in ACTION_SETS.values())  # one policy shape for every set


GUARDS = ("sumo", "none")
"""``SessionConfig.guard``: sumo (SUMO's safety checks bound every action: safe speed behind the leader, right of
way at junctions, stopping for red lights, speed mode 31; the actions brake at most ``GUARDED_BRAKE``, SUMO
harder where safety needs it) or none (the actions alone drive the ego: collisions and red lights possible)."""
GUARDED_BRAKE = 3.5
"""The hardest braking an action asks for in a guarded session (m/s²; emergency braking starts at 4)."""


def session_actions(action_set: str, guard: str) -> tuple[Action, ...]:
    """What a session's action indices mean: the set's actions, braking at most ``GUARDED_BRAKE`` when guarded."""
    actions = ACTION_SETS[action_set]
    if guard == "none":
        return actions
    return tuple(replace(a, brake_mps2=GUARDED_BRAKE) for a in actions)


NEAREST_ACTORS = 6
NEAR_SCALE_M = 50.0
"""The nearest actors' offsets in the ego's frame are divided by this (m) and clipped to [-1, 1]."""
REL_SPEED_SCALE_MPS = 20.0
"""The nearest actors' speeds relative to the ego's are divided by this (m/s)."""
OBS_FIELDS: tuple[str, ...] = (
    "speed", "accel", "speed_limit", "route_progress", "route_remaining", "lane_index", "can_left", "can_right",
    "has_leader", "leader_gap", "leader_rel_speed", "ttc", "tls_distance", "tls_red", "tls_yellow", "tls_green",
    "tls_none", "x", "y", "heading_sin", "heading_cos", "tls_change", "foe_yield", "foe_ego_distance",
    "foe_time", "tls_eta", "stop_decel", "foe_clear", "ego_reach", "ego_clear",
    "turn_foe_time", "turn_foes", "turn_distance",
) + tuple(f"actor{k}_{f}" for k in range(NEAREST_ACTORS) for f in ("dx", "dy", "rel_speed"))
OBS_DIM = len(OBS_FIELDS)
OBS_LAYOUTS: dict[int, tuple[str, ...]] = {45: tuple(f for f in OBS_FIELDS if f not in (
    "foe_clear", "ego_reach", "ego_clear", "turn_foe_time", "turn_foes", "turn_distance"))}
"""Earlier observations by their width, fields named as in :data:`OBS_FIELDS`: 45 fields before the junction
foe's window and the minor-turn foes (runs e5, e6, lf1). A policy trained on one still drives: its first
layers are widened with zero weights for the fields it never saw (``policy_driver.model_from_state``)."""
Foe = tuple[float, float, bool, float, float]
"""The junction foe a tick's capture reports: the ego's distance to the conflict (m), the foe's time to it
(s), whether the ego must yield, the ego's distance to the conflict's far end (m), the foe's time to leave it
(s); see ``drivelog.ingest.sim.capture.TickState.foe``."""
NO_FOE: Foe = (math.inf, math.inf, False, math.inf, math.inf)
FOE_TIME_CAP_S = 10.0
"""The junction-foe times (``foe_time``, ``foe_clear``, ``ego_reach``, ``ego_clear``) are min(s, this) / this."""
TTC_CAP_S = 10.0
"""The observation's ``ttc`` is min(TTC, this) / this (1 with no leader)."""


def observe(ego: Ego, lane_count: int, bounds: tuple[float, float, float, float], actor_x: np.ndarray,
            actor_y: np.ndarray, actor_speed: np.ndarray, actor_distance: np.ndarray, *,
            signal_change_s: float = math.inf, foe: Foe = NO_FOE,
            turn: tuple[float, float, float] = NO_TURN, near: list[float] | None = None) -> list[float]:
    """The normalised observation vector (length :data:`OBS_DIM`, roughly in [−1, 1]) of one ego tick.

    Besides the ego record's fields it carries what a connected vehicle is told at a junction (not recorded
    elsewhere): ``signal_change_s``, the next light's SPaT countdown (seconds until its colour changes), and
    ``foe``, the crossing vehicle that reaches the junction's conflict first (the ego's distance to the
    conflict, the foe's time to it, whether the ego must yield; the foe's time to leave the conflict and the
    ego's times to reach and to leave it at its speed, so that "the two occupy the conflict at once" is two
    linear comparisons) — see ``Session``'s ``RawTick``; ``turn``, the foes of the ego's next minor turn
    (:meth:`drivelog.ingest.sim.turnfoe.TurnFoes.observe`), which SUMO's junction foes miss. ``near``: the
    nearest actors' features, :func:`near_features` of the ego and the actor columns, when the caller has them
    (the session's state capture computes them); None computes them here."""
    xmin, ymin, xmax, ymax = bounds
    has_leader = ego.leader_gap_m <= LEADER_LOOKAHEAD_M  # none beyond the lookahead (the recorder reports none)
    tls = ego.tls_state.lower()[:1]
    head = math.radians(ego.heading_deg)
    obs = [
        ego.speed_mps / 20.0, ego.accel_mps2 / 5.0, ego.speed_limit_mps / 20.0, ego.route_progress,
        min(ego.route_remaining_m, 1000.0) / 1000.0, ego.lane_index / 3.0,
        float(ego.lane_index + 1 < lane_count), float(ego.lane_index > 0),
        float(has_leader), ego.leader_gap_m / LEADER_LOOKAHEAD_M if has_leader else 1.0,
        (ego.speed_mps - ego.leader_speed_mps) / 20.0 if has_leader else 0.0,
        min(ego.ttc_s, TTC_CAP_S) / TTC_CAP_S if has_leader else 1.0,
        min(ego.tls_distance_m, 200.0) / 200.0, float(tls == "r"), float(tls == "y"), float(tls == "g"),
        float(tls == ""),
        2.0 * (ego.x_m - xmin) / max(xmax - xmin, 1.0) - 1.0, 2.0 * (ego.y_m - ymin) / max(ymax - ymin, 1.0) - 1.0,
        math.sin(head), math.cos(head),
        min(signal_change_s, TLS_ETA_CAP_S) / TLS_ETA_CAP_S, float(foe[2]), min(foe[0], 60.0) / 60.0, _foe_time(foe[1]),
        *signal_reach(ego.speed_mps, ego.tls_distance_m),
        *_foe_window(foe, ego.speed_mps), *turn,
    ]
    if near is None:
        near = near_features(ego.x_m, ego.y_m, ego.heading_deg, ego.speed_mps, actor_x, actor_y, actor_speed,
                             actor_distance)
    return obs + near


def _foe_time(t_s: float) -> float:
    return min(t_s, FOE_TIME_CAP_S) / FOE_TIME_CAP_S


def _foe_window(foe: Foe, speed_mps: float) -> tuple[float, float, float]:
    """``foe_clear``, ``ego_reach``, ``ego_clear``: the foe's time to leave the conflict, and the ego's times
    to reach and to leave it at its current speed (floored at 0.5 m/s, as the foe's are), each over
    :data:`FOE_TIME_CAP_S` and within [−1, 1] (negative: already past that edge); (1, 1, 1) with no foe."""
    v = max(speed_mps, 0.5)
    return max(_foe_time(foe[4]), -1.0), max(_foe_time(foe[0] / v), -1.0), max(_foe_time(foe[3] / v), -1.0)


TLS_ETA_CAP_S = 30.0
"""``tls_eta`` is min(seconds, this) / this: the scale of ``tls_change``, so that "arrives before the light
changes" is ``tls_eta < tls_change``, one linear comparison."""
STOP_DECEL_CAP = 2.0 * MAX_BRAKE
"""``stop_decel`` is min(v²/2d, this) / this (1: twice the ego's braking limit)."""


def signal_reach(speed_mps: float, tls_distance_m: float) -> tuple[float, float]:
    """The observation's ``tls_eta`` and ``stop_decel``: the time to the next light's stop line at the current
    speed (min(d / v, 30 s) / 30, the scale of ``tls_change``) and the deceleration a stop at it needs
    (v²/2d, over :data:`STOP_DECEL_CAP`); (1, 0) with no light ahead. Both follow from ``tls_distance`` and
    ``speed``, but as ratios a two-layer network would have to learn them: given directly, whether the ego
    reaches a red light before it turns (``tls_eta < tls_change``) and whether it can still stop
    (``stop_decel`` · 12 < 6 m/s²) are each one linear test."""
    if not math.isfinite(tls_distance_m):
        return 1.0, 0.0
    d = max(tls_distance_m, 0.0)
    eta = d / speed_mps if speed_mps > 0.01 else math.inf
    need = speed_mps * speed_mps / (2.0 * max(d, 0.5))
    return min(eta, TLS_ETA_CAP_S) / TLS_ETA_CAP_S, min(need, STOP_DECEL_CAP) / STOP_DECEL_CAP


def near_features(x_m: float, y_m: float, heading_deg: float, speed_mps: float, actor_x: np.ndarray,
                  actor_y: np.ndarray, actor_speed: np.ndarray, actor_distance: np.ndarray, *,
                  count: int = NEAREST_ACTORS, scale_m: float = NEAR_SCALE_M,
                  speed_scale_mps: float = REL_SPEED_SCALE_MPS) -> list[float]:
    """The observation's last ``3 * count`` values: for each of the ``count`` nearest actors, closest first
    (:func:`nearest_indices`), its offset from the ego (x_m, y_m) along and across the ego's heading over
    ``scale_m``, clipped to [-1, 1], and its speed minus the ego's over ``speed_scale_mps``; (1, 1, 0) for
    each missing actor. The offsets are float32 (the float32 columns minus the ego's position, as numpy
    computes them), rotated in float64. ``drivelog.ingest._capture`` computes the same values."""
    near: list[float] = []
    nearest = nearest_indices(actor_distance, count)
    if nearest:
        idx = list(nearest)
        head = math.radians(heading_deg)
        sin_h, cos_h = math.sin(head), math.cos(head)
        # Numpy only for the selection; per-actor arithmetic on six values is cheaper in plain Python.
        for dx, dy, speed in zip((actor_x[idx] - x_m).tolist(), (actor_y[idx] - y_m).tolist(),
                                 actor_speed[idx].tolist()):
            near += [_clip1((dx * sin_h + dy * cos_h) / scale_m), _clip1((dy * sin_h - dx * cos_h) / scale_m),
                     (speed - speed_mps) / speed_scale_mps]
    return near + [1.0, 1.0, 0.0] * (count - len(near) // 3)


def nearest_indices(distance: np.ndarray, count: int) -> tuple[int, ...]:
    """Indices of the ``count`` smallest of ``distance``, smallest first, ties by index."""
    n = len(distance)
    k = min(count, n)
    if k <= 0:
        return ()
    # np.partition + a mask is cheaper than argpartition on ~100-element arrays
    idx = np.flatnonzero(distance <= np.partition(distance, k - 1)[k - 1]) if n > k else np.arange(n)
    return tuple(i for _d, i in sorted(zip(distance[idx].tolist(), idx.tolist()))[:k])


def _clip1(value: float) -> float:
    return -1.0 if value < -1.0 else (min(value, 1.0))


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """Reward weights (see the module docstring); the defaults are the ``progress`` preset."""

    progress_per_m: float = 0.01
    time_per_tick: float = 0.0
    idle_per_tick: float = -0.002
    """Per tick stopped (< 0.1 m/s) while the way is free (no red/yellow light within 40 m, no leader within
    15 m): waiting for a light or a queue costs nothing, standing in a free road does."""
    jerk: float = -0.0001
    ttc_margin_s: float = 3.0
    ttc: float = -0.01
    red_margin_mps2: float = 2.5
    """Deceleration a red light may demand (v²/2d, to its stop line) before ``red_approach`` applies."""
    red_approach: float = -0.01
    """Per tick per m/s² of stopping deceleration over ``red_margin_mps2`` (capped at 5 m/s² over), while the
    ego's next light is red: a dense warning before a red-light violation ends the episode."""
    red_approach_yellow: bool = False
    """Also apply ``red_approach`` while the next light is yellow and the ego, at its current speed, reaches
    the stop line after the light turns red (the dilemma zone: running on is a violation to come, and the
    warning starts while a comfortable stop is still possible, not when the light is already red)."""
    overspeed: float = -0.01
    emergency_brake: float = -0.1
    success: float = 5.0
    collision: float = -5.0
    red_light: float = -5.0
    stalled: float = -2.0

    def tick_reward(self, *, progress_m: float, jerk_mps3: float, ttc_s: float, speed_mps: float,
                    speed_limit_mps: float, emergency_brake: bool, outcome: str | None,
                    idle_free: bool = False, red_ahead_m: float = math.inf) -> float:
        """The reward for arriving at a tick's state: the sum of :meth:`terms`."""
        return sum(self.terms(progress_m=progress_m, jerk_mps3=jerk_mps3, ttc_s=ttc_s, speed_mps=speed_mps,
                              speed_limit_mps=speed_limit_mps, emergency_brake=emergency_brake, outcome=outcome,
                              idle_free=idle_free, red_ahead_m=red_ahead_m).values())

    def terms(self, *, progress_m: float, jerk_mps3: float, ttc_s: float, speed_mps: float,
              speed_limit_mps: float, emergency_brake: bool, outcome: str | None,
              idle_free: bool = False, red_ahead_m: float = math.inf) -> dict[str, float]:
        """Each term of a tick's reward (:data:`REWARD_TERMS`), so its share of a return can be measured.
        ``red_ahead_m``: distance to the next light when it is red (inf otherwise)."""
        return dict(zip(REWARD_TERMS, self.term_values(
            progress_m=progress_m, jerk_mps3=jerk_mps3, ttc_s=ttc_s, speed_mps=speed_mps,
            speed_limit_mps=speed_limit_mps, emergency_brake=emergency_brake, outcome=outcome, idle_free=idle_free,
            red_ahead_m=red_ahead_m), strict=True))

    def term_values(self, *, progress_m: float, jerk_mps3: float, ttc_s: float, speed_mps: float,
                    speed_limit_mps: float, emergency_brake: bool, outcome: str | None,
                    idle_free: bool = False, red_ahead_m: float = math.inf) -> tuple[float, ...]:
        """:meth:`terms`' values in :data:`REWARD_TERMS` order (what a session computes every tick)."""
        need = speed_mps * speed_mps / (2.0 * max(red_ahead_m, 0.5)) if math.isfinite(red_ahead_m) else 0.0
        over = min(max(need - self.red_margin_mps2, 0.0), 5.0)
        terminal = (self.success if outcome == Outcome.SUCCESS else self.collision if outcome == Outcome.COLLISION
                    else self.red_light if outcome == Outcome.RED_LIGHT else self.stalled
                    if outcome == Outcome.STALLED else 0.0)
        return (
            self.progress_per_m * progress_m,
            self.time_per_tick,
            self.idle_per_tick if idle_free else 0.0,
            self.jerk * abs(jerk_mps3),
            self.ttc * (self.ttc_margin_s - ttc_s) if ttc_s < self.ttc_margin_s else 0.0,
            self.red_approach * over if over > 0 else 0.0,
            self.overspeed * (speed_mps - speed_limit_mps) if speed_mps > speed_limit_mps > 0 else 0.0,
            self.emergency_brake if emergency_brake else 0.0,
            terminal,
        )


def red_ahead_m(tls_state: str, tls_distance_m: float, speed_mps: float, signal_change_s: float, *,
                yellow: bool) -> float:
    """The distance to the next light for ``red_approach`` (inf where it does not apply): the light is red,
    or (``yellow``: :attr:`RewardConfig.red_approach_yellow`) it is yellow and the ego, at its current speed,
    reaches the stop line after the change (``speed · signal_change_s < tls_distance_m``)."""
    state = tls_state[:1]
    if state in ("r", "R"):
        return tls_distance_m
    if yellow and state in ("y", "Y") and speed_mps * signal_change_s < tls_distance_m:
        return tls_distance_m
    return math.inf


REWARD_TERMS = ("progress", "time", "idle", "jerk", "ttc", "red_approach", "overspeed", "emergency_brake",
                "terminal")
"""The terms of :meth:`RewardConfig.terms`, in order."""

REWARD_PRESETS: dict[str, RewardConfig] = {
    "progress": RewardConfig(),
    "signal": RewardConfig(red_approach_yellow=True),
    "smooth": RewardConfig(red_approach_yellow=True, jerk=-0.001),
    "legacy": RewardConfig(progress_per_m=0.1, time_per_tick=-0.01, idle_per_tick=0.0, jerk=-0.002, ttc=-0.05,
                           red_approach=0.0,
                           overspeed=-0.05, emergency_brake=-1.0, success=20.0, collision=-30.0,
                           red_light=-20.0, stalled=-10.0),
}
"""Named reward weights: ``signal`` (the default of ``train`` since format 1.4's runs: ``progress`` with the
yellow-light warning), ``smooth`` (``signal`` with ten times its jerk cost: a change between target speeds
costs as much as several ticks of progress), ``progress`` (runs up to policy:urban-ppo e5) and ``legacy`` (every run before that)."""


def preset_name(reward: RewardConfig) -> str | None:
    """The name of the preset whose weights ``reward`` has, or None for custom weights."""
    return next((name for name, weights in REWARD_PRESETS.items() if weights == reward), None)


def reward_preset(name: str) -> RewardConfig:
    from drivelog.errors import ConfigError

    try:
        return REWARD_PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown reward preset {name!r}; choose one of: {', '.join(REWARD_PRESETS)}",
                          flag="--reward") from None


def reward_of(value: RewardConfig | str | Mapping[str, Any]) -> RewardConfig:
    """Reward weights from a preset name, a dict of weights (how a checkpoint's config stores weights that are
    no preset's) or the weights themselves."""
    if isinstance(value, RewardConfig):
        return value
    if isinstance(value, Mapping):
        return RewardConfig(**value)
    return reward_preset(str(value))
