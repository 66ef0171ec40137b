"""Release r1's figures come from its per-episode CSVs: summary.json is what the CSVs say, and docs/results.md
quotes summary.json (success with its Wilson interval, per run and split, SUMO's beside it)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "docs" / "results" / "ticks-r1"


def _tables() -> object:
    spec = importlib.util.spec_from_file_location("r1_tables", HERE / "tables.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_summary_is_what_the_episode_csvs_say() -> None:
    tables = _tables()
    kept = json.loads((HERE / "summary.json").read_text())
    assert tables.summarize() == kept  # type: ignore[attr-defined]
    for key, e in kept["evaluations"].items():
        assert e["episodes"] == sum(e["outcomes"].values()), key
        assert 0.0 <= e["low"] <= e["success"] <= e["high"] <= 1.0, key


def test_results_md_quotes_every_evaluation_of_the_release() -> None:
    kept = json.loads((HERE / "summary.json").read_text())
    text = (ROOT / "docs" / "results.md").read_text()
    for key, e in kept["evaluations"].items():
        quoted = f"{e['success']:.1%} [{e['low']:.1%}, {e['high']:.1%}]"
        assert quoted in text, f"docs/results.md does not quote {key}: {quoted}"
