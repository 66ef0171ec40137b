"""Action inference: which discrete action a driver that chose none (SUMO's ``idm``) was in effect taking.

Rule ``nearest-rollout``, version 1 (:data:`RULE`, stored in every dataset manifest). For a decision that starts
at recorded tick t and is held for n ticks (until the next decision tick, or the episode's last tick):

1. the *recorded* mean acceleration of the interval is (v[t + n] − v[t]) / (n · 0.05 s), from the recorded
   ego speeds (m/s);
2. each action of the action set is rolled forward n ticks from the recorded state at t with the session's
   own controllers (``tickrules.drive_accel``, as a session applies an action): speed v, the lane's limit, the
   leader's bumper gap and speed (held constant: its future is not the ego's to choose), the distance to the
   next stop line; each tick applies the controller's acceleration
   (clipped at −``MAX_BRAKE``), v ← max(0, v + a · dt), and the gap and stop-line distance shrink by v · dt;
3. the label is the action whose rolled-forward mean acceleration (v_n − v) / (n · dt) is nearest the recorded
   one (absolute difference, m/s²); actions within :data:`TIE_MPS2` of the nearest count as tied, and a tie
   goes to the first of :data:`PREFERENCE` (then the lowest index). Ties are common: from a standstill every
   target speed above the reached speed saturates at 3 m/s², at the limit ``follow`` and ``v100`` both hold,
   waiting at a red light ``stop`` and ``line`` both stay at 0. The preference names what SUMO's driver does
   (follow the road at the limit behind its leader, stop at lines), so target speeds are labels only where
   they explain the interval better. The rule is a pure function of the recorded ticks.

The residual (the best action's difference, m/s²) is kept per transition (``infer_error_mps2``) so a dataset
shows how well the action set explains the driver. Lane changes are SUMO's in every set (the ``accel`` set's
lane actions predict the same acceleration as ``keep`` and lose the tie).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivelog.ingest.sim.shaping import ACTION_SETS, Action
from drivelog.ingest.sim.tickrules import drive_accel
from drivelog.store.channels import TICK_S

RULE = "nearest-rollout"
"""Name of the inference rule (module docstring)."""
RULE_VERSION = 1
"""Bump when the rule changes what it labels; a manifest names the version its labels came from."""
TIE_MPS2 = 0.1
"""Actions whose rolled-forward mean acceleration is within this of the nearest (m/s²) are tied."""
PREFERENCE = ("follow", "line", "stop", "v100", "v080", "v060", "v040", "v020")
"""Tie order by action name (``skills`` set); actions not named here follow, by index."""
RULE_TEXT = ("label = the action whose n-tick rollout from the recorded state (session controllers; leader "
             f"speed held) gives the mean acceleration nearest the recorded (v[t+n] - v[t]) / (n dt); actions "
             f"within {TIE_MPS2} m/s2 of the nearest are tied and go to the first of {', '.join(PREFERENCE)}, "
             "then the lowest index")


@dataclass(frozen=True, slots=True)
class State:
    """The recorded ego state a decision starts from (what ``tickrules.drive_accel`` reads)."""

    speed_mps: float
    limit_mps: float
    """The lane's speed limit; the last positive one of the episode when the tick has none."""
    leader_gap_m: float
    """Bumper gap to the leader; inf without one."""
    leader_speed_mps: float
    tls_distance_m: float
    """Distance to the next signal's stop line; inf without one."""


def rollout_accel(spec: Action, state: State, ticks: int) -> float:
    """Mean acceleration (m/s²) over ``ticks`` ticks of holding ``spec`` from ``state`` (module docstring)."""
    v, gap, tls = state.speed_mps, state.leader_gap_m, state.tls_distance_m
    for _ in range(ticks):
        v_next = max(0.0, v + drive_accel(spec, v, state.limit_mps, (gap, state.leader_speed_mps), tls, TICK_S) * TICK_S)
        gap += (state.leader_speed_mps - v_next) * TICK_S
        tls -= v_next * TICK_S
        v = v_next
    return (v - state.speed_mps) / (ticks * TICK_S)


def infer_action(state: State, end_speed_mps: float, ticks: int, actions: Sequence[Action]) -> tuple[int, float]:
    """(action index, |residual| m/s²) of the decision from ``state`` held ``ticks`` ticks, ending at
    ``end_speed_mps`` (the rule of the module docstring)."""
    if ticks < 1:
        raise ValueError(f"a decision lasts at least one tick, got {ticks}")
    recorded = (end_speed_mps - state.speed_mps) / (ticks * TICK_S)
    errors = np.array([abs(rollout_accel(a, state, ticks) - recorded) for a in actions])
    tied = [i for i in range(len(actions)) if errors[i] <= errors.min() + TIE_MPS2]
    best = min(tied, key=lambda i: (_rank(actions[i].name), i))
    return best, float(errors[best])


def _rank(name: str) -> int:
    return PREFERENCE.index(name) if name in PREFERENCE else len(PREFERENCE)


def action_names(action_set: str) -> list[str]:
    """The names of an action set's actions, by index."""
    return [a.name for a in ACTION_SETS[action_set]]
