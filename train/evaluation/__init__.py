"""drivelog.train.evaluation: how good a policy is, on episodes it never trained on.

:mod:`.evaluate` (``drivelog eval``: a checkpoint or a built-in driver on held-out seeds, rows with 95%
intervals), :mod:`.resim` (a recorded run re-driven by a checkpoint, side by side), :mod:`.stats` (the
intervals and tests), :mod:`.compare` (``drivelog compare``: train every arm, evaluate, report;
:mod:`.compare_config` what a comparison is, :mod:`.sweep` its learning-rate sweep), :mod:`.report` and
:mod:`.report_figures` (its report), :mod:`.protocol` (the paper's protocol: :mod:`.protocol_config`,
reported by :mod:`.paper_report` and :mod:`.paper_summary`). Public names are imported lazily (PEP 562)::

    from drivelog.train.evaluation import EvalConfig, evaluate
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "EvalConfig": "evaluate", "EvalResult": "evaluate", "evaluate": "evaluate", "summarize": "evaluate",
    "resimulate": "resim",
    "Interval": "stats", "wilson": "stats", "mean_ci": "stats", "bootstrap_ci": "stats",
    "CompareConfig": "compare_config",
    "CompareResult": "compare", "run_compare": "compare",
    "choose_lr": "sweep",
    "write_report": "report",
    "ProtocolConfig": "protocol_config",
    "run_protocol": "protocol",
    "write_paper_report": "paper_report",
    "write_summary": "paper_summary",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
