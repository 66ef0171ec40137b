"""Each release's figures come from its per-episode CSVs: summary.json is what the CSVs say, and docs/results.md
quotes summary.json (success with its Wilson interval, per run and split, SUMO's beside it)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
RELEASES = ("ticks-r1", "guard-r2", "gentle-r3", "updates-r4", "logs-rule2", "logs-speedlc", "logs-r3")
DOCS = {"ticks-r1": "results.md", "guard-r2": "results.md", "gentle-r3": "results.md", "updates-r4": "results.md",
        "logs-rule2": "datasets.md",
        "logs-speedlc": "datasets.md", "logs-r3": "datasets.md"}
"""The doc that quotes each table set's figures."""


def _tables(release: str) -> object:
    spec = importlib.util.spec_from_file_location(f"tables_{release.replace('-', '_')}", RESULTS / release / "tables.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("release", RELEASES)
def test_the_summary_is_what_the_episode_csvs_say(release: str) -> None:
    tables = _tables(release)
    kept = json.loads((RESULTS / release / "summary.json").read_text())
    assert tables.summarize() == kept  # type: ignore[attr-defined]
    for key, e in kept["evaluations"].items():
        assert e["episodes"] == sum(e["outcomes"].values()), key
        assert 0.0 <= e["low"] <= e["success"] <= e["high"] <= 1.0, key


@pytest.mark.parametrize("release", RELEASES)
def test_results_md_quotes_every_evaluation_of_the_release(release: str) -> None:
    kept = json.loads((RESULTS / release / "summary.json").read_text())
    text = (ROOT / "docs" / DOCS[release]).read_text()
    for key, e in kept["evaluations"].items():
        quoted = f"{e['success']:.1%} [{e['low']:.1%}, {e['high']:.1%}]"
        assert quoted in " ".join(text.split()), f"docs/{DOCS[release]} does not quote {key}: {quoted}"


@pytest.mark.parametrize("release", ["guard-r2", "gentle-r3"])
def test_a_release_pairs_ppo_and_lfppo_on_the_same_episodes(release: str) -> None:
    kept = json.loads((RESULTS / release / "summary.json").read_text())
    assert kept["paired"] and kept["seeds"]
    for key, pair in kept["paired"].items():
        assert 0.0 <= pair["p_exact"] <= 1.0, key
        if pair["episodes"] is not None:  # per seed: the discordant episodes are some of the shared ones
            assert pair["ppo_only"] + pair["lfppo_only"] <= pair["episodes"], key
    for key, s in kept["seeds"].items():
        assert s["worst"] == min(s["seeds"].values()) and min(s["seeds"].values()) <= s["mean"], key


RELEASE_DIRS = {"r1": "ticks-r1", "r2": "guard-r2", "r3": "gentle-r3", "r4": "updates-r4"}


def test_the_shipped_policies_provenance_quotes_its_release() -> None:
    """Each release entry of a shipped policy (train/policies/*.json) carries the figures of its train run in that
    release's summary.json, val and test, SUMO's beside them: what bundle --release writes."""
    from drivelog.train.bundle import POLICIES, release_entry

    checked = 0
    for path in sorted(POLICIES.glob("*.json")):
        info = json.loads(path.read_text())
        for entry in info.get("releases", []):
            kept = json.loads((RESULTS / RELEASE_DIRS[entry["release"]] / "summary.json").read_text())
            want = release_entry(kept, info["train_run"], entry["release"], date=entry["date"])
            for split in ("val", "test"):
                got = {k: v for k, v in entry[split].items() if k != "eval_id"}
                assert got == {k: v for k, v in want[split].items() if k != "eval_id"}, (path.name, split)
            assert entry["chosen_on"] == "val" and entry["test_evaluations"] >= 1
            checked += 1
    assert checked >= 1
