"""drivelog.train.evaluation: how good a policy is, on episodes it never trained on.

:mod:`.evaluate` (``drivelog eval``: a checkpoint or a built-in driver on held-out seeds, rows with 95%
intervals), :mod:`.resim` (a recorded run re-driven by a checkpoint, side by side), :mod:`.curve` (the
learning curve's held-out points), :mod:`.stats` (the intervals and tests). Comparisons and the paper's
protocol stand on it in :mod:`drivelog.train.research`. Public names are imported lazily (PEP 562)::

    from drivelog.train.evaluation import EvalConfig, evaluate
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "EvalConfig": "evaluate", "EvalResult": "evaluate", "evaluate": "evaluate", "summarize": "evaluate",
    "resimulate": "resim",
    "Interval": "stats", "wilson": "stats", "mean_ci": "stats", "bootstrap_ci": "stats",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
