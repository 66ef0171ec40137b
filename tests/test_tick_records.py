"""The compiled capture and rules return the named records of ``drivelog.ingest.sim.tick_records``, the same
classes as their Python twins, and refuse to load when the C++ and a class's fields disagree."""

from __future__ import annotations

import subprocess
import sys

import pytest

from drivelog.ingest.sim import sumo
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig
from drivelog.ingest.sim.tick_records import Record, RuledTick, Series
from drivelog.ingest.sim.tickrules import CompiledTicks, PythonTicks

from .support import SHARED_NETWORKS


def _ruled(monkeypatch: pytest.MonkeyPatch, compiled: bool) -> list[RuledTick]:
    """The ruled ticks of a short episode, as the session's ticks return them."""
    seen: list[RuledTick] = []
    for cls in (CompiledTicks, PythonTicks):
        for name in ("first", "advance"):
            method = getattr(cls, name)

            def keep(self: object, *args: object, _method: object = method) -> object:
                out = _method(self, *args)  # type: ignore[operator]
                seen.append(out[0])
                return out

            monkeypatch.setattr(cls, name, keep)
    if not compiled:
        monkeypatch.setattr(sumo, "_capture_module", lambda libsumo: None)
    sc = get_scenario("urban")
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=30)) as session:
        raw = session.begin_episode_raw(0, 3, controlled=True)
        assert isinstance(raw.ep.ticks, CompiledTicks if compiled else PythonTicks)
        while raw.outcome is None:
            raw = session.step_raw(7)
    return seen


@pytest.mark.parametrize("compiled", [True, False])
def test_both_paths_return_the_named_records(compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    ticks = _ruled(monkeypatch, compiled)
    assert len(ticks) == 30
    for r in ticks:
        assert type(r) is RuledTick and type(r.record) is Record and type(r.record.series) is Series
        assert r.record.reward == r.record.series.reward and r.actor_count == len(r.actor_ids)
    assert ticks[-1].outcome != 0 and ticks[-1].record is not None and ticks[-1].record.terms is not None


@pytest.mark.parametrize(("cls", "renamed"), [("Record", "reward"), ("RuledTick", "outcome"),
                                              ("CapturedTick", "hits"), ("Series", "ttc")])
def test_the_extension_refuses_records_it_does_not_fill(cls: str, renamed: str) -> None:
    """A field renamed in tick_records fails the extension's import with that field's name (no values
    silently shifted into other fields); the fallback then takes over (``compiled_module`` returns None)."""
    pytest.importorskip("drivelog.ingest._capture")
    script = f"""
import collections, sys
import drivelog.ingest.sim.tick_records as t
old = getattr(t, {cls!r})
fields = [f + "_x" if f == {renamed!r} else f for f in old._fields]
setattr(t, {cls!r}, collections.namedtuple({cls!r}, fields))
try:
    import drivelog.ingest._capture
except ImportError as exc:
    print(exc)
    sys.exit(3)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stdout + done.stderr
    assert f"{cls} has no field {renamed}" in done.stdout, done.stdout
