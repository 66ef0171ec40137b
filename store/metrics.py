"""The one definition of drivelog's safety and comfort metrics.

Used by the recorder (per tick and per episode), the store (episode table) and the evaluator. Units are in the
names; ticks are :data:`~drivelog.store.channels.TICK_S` = 0.05 s apart.

- leader: the vehicle ahead on the ego's lanes within :data:`LEADER_LOOKAHEAD_M` (bumper to bumper); one
  farther ahead is no leader (SUMO's ``getLeader`` returns the next vehicle on the ego's own lane however far).
- TTC = gap / (v_ego − v_leader) when closing, else +inf; gap bumper to bumper; +inf with no leader (none within
  the lookahead); TTC = 0 at a collision.
- jerk = Δaccel / 0.05 s (0 at an episode's first tick); per episode mean |jerk|, p95 |jerk| and range.
- emergency braking: a rising edge of accel < −4 m/s² (the paper's threshold), counted per episode.
- TTC classes per episode (the paper's Table 4): ``collision`` (TTC = 0), ``near_miss`` (0.5 ≤ min TTC ≤ 5 s),
  ``safe`` (min TTC > 10 s); the rest are ``critical`` (0 < min TTC < 0.5 s) and ``moderate`` (5–10 s).
- success: reached the route's end within 2,000 ticks (100 s), no collision, no red-light violation.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass

import numpy as np

from drivelog.store.channels import TICK_S

LEADER_LOOKAHEAD_M = 100.0
"""How far ahead a leader counts (bumper-to-bumper gap, m): the recorder reports none beyond it, the observation
sees none, and TTC is +inf."""
EMERGENCY_BRAKE_MPS2 = -4.0
"""Acceleration below which braking counts as emergency braking (m/s²)."""
MAX_EPISODE_TICKS = 2000
"""Ticks an episode may last before it times out (100 s at 20 Hz)."""
NEAR_MISS_S = (0.5, 5.0)
SAFE_S = 10.0


class Outcome(enum.StrEnum):
    """How an episode ended (the ``outcome`` column; a str, so it compares, encodes and stores as its value)."""

    SUCCESS = "success"
    COLLISION = "collision"
    TIMEOUT = "timeout"
    RED_LIGHT = "red_light"
    STALLED = "stalled"


class TtcClass(enum.StrEnum):
    """An episode's TTC class from its minimum TTC (the paper's Table 4 rows)."""

    COLLISION = "collision"
    CRITICAL = "critical"
    NEAR_MISS = "near_miss"
    MODERATE = "moderate"
    SAFE = "safe"


OUTCOMES: tuple[str, ...] = tuple(Outcome)
TTC_CLASSES: tuple[str, ...] = tuple(TtcClass)


def ttc_s(gap_m: float, speed_mps: float, leader_speed_mps: float) -> float:
    """Time to collision in seconds with a leader ``gap_m`` ahead (bumper to bumper); +inf when not closing or
    when the gap is beyond :data:`LEADER_LOOKAHEAD_M` (no leader)."""
    closing = speed_mps - leader_speed_mps
    if not gap_m <= LEADER_LOOKAHEAD_M or closing <= 0.0:  # inf and NaN gaps too
        return math.inf
    return max(gap_m, 0.0) / closing


def ttc_array(gap_m: np.ndarray, speed_mps: np.ndarray, leader_speed_mps: np.ndarray) -> np.ndarray:
    """Vectorised :func:`ttc_s`."""
    closing = np.asarray(speed_mps, dtype=float) - np.asarray(leader_speed_mps, dtype=float)
    gap = np.maximum(np.asarray(gap_m, dtype=float), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where((closing > 0) & (gap <= LEADER_LOOKAHEAD_M), gap / np.where(closing > 0, closing, 1.0),
                       np.inf)
    return out


def jerk_mps3(accel_mps2: float, prev_accel_mps2: float | None) -> float:
    """Jerk between consecutive ticks; 0 at the first tick of an episode."""
    return 0.0 if prev_accel_mps2 is None else (accel_mps2 - prev_accel_mps2) / TICK_S


def jerk_array(accel_mps2: np.ndarray) -> np.ndarray:
    """Per-tick jerk of an episode's acceleration series (first tick 0)."""
    a = np.asarray(accel_mps2, dtype=float)
    out = np.zeros_like(a)
    out[1:] = np.diff(a) / TICK_S
    return out


def emergency_brake_edge(accel_mps2: float, prev_accel_mps2: float | None) -> bool:
    """True on the tick where accel drops below the threshold (the previous tick was at or above it)."""
    prev = 0.0 if prev_accel_mps2 is None else prev_accel_mps2
    return accel_mps2 < EMERGENCY_BRAKE_MPS2 <= prev


def emergency_brake_count(accel_mps2: np.ndarray) -> int:
    """Rising edges of accel < −4 m/s² in an episode (a brake already on at the first tick counts once)."""
    below = np.asarray(accel_mps2, dtype=float) < EMERGENCY_BRAKE_MPS2
    if below.size == 0:
        return 0
    return int(below[0]) + int(np.count_nonzero(below[1:] & ~below[:-1]))


def ttc_class(min_ttc_s: float, collided: bool) -> str:
    """The episode's TTC class from its minimum TTC (0 at a collision)."""
    if collided or min_ttc_s <= 0.0:
        return TtcClass.COLLISION
    if min_ttc_s < NEAR_MISS_S[0]:
        return TtcClass.CRITICAL
    if min_ttc_s <= NEAR_MISS_S[1]:
        return TtcClass.NEAR_MISS
    if min_ttc_s <= SAFE_S:
        return TtcClass.MODERATE
    return TtcClass.SAFE


def is_success(outcome: str) -> bool:
    return outcome == Outcome.SUCCESS


@dataclass(frozen=True, kw_only=True)
class EpisodeMetrics:
    """Per-episode summary; the episode-end event carries it and the store's episode table equals it."""

    outcome: str
    steps: int
    success: bool
    collisions: int
    red_light_violations: int
    emergency_brakes: int
    min_ttc_s: float
    ttc_class: str
    mean_abs_jerk_mps3: float
    p95_abs_jerk_mps3: float
    min_abs_jerk_mps3: float
    max_abs_jerk_mps3: float
    mean_speed_mps: float
    distance_m: float
    route_completion: float
    reward_sum: float

    def to_dict(self) -> dict[str, object]:
        """JSON-safe dict: infinities become None."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> EpisodeMetrics:
        values = dict(data)
        if values.get("min_ttc_s") is None:
            values["min_ttc_s"] = math.inf
        return cls(**values)  # type: ignore[arg-type]


def summarize_episode(*, outcome: str, accel_mps2: np.ndarray, ttc: np.ndarray, speed_mps: np.ndarray,
                      distance_m: np.ndarray, route_progress: np.ndarray, reward: np.ndarray,
                      collision: np.ndarray, red_light: np.ndarray) -> EpisodeMetrics:
    """Summarise one episode from its per-tick ego series (all of equal length, in step order)."""
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r}")
    steps = len(accel_mps2)
    collided = bool(np.any(collision)) or outcome == Outcome.COLLISION
    ttc = np.where(np.asarray(collision, dtype=bool), 0.0, np.asarray(ttc, dtype=float))
    min_ttc = 0.0 if collided else (float(np.min(ttc)) if steps else math.inf)
    abs_jerk = np.abs(jerk_array(accel_mps2))
    dist = np.asarray(distance_m, dtype=float)
    return EpisodeMetrics(
        outcome=outcome,
        steps=steps,
        success=is_success(outcome),
        collisions=int(collided),
        red_light_violations=int(np.count_nonzero(red_light)),
        emergency_brakes=emergency_brake_count(accel_mps2),
        min_ttc_s=min_ttc,
        ttc_class=ttc_class(min_ttc, collided),
        mean_abs_jerk_mps3=float(abs_jerk.mean()) if steps else 0.0,
        p95_abs_jerk_mps3=float(np.percentile(abs_jerk, 95)) if steps else 0.0,
        min_abs_jerk_mps3=float(abs_jerk.min()) if steps else 0.0,
        max_abs_jerk_mps3=float(abs_jerk.max()) if steps else 0.0,
        mean_speed_mps=float(np.mean(speed_mps)) if steps else 0.0,
        distance_m=float(dist[-1] - dist[0]) if steps else 0.0,
        route_completion=float(np.max(route_progress)) if steps else 0.0,
        reward_sum=float(np.sum(reward)),
    )
