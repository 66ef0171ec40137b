"""The tables of issue 31's measurement in release r3's task (``gentle`` actions, SUMO's lane changes, the
``smooth`` reward: ``bench/offline.py --task r3`` in one fresh home), from the home or from the CSVs beside this
file.

    python docs/results/logs-r3/tables.py --home /work/exp/off3/home   # export the CSVs and summary.json
    python docs/results/logs-r3/tables.py                              # recompute summary.json from the CSVs

The shared columns and figures are ``docs/results/release.py``'s: on the 200 ``val`` episodes SUMO's driver, the
trivial baseline ``action:gentle/v100``, BC and the two CQL mixes; the clone on the curve's 50 episodes before
any PPO update; and the curves of PPO from scratch and from the clone. tests/test_results.py recomputes
summary.json from the CSVs; docs/datasets.md quotes it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

RUNS = ("ppo-scratch-r3-s1", "bc2ppo-r3-s1")
EVAL_IDS = ("sumo-val-n200", "trivial-r3-val-n200", "bc2-r3-s1-val-n200", "cql-mixr2-r3-s1-val-n200",
            "cql-mixall2-r3-s1-val-n200", "bc2-r3-s1-curve-n50")


def summarize() -> dict[str, Any]:
    """summary.json's content, from the CSVs beside this file."""
    return release.summarize(HERE, RUNS)


if __name__ == "__main__":
    release.main(__doc__, HERE, RUNS, EVAL_IDS)
