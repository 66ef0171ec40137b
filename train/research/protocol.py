"""The paper's protocol as a comparison: ``drivelog compare --protocol paper``.

:class:`~drivelog.train.research.protocol_config.ProtocolConfig` is the paper's budget (10 runs x 100 episodes
of at most 2,000 steps, urban and suburban); it becomes one
:class:`~drivelog.train.research.compare_config.CompareConfig` per scenario, so training, seeds, held-out
episodes and resumption are compare's own. SUMO's driver drives the same held-out episodes
(:func:`run_reference`) as every table's reference (:mod:`drivelog.train.research.paper_report`). The protocol
in full: docs/compare.md ("The paper's protocol")."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from drivelog.store.home import Home
from drivelog.train.evaluation.evaluate import EvalConfig, evaluate, read_rows
from drivelog.train.research.compare import CompareResult, run_compare
from drivelog.train.research.compare_config import CompareConfig
from drivelog.train.research.protocol_config import REFERENCE, ProtocolConfig, reference_eval_id

Progress = Callable[[str], None]


def run_reference(home: Home, config: CompareConfig, *, index: bool = False,
                  progress: Progress = lambda line: None) -> bool:
    """Drive the held-out episodes with SUMO's driver unless its rows exist; True when it drove them."""
    eval_id = reference_eval_id(config)
    if read_rows(home, eval_id):
        return False
    result = evaluate(home, EvalConfig(driver=REFERENCE, scenario=config.scenario, episodes=config.episodes,
                                       seed_base=config.seed_base, session=config.eval_session,
                                       eval_id=eval_id, group=f"{config.label}/{REFERENCE}"), index=index)
    progress(f"evaluated SUMO's driver: success {result.summary.success.fmt(pct=True)} (Wilson 95%) on {config.episodes} "
             f"held-out {config.scenario} episodes in {result.wall_s:.0f} s")
    return True


@dataclass
class ProtocolResult:
    """One scenario of the protocol: compare's result, whether the reference was driven, the report."""

    scenario: str
    compare: CompareResult
    reference_driven: bool
    report: Path | None = None


@dataclass
class ProtocolRun:
    """Every scenario's result, the cross-scenario summary (two or more scenarios) and the wall time (s)."""

    results: list[ProtocolResult] = field(default_factory=list)
    summary: Path | None = None
    wall_s: float = 0.0


def run_protocol(home: Home, protocol: ProtocolConfig, *, index: bool = False,
                 progress: Progress = lambda line: None, report: bool = True) -> ProtocolRun:
    """Every scenario in turn: SUMO's driver on the held-out episodes, then compare's runs, then the report."""
    from drivelog.train.research.paper_report import write_paper_report

    started = time.perf_counter()
    home.ensure_writable()
    out = ProtocolRun()
    for scenario in protocol.scenarios:
        config = protocol.compare_config(scenario)
        progress(f"protocol paper, {scenario}: {config.label}")
        driven = run_reference(home, config, index=index, progress=progress)
        result = run_compare(home, config, index=index, progress=progress, report=False)
        path = (write_paper_report(home, protocol, config, tuned_lr=result.tuned_lr, compare_wall_s=result.wall_s)
                if report else None)
        out.results.append(ProtocolResult(scenario, result, driven, path))
    if report:
        from drivelog.train.research.paper_summary import write_summary

        out.summary = write_summary(home, protocol)
    out.wall_s = time.perf_counter() - started
    return out
