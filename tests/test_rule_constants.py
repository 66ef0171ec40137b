"""The compiled tick rules take every named Python constant they use from Python at set-up
(``tickrules.RULE_CONSTANTS``): none is restated as a literal in ingest/_capture_rules.h."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from drivelog.ingest.sim import sumo, tickrules
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig
from drivelog.store import metrics

from .support import SHARED_NETWORKS

ROOT = Path(__file__).resolve().parents[1]


def _brakes(threshold_mps2: float, monkeypatch: pytest.MonkeyPatch, compiled: bool) -> list[bool]:
    """The emergency-brake flag of each tick of one short episode with the threshold at ``threshold_mps2``
    (the metric's constant, as the Python rules read it, and the compiled rules' set-up value)."""
    with monkeypatch.context() as m:
        m.setattr(metrics, "EMERGENCY_BRAKE_MPS2", threshold_mps2)
        m.setattr(tickrules, "RULE_CONSTANTS", {**tickrules.RULE_CONSTANTS, "emergency_brake_mps2": threshold_mps2})
        if not compiled:
            m.setattr(sumo, "_capture_module", lambda libsumo: None)
        sc = get_scenario("urban")
        with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=120)) as session:
            tick = session.begin_episode(0, 4, controlled=False)  # SUMO drives: the acceleration eases off
            if compiled:
                assert isinstance(session._ep.ticks, tickrules.CompiledTicks)  # type: ignore[union-attr]
            flags = [tick.ego.emergency_brake]
            for _ in range(119):
                tick = session.step(None)
                flags.append(tick.ego.emergency_brake)
                if tick.done:
                    break
    return flags


def test_the_compiled_brake_edge_follows_the_python_constant(monkeypatch: pytest.MonkeyPatch) -> None:
    """A threshold of +1 m/s² (an edge wherever the acceleration falls through 1 m/s²): both paths flag the same
    ticks, not those of the metric's -4 m/s² (the compiled rules read the value handed to them, not a literal)."""
    compiled = _brakes(1.0, monkeypatch, compiled=True)
    assert compiled == _brakes(1.0, monkeypatch, compiled=False)
    assert any(compiled) and compiled != _brakes(metrics.EMERGENCY_BRAKE_MPS2, monkeypatch, compiled=True)


def test_the_rules_refuse_a_missing_or_unknown_constant() -> None:
    module = pytest.importorskip("drivelog.ingest._capture")
    from drivelog.ingest.sim.shaping import RewardConfig

    config = tickrules.RuleConfig(stall_ticks=10, idle_ticks=10, max_steps=10, clear_tls_m=40.0,
                                  clear_leader_m=15.0, tick_s=0.05, lane_counts={}, programs={},
                                  reward=RewardConfig())
    assert tickrules.compiled_rules(module, config) is not None
    for constants in ({k: v for k, v in tickrules.RULE_CONSTANTS.items() if k != "emergency_brake_mps2"},
                      {**tickrules.RULE_CONSTANTS, "unknown_m": 1.0}):
        with pytest.raises(KeyError):
            module.rules_new(10, 10, 10, 40.0, 15.0, 0.05, {}, {}, {}, False, [], constants)


def test_no_literal_in_the_compiled_rules_is_a_named_python_constant() -> None:
    """Each value of :data:`tickrules.RULE_CONSTANTS` appears in
    ingest/_capture_rules.h only by name: a literal such as ``-4.0`` or ``100.0`` there would be a second source."""
    source = re.sub(r"//[^\n]*", "", (ROOT / "ingest" / "_capture_rules.h").read_text())
    literals = {float(x) for x in re.findall(r"(?<![\w.])-?\d+\.\d+(?:e-?\d+)?", source)}
    # 3.0 (the reach floor, the lane-index scale), 2.0 (v²/2d, the bounds' scaling), 1.0 (IDM's free term, a
    # progress share's cap, one metre before the line) and 0.5 (a distance floor, as in shaping's max(d, 0.5)) are
    # arithmetic there that happens to equal MAX_ACCEL, SPEED_GAIN, IDM_GAP_M, GENTLE_GAIN and GENTLE_SETTLE,
    # which the rules read by name
    arithmetic = ("max_accel", "speed_gain", "idm_gap_m", "gentle_gain", "gentle_settle")
    named = {k: v for k, v in tickrules.RULE_CONSTANTS.items() if k not in arithmetic}
    clash = sorted(k for k, v in named.items() if v in literals)
    assert not clash and all(map(math.isfinite, named.values())), f"restated in _capture_rules.h: {clash}"
