"""Actions, observations and rewards: the interface between a driver (or policy) and the simulated ego.

Defined here, below ``train``, because the recorder logs observations, actions and rewards in every tick, and
the training environment must see exactly what was recorded.

Reward per tick, for arriving at a state (see docs/telemetry.md):
  +0.1 per metre of route progress, −0.01 per tick (time cost),
  −0.002·|jerk| (comfort), −0.05·(3 − TTC) when TTC < 3 s (safety margin),
  −0.05·(v − limit) when over the speed limit (m/s), −1 on an emergency-brake edge;
  terminal: +20 success, −30 collision, −20 red-light violation, −10 stalled (a timeout is a truncation: 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivelog.store.codec import Ego


@dataclass(frozen=True, slots=True)
class Action:
    name: str
    accel_mps2: float
    lane_change: int  # +1 left, -1 right, 0 stay


ACTIONS: tuple[Action, ...] = (
    Action("brake_hard", -6.0, 0),
    Action("brake", -3.0, 0),
    Action("ease", -1.0, 0),
    Action("keep", 0.0, 0),
    Action("accel", 1.0, 0),
    Action("accel_hard", 2.5, 0),
    Action("lane_left", 0.0, +1),
    Action("lane_right", 0.0, -1),
)
"""Discrete action space: brake levels, keep speed, accelerate levels, lane left/right."""
N_ACTIONS = len(ACTIONS)
NEAREST_ACTORS = 6
OBS_FIELDS: tuple[str, ...] = (
    "speed", "accel", "speed_limit", "route_progress", "route_remaining", "lane_index", "can_left", "can_right",
    "has_leader", "leader_gap", "leader_rel_speed", "ttc", "tls_distance", "tls_red", "tls_yellow", "tls_green",
    "tls_none", "x", "y", "heading_sin", "heading_cos",
) + tuple(f"actor{k}_{f}" for k in range(NEAREST_ACTORS) for f in ("dx", "dy", "rel_speed"))
OBS_DIM = len(OBS_FIELDS)


def observe(ego: Ego, lane_count: int, bounds: tuple[float, float, float, float], actor_x: np.ndarray,
            actor_y: np.ndarray, actor_speed: np.ndarray, actor_distance: np.ndarray) -> list[float]:
    """The normalised observation vector (length :data:`OBS_DIM`, roughly in [−1, 1]) of one ego tick."""
    xmin, ymin, xmax, ymax = bounds
    has_leader = math.isfinite(ego.leader_gap_m)
    tls = ego.tls_state.lower()[:1]
    head = math.radians(ego.heading_deg)
    obs = [
        ego.speed_mps / 20.0, ego.accel_mps2 / 5.0, ego.speed_limit_mps / 20.0, ego.route_progress,
        min(ego.route_remaining_m, 1000.0) / 1000.0, ego.lane_index / 3.0,
        float(ego.lane_index + 1 < lane_count), float(ego.lane_index > 0),
        float(has_leader), min(ego.leader_gap_m, 100.0) / 100.0 if has_leader else 1.0,
        (ego.speed_mps - ego.leader_speed_mps) / 20.0 if has_leader else 0.0,
        min(ego.ttc_s, 10.0) / 10.0,
        min(ego.tls_distance_m, 200.0) / 200.0, float(tls == "r"), float(tls == "y"), float(tls == "g"),
        float(tls == ""),
        2.0 * (ego.x_m - xmin) / max(xmax - xmin, 1.0) - 1.0, 2.0 * (ego.y_m - ymin) / max(ymax - ymin, 1.0) - 1.0,
        math.sin(head), math.cos(head),
    ]
    # Numpy only for the selection; per-actor arithmetic on six values is cheaper in plain Python.
    near: list[float] = []
    n = len(actor_distance)
    if n:
        k = min(NEAREST_ACTORS, n)
        # np.partition + a mask is cheaper than argpartition on ~100-element arrays
        idx = np.flatnonzero(actor_distance <= np.partition(actor_distance, k - 1)[k - 1]) if n > k else np.arange(n)
        rows = sorted(zip(actor_distance[idx].tolist(), idx.tolist(), (actor_x[idx] - ego.x_m).tolist(),
                          (actor_y[idx] - ego.y_m).tolist(), actor_speed[idx].tolist()))
        sin_h, cos_h = math.sin(head), math.cos(head)
        for _d, _i, dx, dy, speed in rows[:k]:
            near += [_clip1((dx * sin_h + dy * cos_h) / 50.0), _clip1((dy * sin_h - dx * cos_h) / 50.0),
                     (speed - ego.speed_mps) / 20.0]
    near += [1.0, 1.0, 0.0] * (NEAREST_ACTORS - len(near) // 3)
    return obs + near


def _clip1(value: float) -> float:
    return -1.0 if value < -1.0 else (min(value, 1.0))


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """Reward weights (see the module docstring)."""

    progress_per_m: float = 0.1
    time_per_tick: float = -0.01
    jerk: float = -0.002
    ttc_margin_s: float = 3.0
    ttc: float = -0.05
    overspeed: float = -0.05
    emergency_brake: float = -1.0
    success: float = 20.0
    collision: float = -30.0
    red_light: float = -20.0
    stalled: float = -10.0

    def tick_reward(self, *, progress_m: float, jerk_mps3: float, ttc_s: float, speed_mps: float,
                    speed_limit_mps: float, emergency_brake: bool, outcome: str | None) -> float:
        r = self.progress_per_m * progress_m + self.time_per_tick + self.jerk * abs(jerk_mps3)
        if ttc_s < self.ttc_margin_s:
            r += self.ttc * (self.ttc_margin_s - ttc_s)
        if speed_mps > speed_limit_mps > 0:
            r += self.overspeed * (speed_mps - speed_limit_mps)
        if emergency_brake:
            r += self.emergency_brake
        terminal = {"success": self.success, "collision": self.collision, "red_light": self.red_light,
                    "stalled": self.stalled}
        return r + terminal.get(outcome or "", 0.0)
