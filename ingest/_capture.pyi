"""Stub of ``drivelog.ingest._capture`` (ingest/_capture.cpp): one tick of SUMO state, the tick rules and the
observation in one call with the GIL released. Handles are opaque capsules; results are the named records of
:mod:`drivelog.ingest.sim.tick_records` (the extension fills those very classes)."""

from typing import Any, NewType

import numpy as np

from drivelog.ingest.sim.tick_records import CapturedTick, RuledTick

_Capture = NewType("_Capture", object)
"""An episode's capture (``new``)."""
_Rules = NewType("_Rules", object)
"""A session's tick rules, reward and actions (``rules_new``)."""
_Turn = NewType("_Turn", object)
"""One network's minor-turn caches (``turn_new``)."""

def bind(path: str, /) -> bool:
    """Find the libsumo getters in the already-loaded ``_libsumo`` extension at ``path``."""

def new(ego: str, to_edge: str, to_pos: float, leader_lookahead: float, foe_lookahead: float, radius: float,
        nearest: int, near_scale: float, speed_scale: float, tls_ids: list[str], /) -> _Capture:
    """An episode's capture (``radius`` NaN: every vehicle)."""

def tick(capture: _Capture, /) -> CapturedTick:
    """Gather this tick's state with the GIL released (raises RuntimeError for a libsumo exception)."""

def columns(capture: _Capture, out: np.ndarray[Any, np.dtype[np.float32]], /) -> None:
    """Copy the last tick's (7, actor_count) float32 columns into ``out`` (C-contiguous)."""

def rules_new(stall_ticks: int, idle_ticks: int, max_steps: int, clear_tls_m: float, clear_leader_m: float,
              tick_s: float, lane_counts: dict[str, int], programs: dict[str, list[tuple[float, str]]],
              weights: dict[str, float], red_approach_yellow: bool,
              actions: list[tuple[float, float, bool, int, int, float, bool]], constants: dict[str, float], /) -> _Rules:
    """A session's tick rules. ``weights``: ``RewardConfig``'s float fields by name; ``actions``: (accel,
    target speed or NaN, follows leader, lane change, skill code, braking limit, gentle); ``constants``: ``tickrules.RULE_CONSTANTS``.
    A missing or extra name in ``weights`` or ``constants`` raises KeyError."""

def attach_rules(capture: _Capture, rules: _Rules, /) -> None:
    """The rules ``advance``/``collect`` apply to this capture (its rule state starts afresh)."""

def attach_observe(capture: _Capture, turn_net: _Turn, xmin: float, ymin: float, xmax: float,
                   ymax: float, route_total_m: float, /) -> None:
    """The observation's inputs beyond the tick's state."""

def advance(capture: _Capture, step: int, action: int, decision: bool, observe: bool, lean: bool = False,
            /) -> RuledTick:
    """Apply the ego's action (-1: none), step SUMO, gather, apply the rules, observe when asked or on the
    episode's last tick; ``lean``: only the rules' inputs read, unless the tick ends the episode."""

def collect(capture: _Capture, step: int, arrived: int, /) -> RuledTick:
    """Gather, apply the rules and observe, without a step (an episode's first tick: ``arrived`` 0)."""

def turn_new(lookahead_m: float, time_cap_s: float, foes_cap: int, /) -> _Turn:
    """One network's minor-turn caches."""

def turn(turn_net: _Turn, ego: str, lane: str, /) -> tuple[float, float, float] | None:
    """(turn_foe_time, turn_foes, turn_distance), or None with no minor turn ahead."""
