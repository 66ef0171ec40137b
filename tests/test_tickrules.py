"""The compiled tick rules (ingest/_capture_rules.h) against their Python twin, on every tick of real episodes.

The session's raw ticks come from the compiled path (step, capture and rules in one call); on the same
simulation, each tick's state read through libsumo's Python getters goes through ``PythonRules``; the ruled
values and the state the next action is computed from must be equal bit for bit. Whole recordings through the
Python fallback are compared byte for byte in tests/test_capture.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivelog.errors import SimulationError
from drivelog.ingest.sim import capture
from drivelog.ingest.sim.scenarios import EGO_ID, get_scenario
from drivelog.ingest.sim.session import RawTick, Session, SessionConfig
from drivelog.ingest.sim.shaping import NO_FOE, observe, reward_preset
from drivelog.ingest.sim.tickrules import OUTCOMES, CompiledTicks, PythonRules, signal_change_s
from drivelog.ingest.sim.turnfoe import TurnFoes
from drivelog.store import metrics
from drivelog.store.codec import Ego

from .support import SHARED_NETWORKS
from .test_capture import same, spec_of


def ruled_of(raw: RawTick, drive: object) -> tuple[object, ...]:
    """The RawTick's fields that the rules produce, in RULED_FIELDS order (foe None for none), with ``drive``,
    the compiled tuple's own (the session keeps it only in the compiled rules, which apply the next action)."""
    return (raw.actor_ids, len(raw.actor_ids), raw.near, raw.ego_state, raw.leader, raw.next_tls, raw.lane,
            raw.remaining_m, raw.distance_m, raw.speed_limit_mps, raw.tls_states, raw.hits, raw.red_light,
            OUTCOMES.index(raw.outcome), raw.idle_free, raw.signal_change_s, None if raw.foe == NO_FOE else raw.foe,
            drive, None, None, raw.record)


def python_obs(session: Session, raw: RawTick, turns: TurnFoes) -> list[float]:
    """``shaping.observe`` of the raw tick as ``Session.assemble`` builds the ego record (TTC before a
    collision sets it to 0), with the Python minor-turn features."""
    x, y, z, speed, accel, angle = raw.ego_state  # type: ignore[misc]
    remaining, total = raw.remaining_m, raw.ep.progress_over_m
    ego = Ego(episode=0, step=raw.step, sim_time_ns=0, x_m=x, y_m=y, z_m=z, heading_deg=angle, speed_mps=speed,
              accel_mps2=accel, lane_index=raw.lane[1],
              route_progress=min(1.0, max(0.0, 1.0 - remaining / total)) if math.isfinite(remaining) else 0.0,
              route_remaining_m=remaining, leader_gap_m=raw.leader[1], leader_speed_mps=raw.leader[2],
              ttc_s=metrics.ttc_s(raw.leader[1], speed, raw.leader[2]), tls_state=raw.next_tls[0],
              tls_distance_m=raw.next_tls[1], speed_limit_mps=raw.speed_limit_mps)
    a = raw.actors
    return observe(ego, raw.lane[2], session.roadnet.bounds, a[0], a[1], a[3], a[6], signal_change_s=raw.signal_change_s,
                   foe=raw.foe, turn=turns.observe(EGO_ID, raw.lane[0]), near=raw.near)


@pytest.mark.parametrize(("scenario", "action_set", "controlled", "seed", "assist", "guard"), [
    ("urban", "skills", True, 3, 0.0, "none"), ("urban", "skills", True, 4, 0.0, "sumo"),
    ("urban", "accel", True, 5, 0.0, "sumo"), ("urban", "skills", False, 8, 0.0, "sumo"),
    ("suburban", "speed", True, 2, 0.0, "none"), ("urban", "skills", True, 11, 1.0, "none")])
def test_compiled_and_python_rules_agree_on_every_tick(scenario: str, action_set: str, controlled: bool, seed: int,
                                                      assist: float, guard: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    drives: list[object] = []  # each compiled tick's drive values, as CompiledTicks receives them
    out = CompiledTicks._out

    def recording(self: CompiledTicks, r: tuple[object, ...]) -> object:
        drives.append(r[17])
        return out(self, r)  # type: ignore[arg-type]

    monkeypatch.setattr(CompiledTicks, "_out", recording)
    sc = get_scenario(scenario)
    reward = reward_preset("signal" if assist else "progress")  # red_approach on yellow lights, and without
    config = SessionConfig(max_steps=500, action_set=action_set, assist=assist, idle_ticks=60, stall_ticks=120,
                           reward=reward, guard=guard)
    rng = np.random.default_rng(seed)
    seen = {"tls": 0, "countdown": 0, "leader": 0, "stopped": 0, "idle_free": 0, "foe": 0, "observed": 0,
            "rewarded": 0, "jerk": 0}
    outcomes = set()
    with Session(sc, sc.network(SHARED_NETWORKS), config) as session:
        for episode in range(2):
            raw = session.begin_episode_raw(episode, seed + 100 * episode, controlled=controlled)
            ep = raw.ep
            assert isinstance(ep.ticks, CompiledTicks), "drivelog.ingest._capture was not built"
            spec, t = spec_of(session), session._sim.t
            rules = PythonRules(session._rule_config(ep.tls_ids), spec.tls_ids, t.trafficlight.getRedYellowGreenState,
                                ep.progress_over_m)
            turns = TurnFoes(t)
            arrived: bool | None = False
            observe = True
            while True:
                state = capture.capture_python(t, spec)
                where = f"episode {episode} tick {raw.step}"
                same(rules.apply(state, raw.step, arrived), ruled_of(raw, drives[-1]), where)
                assert (raw.obs is not None) == (raw.ego_state is not None and (observe or raw.outcome is not None))
                if raw.obs is not None:  # the compiled observation is shaping.observe's, bit for bit
                    same(raw.obs, python_obs(session, raw, turns), f"{where} obs")
                    seen["observed"] += 1
                seen["tls"] += raw.next_tls[0] != ""
                seen["countdown"] += 0 < raw.signal_change_s < 60
                seen["leader"] += raw.leader[0] != ""
                seen["stopped"] += raw.ego_state is not None and raw.ego_state[3] < 0.1
                seen["idle_free"] += raw.idle_free
                seen["foe"] += raw.foe != NO_FOE
                assert raw.record is not None
                seen["rewarded"] += raw.record[4] != 0.0 and raw.record[5] is not None
                seen["jerk"] += raw.record[0] != 0.0
                session.assemble(raw, observe=observe)
                if raw.outcome is not None:
                    outcomes.add(raw.outcome)
                    break
                arrived, observe = None, bool(rng.integers(2))
                raw = session.step_raw(int(rng.integers(8)) if controlled else None, observe=observe)
    assert seen["tls"] > 20 and seen["countdown"] > 20 and seen["leader"] > 10 and seen["stopped"] > 0, seen
    assert seen["observed"] > 100 and seen["rewarded"] > 100 and seen["jerk"] > 10, seen
    assert outcomes, "every episode ended"


def test_the_rules_end_episodes_as_the_session_says() -> None:
    """A stall limit of 1 tick: the first tick the ego stands still ends the episode as stalled, on both paths
    (the parity test above sees the same rule; this pins the outcome code's meaning)."""
    sc = get_scenario("urban")
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=300, stall_ticks=1)) as session:
        raw = session.begin_episode_raw(0, 4, controlled=True)
        while raw.outcome is None:
            raw = session.step_raw(0)  # "stop"
        assert raw.outcome == "stalled" and raw.ego_state is not None and raw.ego_state[3] < 0.1


def test_an_ego_that_left_repeats_its_last_record_on_both_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ego removed mid-episode: the last tick (no ego) repeats the last record, stalled, with the same
    reward, terms and metrics from the compiled rules as from PythonRules."""
    from drivelog.ingest.sim import sumo
    from drivelog.store import codec

    def episode() -> tuple[list[object], bytes, dict[str, float]]:
        sc = get_scenario("urban")
        with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=300)) as session:
            raw = session.begin_episode_raw(0, 4, controlled=True)
            records = [raw.record]
            for step in range(40):
                session.assemble(raw)
                if step == 39:
                    session._sim.t.vehicle.remove(EGO_ID)  # gone at once: no action for it on this step
                raw = session.step_raw(7 if step < 39 else None)  # full speed
                records.append(raw.record)
            assert raw.ego_state is None and raw.outcome == "stalled"
            tick = session.assemble(raw)
            assert tick.metrics is not None and tick.reward_terms is not None
            return records, codec.encode(tick.ego), tick.reward_terms

    compiled = episode()
    monkeypatch.setattr(sumo, "_capture_module", lambda libsumo: None)
    python = episode()
    same(compiled[0], python[0], "records")
    assert compiled[1:] == python[1:]
    last, before = compiled[0][-1], compiled[0][-2]
    assert isinstance(last, tuple) and isinstance(before, tuple)
    assert last[:3] == before[:3] and last[6][0] == before[6][0] and last[3] is False  # jerk, progress, ttc, accel


def test_signal_countdown_over_a_fixed_program() -> None:
    phases = [(30.0, "GGrr"), (4.0, "yyrr"), (30.0, "rrGG"), (4.0, "rryy")]
    assert signal_change_s(phases, 0, "G", 12.5, 0) == 12.5  # green until its phase ends
    assert signal_change_s(phases, 2, "r", 12.5, 0) == 12.5 + 4.0  # red through the next (yellow) phase too
    assert signal_change_s(phases, 2, "r", -1.0, 0) == 4.0  # a switch already due counts from 0
    assert signal_change_s(phases, 0, "r", 30.0, 2) == 30.0 + 4.0  # wraps around the program
    assert signal_change_s([(90.0, "rr"), (90.0, "rr")], 0, "r", 10.0, 0) == 60.0  # capped at 60 s
    assert signal_change_s([], 0, "r", 7.0, 0) == 7.0
    assert math.isnan(signal_change_s(phases, 0, "G", math.nan, 0))  # max(nan, 0.0) keeps NaN, as C++ does


def test_a_failed_step_is_a_simulation_error() -> None:
    sc = get_scenario("urban")
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=50)) as session:
        raw = session.begin_episode_raw(0, 1, controlled=False)
        ticks = raw.ep.ticks
        assert ticks is not None
        session._sim.t.close()  # libsumo's simulation gone under the session: its C++ step throws
        session._sim._open = False
        with pytest.raises(SimulationError, match="SUMO"):
            ticks.advance(1)
