"""Both scenarios of ``compare --protocol paper`` at once: ``<home>/reports/<name>/summary.md`` and ``summary.csv``.

The scenarios are the tasks of Agarwal et al. (NeurIPS 2021): each arm's interquartile mean of the runs' held-out
success over both, with a bootstrap stratified by scenario, and P(A > B) averaged over the scenarios with its
stratified interval (:mod:`drivelog.train.evaluation.stats`). Table 1's setting only (the one every scenario
has).
"""

from __future__ import annotations

import math
from pathlib import Path

from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.evaluation.stats import improvement_ci, iqm_ci
from drivelog.train.research.compare_config import TABLE1_LR
from drivelog.train.research.paper_report import PAIRS, Row, gather, table_row, write_csv
from drivelog.train.research.protocol_config import ProtocolConfig


def summary_rows(home: Home, protocol: ProtocolConfig) -> list[Row]:
    with open_store(home) as store:
        data = [gather(store, protocol.compare_config(s), TABLE1_LR) for s in protocol.scenarios]
    rows = [table_row("summary", "success_iqm", arm, iqm_ci([d.per_run(arm, "success") for d in data]), "all")
            for arm in protocol.algos]
    for a, b in PAIRS:
        if a in protocol.algos and b in protocol.algos:
            iv = improvement_ci([d.per_run(a, "success") for d in data], [d.per_run(b, "success") for d in data])
            rows.append(table_row("summary", "probability_of_improvement", f"{a}-{b}", iv, "all"))
    return rows


def _fmt(r: Row) -> str:
    if math.isnan(r["value"]):
        return "–"
    return f"{r['value']:.2f}" + ("" if math.isnan(r["low"]) else f" [{r['low']:.2f}, {r['high']:.2f}]")


def write_summary(home: Home, protocol: ProtocolConfig) -> Path | None:
    """Write the summary over every scenario of ``protocol`` (None for a single scenario)."""
    if len(protocol.scenarios) < 2:
        return None
    rows = summary_rows(home, protocol)
    out = home.reports / protocol.name
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "summary.csv", rows)
    names = ", ".join(protocol.label(s) for s in protocol.scenarios)
    lines = [f"# The paper's protocol over {', '.join(protocol.scenarios)} (setting `table1`)", "",
             *protocol.budget_lines(), f"- Per-scenario reports: {names}", "",
             "Each run is scored by its held-out success; scenarios are the strata of every bootstrap (95%).", "",
             ("| arm or pair | IQM of run success over scenarios (95% stratified bootstrap) | P(A > B) over scenarios "
              "(95% stratified bootstrap) |"), "| --- | --- | --- |"]
    for r in rows:
        iqm_cell, poi_cell = (_fmt(r), "–") if r["metric"] == "success_iqm" else ("–", _fmt(r))
        lines.append(f"| {r['arm']} | {iqm_cell} | {poi_cell} |")
    path = out / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path
