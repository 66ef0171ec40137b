"""The minor-turn foe features (``drivelog.ingest.sim.turnfoe``): live where SUMO's junction foes are blind."""

from __future__ import annotations

from drivelog.ingest.sim.scenarios import EGO_ID, get_scenario
from drivelog.ingest.sim.session import FOE_LOOKAHEAD_M, Session
from drivelog.ingest.sim.shaping import OBS_FIELDS
from drivelog.ingest.sim.turnfoe import NO_TURN, TURN_LOOKAHEAD_M

from .support import SHARED_NETWORKS

TURN = slice(OBS_FIELDS.index("turn_foe_time"), OBS_FIELDS.index("turn_distance") + 1)


def test_turn_foes_seen_on_a_permissive_left_where_junction_foes_are_not() -> None:
    """SUMO drives the ego of held-out urban episode 1,000,000,044 through permissive left turns (``g``) with
    oncoming traffic: while it approaches them, ``vehicle.getJunctionFoes`` reports nobody, but the conflict
    lanes hold vehicles and the turn features count them; on a priority link the features read "no turn"."""
    scenario = get_scenario("urban")
    foe_ticks = blind_ticks = priority_ticks = 0
    with Session(scenario, scenario.network(SHARED_NETWORKS)) as session:
        t = session._sim.t
        tick = session.begin_episode(0, 1000000044, controlled=False)
        while not tick.outcome:
            turn = tuple(tick.ego.obs[TURN])
            if EGO_ID in t.vehicle.getIDList() and not tick.ego.lane_id.startswith(":"):
                links = t.vehicle.getNextLinks(EGO_ID)
                left = t.lane.getLength(tick.ego.lane_id) - t.vehicle.getLanePosition(EGO_ID)
                if links and links[0][1]:
                    priority_ticks += 1
                    assert turn == NO_TURN
                elif links and left < TURN_LOOKAHEAD_M:  # to the waiting point: the via lane's end
                    wait = left + t.lane.getLength(links[0][4])
                    assert abs(turn[2] - min(wait, TURN_LOOKAHEAD_M) / TURN_LOOKAHEAD_M) < 1e-6, (turn, wait)
                    if turn[1] > 0:
                        foe_ticks += 1
                        assert turn[0] < 1.0
                        blind_ticks += not t.vehicle.getJunctionFoes(EGO_ID, FOE_LOOKAHEAD_M)
            tick = session.step(None)
    assert priority_ticks > 20, priority_ticks
    assert foe_ticks >= 20, (foe_ticks, blind_ticks)
    assert blind_ticks >= foe_ticks // 4, (blind_ticks, foe_ticks)  # why the features exist: 135 of 378


def test_compiled_and_python_turn_foes_agree_on_every_tick() -> None:
    """The compiled turn (ingest/_capture.cpp) and libsumo's Python getters give the same three features, bit for
    bit, on every tick of held-out urban episodes with permissive turns, queried on the same SUMO state."""
    from drivelog.ingest.sim.capture import compiled_module
    from drivelog.ingest.sim.turnfoe import CompiledTurnFoes, TurnFoes

    scenario = get_scenario("urban")
    turns = foes = 0
    with Session(scenario, scenario.network(SHARED_NETWORKS)) as session:
        t = session._sim.t
        module = compiled_module(t)
        assert module is not None, "drivelog.ingest._capture was not built (needs a C++ compiler at install)"
        compiled, python = CompiledTurnFoes(module), TurnFoes(t)
        for seed in (1000000044, 1000000007):
            tick = session.begin_episode(0, seed, controlled=False)
            while not tick.outcome:
                if EGO_ID in t.vehicle.getIDList():
                    lane = t.vehicle.getLaneID(EGO_ID)
                    a, b = compiled.observe(EGO_ID, lane), python.observe(EGO_ID, lane)
                    assert a == b and all(type(x) is float for x in a), (seed, tick.ego.step, a, b)
                    turns += a != NO_TURN
                    foes += a[1] > 0
                tick = session.step(None)
    assert turns > 100 and foes > 20, (turns, foes)
