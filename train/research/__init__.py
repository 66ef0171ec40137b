"""drivelog.train.research: comparisons of learners and the paper's protocol, with their reports.

:mod:`.compare` (``drivelog compare``: train every arm, evaluate, report; :mod:`.compare_config` what a
comparison is, :mod:`.sweep` its learning-rate sweep), :mod:`.report` and :mod:`.report_figures` (its
report), :mod:`.protocol` (``drivelog compare --protocol``: :mod:`.protocol_config`, reported by
:mod:`.paper_report` and :mod:`.paper_summary`). The roof of ``train``: it trains with
:mod:`drivelog.train.trainer` and evaluates with :mod:`drivelog.train.evaluation`; only the CLI imports it.
Public names are imported lazily (PEP 562)::

    from drivelog.train.research import CompareConfig, run_compare
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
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
