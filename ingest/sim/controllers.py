"""The ego's longitudinal controllers: the Intelligent Driver Model behind a leader or a stop line, and the
target-speed controllers (the ``speed`` set's and the ``gentle`` set's), with the ego's limits they work within.

Split from :mod:`drivelog.ingest.sim.shaping` (which re-exports every name): the actions there say what each
action asks for, these functions compute it, in the Python rules; ``ingest/_capture_rules.h`` computes the same,
operation for operation, from the constants ``tickrules.RULE_CONSTANTS`` hands it."""

from __future__ import annotations

import math

SPEED_GAIN = 3.0
"""Proportional gain of the target-speed controller (1/s): 1 m/s of error asks for 3 m/s²."""
GENTLE_GAIN = 1.0
"""The ``gentle`` set's controller gain (1/s): 1 m/s of error asks for 1 m/s²."""
GENTLE_SETTLE = 0.5
"""The ``gentle`` controller's settling acceleration (m/s²): near its target it asks for at least this much (or
the rest of the error within the tick), so it arrives without a last tick's jump."""
MAX_ACCEL = 3.0
"""The ego's acceleration limit (m/s², its vType's ``accel``)."""
MAX_BRAKE = 6.0
"""The ego's braking limit (m/s², its vType's ``decel``)."""


IDM_GAP_M = 2.0
"""IDM's standstill gap s0 (m) of the follow and line skills."""
IDM_HEADWAY_S = 1.5
"""IDM's time headway T (s)."""
IDM_COMFORT_DECEL = 2.5
"""IDM's comfortable deceleration b (m/s²)."""


def idm_accel(speed_mps: float, limit_mps: float, gap_m: float, obstacle_speed_mps: float) -> float:
    """The Intelligent Driver Model (Treiber et al. 2000): acceleration towards ``limit_mps`` behind an obstacle
    ``gap_m`` ahead moving at ``obstacle_speed_mps`` (``gap_m`` inf: a free road), within the ego's limits."""
    v0 = max(limit_mps, 0.1)
    free = 1.0 - (speed_mps / v0) ** 4
    if not math.isfinite(gap_m):
        return min(max(MAX_ACCEL * free, -MAX_BRAKE), MAX_ACCEL)
    dv = speed_mps - obstacle_speed_mps
    wanted = IDM_GAP_M + max(0.0, speed_mps * IDM_HEADWAY_S
                             + speed_mps * dv / (2 * math.sqrt(MAX_ACCEL * IDM_COMFORT_DECEL)))
    accel = MAX_ACCEL * (free - (wanted / max(gap_m, 0.1)) ** 2)
    return min(max(accel, -MAX_BRAKE), MAX_ACCEL)


def skill_accel(skill: str, speed_mps: float, limit_mps: float, leader_gap_m: float, leader_speed_mps: float,
                tls_distance_m: float) -> float:
    """The acceleration of a ``skills`` action: IDM behind the leader ("follow"), and also towards a standstill
    1 m before the next signal's stop line ("line"). Nothing here looks at the light's colour: the policy
    decides when to stop for it."""
    accel = idm_accel(speed_mps, limit_mps, leader_gap_m, leader_speed_mps)
    if skill == "line" and math.isfinite(tls_distance_m):
        accel = min(accel, idm_accel(speed_mps, limit_mps, max(tls_distance_m - 1.0, 0.1), 0.0))
    return accel


def speed_control(target_mps: float, speed_mps: float, dt_s: float, gentle: bool = False) -> float:
    """Acceleration (m/s²) towards ``target_mps``: ``SPEED_GAIN`` × error within [−MAX_BRAKE, MAX_ACCEL], and
    exactly the error's rate when that reaches the target within one tick (no endless creep towards 0).
    ``gentle``: ``GENTLE_GAIN`` × error, at least ``GENTLE_SETTLE`` (or the error's rate when that is less) in
    the error's direction, so that the last ticks before the target ask for no more than the ones before."""
    error = target_mps - speed_mps
    if gentle:
        accel = GENTLE_GAIN * error
        if abs(accel) < GENTLE_SETTLE:
            accel = math.copysign(min(GENTLE_SETTLE, abs(error) / dt_s), error)
        return min(max(accel, -MAX_BRAKE), MAX_ACCEL)
    if abs(error) <= MAX_ACCEL * dt_s:
        return error / dt_s if error > 0 else max(error / dt_s, -MAX_BRAKE)
    return min(max(SPEED_GAIN * error, -MAX_BRAKE), MAX_ACCEL)
