"""The tables of release r4 (release r3's task and recipe with four episodes an update instead of sixteen) from a
data home, or from the CSVs beside this file.

    python docs/results/updates-r4/tables.py --home /work/exp/r4/home    # export the CSVs and summary.json
    python docs/results/updates-r4/tables.py                             # recompute summary.json from the CSVs

The runs are made by ``run.sh`` beside this file. The shared columns and figures are ``docs/results/release.py``'s;
on top of them, per learner (``r4-ppo``, ``r4-lfppo``) and split, every seed's success, their mean, worst and
IQM, each one's distance from SUMO's success on the same episodes, and PPO against LFPPO paired by seed and
episode (``release.Sweep``; a learner not yet run has no rows). tests/test_results.py recomputes summary.json
from the CSVs.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

SWEEP = release.Sweep(HERE, ("r4-ppo", "r4-lfppo"))
summarize = SWEEP.summarize
"""summary.json's content, from the CSVs beside this file."""

if __name__ == "__main__":
    SWEEP.main(__doc__)
