"""The vehicles the ego must yield to on a minor turn (a permissive left on ``g``, an unsignalised minor road).

SUMO's ``vehicle.getJunctionFoes`` reports a foe only through the foe internal lane's exit link's approach
registry, and on this network it is blind exactly where the ego must yield: on the 11,534 ticks of run lf1's
100 held-out episodes that approached a permissive ``g`` link it reported no foe at all, while the lanes
crossing the turn held vehicles, and 6 of that run's 7 collisions were on such turns (docs/results.md). This
module reads the conflict from the network instead: the internal lanes of the ego's next minor turn (the
link's via lane and the lanes it continues into), their foe lanes (``lane.getInternalFoes``), and the vehicles
on those foe lanes or approaching them on the lanes that feed them through a link that is not red.

Two interchangeable paths give the same features, bit for bit (tests/test_turnfoe.py): :class:`TurnFoes`
through libsumo's Python wrapper, and :class:`CompiledTurnFoes` through ``drivelog.ingest._capture.turn``
(ingest/_capture.cpp: the same getters and caches in C++, one call with the GIL released).
"""

from __future__ import annotations

from typing import Any

TURN_LOOKAHEAD_M = 60.0
"""How far before its junction (m) the ego's next minor link is looked at, and how far upstream of the
conflict a foe is looked for."""
TURN_TIME_CAP_S = 10.0
"""``turn_foe_time`` is min(s, this) / this."""
TURN_FOES_CAP = 3
"""``turn_foes`` is min(count, this) / this."""
NO_TURN: tuple[float, float, float] = (1.0, 0.0, 1.0)
"""The observation's (``turn_foe_time``, ``turn_foes``, ``turn_distance``) with no minor turn ahead."""
_RED = frozenset("rR")


class TurnFoes:
    """Per-network cache of the minor turns' conflict lanes; :meth:`observe` gives one tick's features."""

    def __init__(self, traci: Any) -> None:
        self._t = traci
        self._feeder: dict[str, str] | None = None  # internal lane -> the normal lane whose link enters it
        self._foes: dict[str, tuple[str, ...]] = {}
        self._lengths: dict[str, float] = {}

    def _length(self, lane_id: str) -> float:
        length = self._lengths.get(lane_id)
        if length is None:
            length = self._lengths[lane_id] = float(self._t.lane.getLength(lane_id))
        return length

    def _feeders(self) -> dict[str, str]:
        if self._feeder is None:
            lane = self._t.lane
            self._feeder = {link[4]: lane_id for lane_id in lane.getIDList() if not lane_id.startswith(":")
                            for link in lane.getLinks(lane_id) if link[4]}
        return self._feeder

    def _conflicts(self, via: str) -> tuple[str, ...]:
        """The foe lanes of the turn entered through internal lane ``via`` and the internal lanes after it."""
        foes = self._foes.get(via)
        if foes is None:
            lane = self._t.lane
            chain, nxt = [via], via
            while True:
                after = [link[4] for link in lane.getLinks(nxt) if link[4]]
                if not after or after[0] in chain:
                    break
                nxt = after[0]
                chain.append(nxt)
            found = {f for c in chain for f in lane.getInternalFoes(c)} - set(chain)
            foes = self._foes[via] = tuple(sorted(found))
        return foes

    def observe(self, ego_id: str, lane_id: str) -> tuple[float, float, float]:
        """(``turn_foe_time``, ``turn_foes``, ``turn_distance``): the soonest foe's time to the turn's conflict
        lanes (its distance to its lane's end over max(its speed, 0.5 m/s); 0 for one already on them), the
        number of foes within :data:`TURN_TIME_CAP_S`, and the ego's distance to the turn's waiting point (the
        end of its first internal lane), each normalised; :data:`NO_TURN` when the ego's next link (or, inside
        a junction, its lane's exit link) has priority or is more than :data:`TURN_LOOKAHEAD_M` away."""
        t = self._t
        v, lane = t.vehicle, t.lane
        left = self._length(lane_id) - v.getLanePosition(ego_id)
        if left > TURN_LOOKAHEAD_M:
            return NO_TURN
        if lane_id.startswith(":"):
            exits = lane.getLinks(lane_id)
            if not exits or exits[0][1]:
                return NO_TURN
            via, wait = lane_id, left
        else:
            links = v.getNextLinks(ego_id)
            if not links or links[0][1] or not links[0][4]:
                return NO_TURN
            via = links[0][4]
            wait = left + self._length(via)
        soonest, count = TURN_TIME_CAP_S, 0
        feeder = self._feeders()
        for foe_lane in self._conflicts(via):
            inside = len(lane.getLastStepVehicleIDs(foe_lane))
            if inside:
                soonest, count = 0.0, count + inside
            source = feeder.get(foe_lane)
            if source is None or any(link[4] == foe_lane and link[5] in _RED for link in lane.getLinks(source)):
                continue
            length = self._length(source)
            for vid in lane.getLastStepVehicleIDs(source):
                d = length - v.getLanePosition(vid)
                time_s = d / max(v.getSpeed(vid), 0.5)
                if d <= TURN_LOOKAHEAD_M and time_s < TURN_TIME_CAP_S:
                    soonest, count = min(soonest, time_s), count + 1
        return (soonest / TURN_TIME_CAP_S, min(count, TURN_FOES_CAP) / TURN_FOES_CAP,
                min(max(wait, 0.0), TURN_LOOKAHEAD_M) / TURN_LOOKAHEAD_M)


class CompiledTurnFoes:
    """:meth:`TurnFoes.observe` in one call of ``module.turn`` (the bound ``drivelog.ingest._capture``), with
    the per-network caches held by the extension."""

    def __init__(self, module: Any) -> None:
        self._m = module
        self.handle = module.turn_new(TURN_LOOKAHEAD_M, TURN_TIME_CAP_S, TURN_FOES_CAP)

    def observe(self, ego_id: str, lane_id: str) -> tuple[float, float, float]:
        """As :meth:`TurnFoes.observe`; a libsumo error is a RuntimeError."""
        found: tuple[float, float, float] | None = self._m.turn(self.handle, ego_id, lane_id)
        return NO_TURN if found is None else found
