"""The tables of release r2 (the guarded skills, 1M-tick recipe) from a data home, or from the CSVs beside this file.

    python docs/results/guard-r2/tables.py --home /work/exp/home    # export the CSVs and summary.json
    python docs/results/guard-r2/tables.py                          # recompute summary.json from the CSVs

The shared columns and figures are ``docs/results/release.py``'s. On top of them, per learner (``g-ppo``,
``g-lfppo``) and split: every seed's success, their mean, worst and IQM (``scipy.stats.trim_mean`` at 25%), the
distance of each from SUMO's success on the same episodes; and PPO against LFPPO paired by seed and episode (the
episodes only one of the two completes, and the exact McNemar test on them, ``scipy.stats.binomtest``).
tests/test_results.py recomputes summary.json from the CSVs.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

SWEEP = release.Sweep(HERE, ("g-ppo", "g-lfppo"))
summarize = SWEEP.summarize
"""summary.json's content, from the CSVs beside this file."""

if __name__ == "__main__":
    SWEEP.main(__doc__)
