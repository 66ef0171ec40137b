"""One tick of SUMO state in one call: every vehicle as float32 columns, and what the session asks about the ego.

Part of the libsumo adapter (:mod:`drivelog.ingest.sim.sumo` hands it the libsumo module; nothing else calls it).
Two interchangeable paths produce the same :class:`TickState`, bit for bit:

* :class:`CompiledCapture`: ``drivelog.ingest._capture`` (ingest/_capture.cpp) calls libsumo's C++ getters in
  one call per tick with the GIL released and writes the columns (and the observation's nearest-actor
  features, :func:`drivelog.ingest.sim.shaping.near_features`) itself;
* :func:`capture_python`: the same getters through libsumo's Python wrapper, the columns built with numpy; the
  fallback when the extension is not built or does not fit the installed libsumo.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivelog.ingest.sim.shaping import NEAR_SCALE_M, NEAREST_ACTORS, REL_SPEED_SCALE_MPS, Foe, near_features
from drivelog.ingest.sim.tick_records import CapturedTick, Collision

__all__ = ["ACTOR_ROWS", "CaptureSpec", "Collision", "CompiledCapture", "TickState", "capture_python",
           "compiled_module"]

ACTOR_ROWS = ("x_m", "y_m", "z_m", "speed_mps", "accel_mps2", "angle_deg", "distance_m")
"""The rows of :attr:`TickState.actors`, in order (``distance_m``: to the ego, m)."""


@dataclass(frozen=True, kw_only=True)
class CaptureSpec:
    """What an episode's capture looks at; fixed for the episode."""

    ego_id: str
    to_edge: str
    """The ego's destination edge: ``driving_distance_m`` is measured to its end."""
    to_pos_m: float
    """Position on ``to_edge`` the driving distance is measured to (m; its length)."""
    leader_lookahead_m: float
    """A vehicle ahead whose gap (:attr:`TickState.leader`'s, min gap included, m) exceeds this is no leader.
    SUMO's ``getLeader`` is asked with this distance but returns the next vehicle on the ego's own lane however
    far ahead it is; the capture drops it (both paths, the same comparison in double)."""
    foe_lookahead_m: float
    radius_m: float | None
    """Keep only actors within this distance of the ego (m, compared in float32); None keeps all."""
    nearest: int = NEAREST_ACTORS
    """How many of the nearest kept actors :attr:`TickState.near` describes (``shaping.near_features``)."""
    near_scale_m: float = NEAR_SCALE_M
    """``shaping.near_features``'s ``scale_m``."""
    rel_speed_scale_mps: float = REL_SPEED_SCALE_MPS
    """``shaping.near_features``'s ``speed_scale_mps``."""
    tls_ids: tuple[str, ...]
    """The traffic lights whose states :attr:`TickState.tls_states` holds, in this order."""


@dataclass(slots=True)
class TickState:
    """One tick as SUMO reports it. Everything about the ego is None when the ego is not in the network."""

    actor_ids: list[str]
    """Ids of the actor columns: every vehicle but the ego, in SUMO's order, within ``radius_m``."""
    actors: np.ndarray
    """float32 [7, len(actor_ids)], C-contiguous, rows :data:`ACTOR_ROWS`; each tick's array is new (it may be
    read on another thread while the next tick is captured). Empty when the ego is not in the network."""
    near: list[float] | None
    """The observation's nearest-actor features, ``shaping.near_features`` of the ego and :attr:`actors`
    (computed here because the columns are here: in C++ on the compiled path)."""
    ego: tuple[float, float, float, float, float, float] | None
    """x, y, z (m), speed (m/s), acceleration (m/s²), angle (deg), as SUMO returns them (float64)."""
    leader: tuple[str, float, float] | None
    """Leader id, gap from the ego's front to its back plus the ego's min gap (m), its speed (m/s); None: none
    within ``leader_lookahead_m``."""
    next_tls: tuple[str, int, float, str] | None
    """The first entry of SUMO's ``getNextTLS``: light id, link index, distance (m), state character."""
    signal: tuple[float, int, float] | None
    """For ``next_tls``'s light: its next switch time (s), its phase index, the simulation time (s)."""
    foe: Foe | None
    """Of SUMO's junction foes within ``foe_lookahead_m``, the one whose time to the conflict, its distance over
    max(its speed, 0.5 m/s), is lowest: the ego's distance to the conflict (m), that time (s), whether the
    ego must yield, the ego's distance to the conflict's far end (m), the foe's time to leave it (its exit
    distance over the same speed, s). None: no foe (or none with a finite time)."""
    lane: tuple[str, str, int] | None
    """Lane id, road (edge) id, lane index."""
    driving_distance_m: float | None
    """SUMO's driving distance to the end of ``to_edge`` (negative when unreachable)."""
    distance_m: float | None
    """Odometer: distance driven since insertion (m)."""
    allowed_speed_mps: float | None
    tls_states: list[str]
    """States of ``tls_ids``, in order."""
    hits: list[Collision]
    """This tick's collisions that involve the ego."""
    arrived: bool
    """The ego arrived (left the network at its destination) this tick."""
    teleporting: bool
    """The ego started a teleport this tick."""


class CompiledCapture:
    """The capture through ``drivelog.ingest._capture`` (``module``, from :func:`compiled_module`)."""

    def __init__(self, module: Any, spec: CaptureSpec) -> None:
        radius = math.nan if spec.radius_m is None else float(spec.radius_m)
        self._m = module
        self.handle = module.new(spec.ego_id, spec.to_edge, float(spec.to_pos_m), float(spec.leader_lookahead_m),
                                 float(spec.foe_lookahead_m), radius, int(spec.nearest), float(spec.near_scale_m),
                                 float(spec.rel_speed_scale_mps), list(spec.tls_ids))
        """The extension's capsule of this episode's capture (``tickrules.CompiledTicks`` steps through it)."""

    def __call__(self) -> TickState:
        # TickState's fields by name, the actor count in place of the columns (copied out next). A libsumo
        # exception is a RuntimeError; SumoSim translates it.
        r: CapturedTick = self._m.tick(self.handle)
        actors = np.empty((7, r.actor_count), dtype=np.float32)
        self._m.columns(self.handle, actors)
        return TickState(
            actor_ids=r.actor_ids, actors=actors, near=r.near, ego=r.ego, leader=r.leader, next_tls=r.next_tls,
            signal=r.signal, foe=r.foe, lane=r.lane, driving_distance_m=r.driving_distance_m,
            distance_m=r.distance_m, allowed_speed_mps=r.allowed_speed_mps, tls_states=r.tls_states, hits=r.hits,
            arrived=r.arrived, teleporting=r.teleporting)


def compiled_module(libsumo: Any) -> Any | None:
    """``drivelog.ingest._capture`` bound to the loaded ``libsumo``, or None when the extension is missing or
    does not find every getter it calls (then use :func:`capture_python`)."""
    try:
        from drivelog.ingest import _capture
    except ImportError:  # not built, or built against other record classes (tick_records)
        return None
    try:
        found = _capture.bind(libsumo._libsumo.__file__)
    except (AttributeError, OSError):
        return None
    return _capture if found else None


def capture_python(t: Any, spec: CaptureSpec) -> TickState:
    """The same :class:`TickState` through libsumo's Python wrapper ``t`` (the fallback)."""
    v, sim, ego_id = t.vehicle, t.simulation, spec.ego_id
    ids = v.getIDList()
    pos = [v.getPosition3D(i) for i in ids]
    speed, accel, angle = [v.getSpeed(i) for i in ids], [v.getAcceleration(i) for i in ids], \
        [v.getAngle(i) for i in ids]
    get_state = t.trafficlight.getRedYellowGreenState
    tls_states = [get_state(i) for i in spec.tls_ids]
    hits = [Collision(c.collider, c.victim, c.type) for c in sim.getCollisions() if ego_id in (c.collider, c.victim)]
    arrived, teleporting = ego_id in sim.getArrivedIDList(), ego_id in sim.getStartingTeleportIDList()
    try:
        k = ids.index(ego_id)
    except ValueError:
        return TickState([], np.zeros((7, 0), dtype=np.float32), None, None, None, None, None, None, None, None, None,
                         None, tls_states, hits, arrived, teleporting)
    actor_ids, actors = _columns(spec, list(ids), k, pos, speed, accel, angle)
    near = near_features(pos[k][0], pos[k][1], angle[k], speed[k], actors[0], actors[1], actors[3], actors[6],
                         count=spec.nearest, scale_m=spec.near_scale_m, speed_scale_mps=spec.rel_speed_scale_mps)
    found = v.getLeader(ego_id, spec.leader_lookahead_m)
    leader = None
    if found and found[0]:
        gap = float(found[1]) + float(v.getMinGap(ego_id))
        if gap <= spec.leader_lookahead_m:
            leader = (found[0], gap, float(v.getSpeed(found[0])))
    ahead = v.getNextTLS(ego_id)
    next_tls = signal = None
    if ahead:
        next_tls = tuple(ahead[0])
        tl = t.trafficlight
        signal = (float(tl.getNextSwitch(next_tls[0])), int(tl.getPhase(next_tls[0])), float(sim.getTime()))
    return TickState(
        actor_ids, actors, near, tuple(pos[k]) + (speed[k], accel[k], angle[k]),
        leader, next_tls, signal, _junction_foe(v.getJunctionFoes(ego_id, spec.foe_lookahead_m), ids, speed),
        (v.getLaneID(ego_id), v.getRoadID(ego_id), int(v.getLaneIndex(ego_id))),
        float(v.getDrivingDistance(ego_id, spec.to_edge, spec.to_pos_m)), float(v.getDistance(ego_id)),
        float(v.getAllowedSpeed(ego_id)), tls_states, hits, arrived, teleporting)


def _columns(spec: CaptureSpec, ids: list[str], k: int, pos: list[tuple[float, float, float]], speed: list[float],
             accel: list[float], angle: list[float]) -> tuple[list[str], np.ndarray]:
    """The actor columns: float64 values rounded once to float32, the distance from float64 differences."""
    src = np.empty((6, len(ids)))  # zip(*) then row assignment: twice as fast as np.array() on tuples
    src[0], src[1], src[2] = zip(*pos)
    src[3], src[4], src[5] = speed, accel, angle
    block = np.empty((7, len(ids)), dtype=np.float32)
    block[:6] = src
    block[6] = np.hypot(src[0] - pos[k][0], src[1] - pos[k][1])
    actor_ids = ids[:k] + ids[k + 1:]
    block = np.concatenate((block[:, :k], block[:, k + 1:]), axis=1)  # all but the ego, rows contiguous
    if spec.radius_m is not None:
        keep = np.flatnonzero(block[6] <= spec.radius_m)
        block, actor_ids = block[:, keep], [actor_ids[i] for i in keep.tolist()]
    return actor_ids, block


def _junction_foe(foes: Sequence[Any], ids: Sequence[str], speeds: list[float]) -> Foe | None:
    if not foes:
        return None
    index = {vid: i for i, vid in enumerate(ids)}
    best: Foe | None = None
    best_t = math.inf
    for foe in foes:
        i = index.get(foe[0])
        v = max(speeds[i] if i is not None else 0.0, 0.5)
        t = float(foe[2]) / v
        if t < best_t:
            best, best_t = (float(foe[1]), t, bool(foe[7]), float(foe[3]), float(foe[4]) / v), t
    return best
