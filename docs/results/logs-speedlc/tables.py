"""The tables of issue 31's measurement in the ``speed`` actions with SUMO's lane changes (``bench/offline.py
--task speed-sumolanes`` in one fresh home), from the home or from the CSVs beside this file.

    python docs/results/logs-speedlc/tables.py --home /work/exp/b33   # export the CSVs and summary.json
    python docs/results/logs-speedlc/tables.py                        # recompute summary.json from the CSVs

The shared columns and figures are ``docs/results/release.py``'s: the 200 ``val`` episodes of SUMO's driver, the
trivial baseline ``action:speed/v100``, BC, the two CQL mixes and the from-scratch PPO run's final checkpoint,
and the curves of PPO from scratch and from the clone. tests/test_results.py recomputes summary.json from the
CSVs; docs/datasets.md quotes it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

RUNS = ("ppo-scratch-speedlc-s1", "bc2ppo-speedlc-s1")
EVAL_IDS = ("sumo-val-n200", "trivial-speedlc-val-n200", "bc2-speedlc-s1-val-n200", "cql-mixr2-speedlc-s1-val-n200",
            "cql-mixall2-speedlc-s1-val-n200", "bc2-speedlc-s1-curve-n50", "ppo-scratch-speedlc-s1-val-n200")


def summarize() -> dict[str, Any]:
    """summary.json's content, from the CSVs beside this file."""
    return release.summarize(HERE, RUNS)


if __name__ == "__main__":
    release.main(__doc__, HERE, RUNS, EVAL_IDS)
