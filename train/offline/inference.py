"""Action inference: which discrete action a driver that chose none (SUMO's ``idm`` and ``sumo``) was in effect taking.

Rule ``nearest-rollout``, version 2 (:data:`RULE`, stored in every dataset manifest): each action is rolled
forward over the decision's interval with the session's own controllers, and the label is the one whose mean
acceleration is nearest the recorded one (ties within :data:`TIE_MPS2` go to :data:`PREFERENCE`); the residual
is kept as ``infer_error_mps2``. Version 2 adds the guard: where the recording's speed is the bound a guarded
session's safety checks would hold a policy's ego to (SUMO's own driver, :data:`GUARD_BOUND_DRIVERS`, in a
``guard sumo`` session), every rolled tick is held to the recorded speed of that tick, as SUMO would hold it.
A pure function of the recorded ticks; the rule in full: docs/datasets.md."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivelog.ingest.sim.shaping import ACTION_SETS, Action
from drivelog.ingest.sim.tickrules import drive_accel
from drivelog.store.channels import TICK_S

RULE = "nearest-rollout"
"""Name of the inference rule (module docstring)."""
RULE_VERSION = 2
"""Bump when the rule changes what it labels; a manifest names the version its labels came from (1: no guard
bound; 2: :data:`GUARD_BOUND_DRIVERS` bounded in guarded sessions)."""
GUARD_BOUND_DRIVERS = ("sumo",)
"""Drivers whose recorded speed is a guarded session's bound: SUMO's ``sumo`` driver is Krauss with the ego's own
vType (sigma 0, no dawdling), so each tick it drives at the safe speed that the guard (speed mode 31: safe
speed behind the leader, right of way, red lights, accel/decel limits) lets a policy's ego reach and no faster.
SUMO's ``idm`` driver follows another car-following model, whose speeds are no such bound."""
TIE_MPS2 = 0.1
"""Actions whose rolled-forward mean acceleration is within this of the nearest (m/s²) are tied."""
PREFERENCE = ("follow", "line", "stop", "v100", "v080", "v060", "v040", "v020")
"""Tie order by action name (``skills`` set); actions not named here follow, by index."""
RULE_TEXT = ("label = the action whose n-tick rollout from the recorded state (session controllers; leader "
             f"speed held) gives the mean acceleration nearest the recorded (v[t+n] - v[t]) / (n dt); actions "
             f"within {TIE_MPS2} m/s2 of the nearest are tied and go to the first of {', '.join(PREFERENCE)}, "
             "then the lowest index; for SUMO's own driver in a guarded session every rolled tick is held to the "
             "recorded speed of that tick (the guard's bound)")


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


def rollout_accel(spec: Action, state: State, ticks: int, bound: Sequence[float] | None = None) -> float:
    """Mean acceleration (m/s²) over ``ticks`` ticks of holding ``spec`` from ``state`` (module docstring);
    ``bound``: the guard's speed bound of each of those ticks (m/s; None: unguarded)."""
    if bound is not None and len(bound) != ticks:
        raise ValueError(f"a bound of {len(bound)} speeds for {ticks} ticks")
    v, gap, tls = state.speed_mps, state.leader_gap_m, state.tls_distance_m
    for k in range(ticks):
        v_next = max(0.0, v + drive_accel(spec, v, state.limit_mps, (gap, state.leader_speed_mps), tls, TICK_S) * TICK_S)
        if bound is not None:
            v_next = min(v_next, bound[k])
        gap += (state.leader_speed_mps - v_next) * TICK_S
        tls -= v_next * TICK_S
        v = v_next
    return (v - state.speed_mps) / (ticks * TICK_S)


def infer_action(state: State, end_speed_mps: float, ticks: int, actions: Sequence[Action],
                 bound: Sequence[float] | None = None) -> tuple[int, float]:
    """(action index, |residual| m/s²) of the decision from ``state`` held ``ticks`` ticks, ending at
    ``end_speed_mps`` (the rule of the module docstring); ``bound``: the recorded speeds of those ticks when
    they are the guard's bound (:data:`GUARD_BOUND_DRIVERS`), else None."""
    if ticks < 1:
        raise ValueError(f"a decision lasts at least one tick, got {ticks}")
    recorded = (end_speed_mps - state.speed_mps) / (ticks * TICK_S)
    errors = np.array([abs(rollout_accel(a, state, ticks, bound) - recorded) for a in actions])
    tied = [i for i in range(len(actions)) if errors[i] <= errors.min() + TIE_MPS2]
    best = min(tied, key=lambda i: (_rank(actions[i].name), i))
    return best, float(errors[best])


def _rank(name: str) -> int:
    return PREFERENCE.index(name) if name in PREFERENCE else len(PREFERENCE)


def action_names(action_set: str) -> list[str]:
    """The names of an action set's actions, by index."""
    return [a.name for a in ACTION_SETS[action_set]]
