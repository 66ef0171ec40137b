"""Where a training run's checkpoints live, and which one ``--resume`` means (paths only: no torch here).

Layout: ``<home>/checkpoints/<train_run>/iter-<k>.pt``, k = PPO updates done (``iter-0000.pt`` is the initial
policy). The file format is :mod:`drivelog.train.core.policy` (``save_checkpoint``/``load_checkpoint``).
"""

from __future__ import annotations

import re
from pathlib import Path

from drivelog.errors import NotFoundError
from drivelog.store.home import Home
from drivelog.train.run_config import TrainConfig

_CHECKPOINT = re.compile(r"iter-(\d{4,})\.pt$")


def checkpoint_path(home: Home, train_run: str, iteration: int) -> Path:
    """The checkpoint of ``train_run`` after ``iteration`` updates."""
    return home.checkpoints / train_run / f"iter-{iteration:04d}.pt"


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the most updates in a run's checkpoint folder, or None."""
    found = [(int(m.group(1)), p) for p in run_dir.glob("iter-*.pt") if (m := _CHECKPOINT.search(p.name))]
    return max(found)[1] if found else None


def resolve_resume(home: Home, spec: str, config: TrainConfig) -> Path:
    """The checkpoint ``--resume SPEC`` names: a ``.pt`` file, a training run name, or ``latest`` (the run of
    ``config``'s scenario, algo and seed whose newest checkpoint was written last)."""
    as_path = Path(spec)
    if as_path.suffix == ".pt":
        if not as_path.is_file():
            raise NotFoundError(f"no checkpoint at {as_path}", flag="--resume")
        return as_path
    if spec == "latest":
        prefix = f"{config.scenario}-{config.algo}-s{config.seed}-"
        newest = [(c.stat().st_mtime, c) for d in home.checkpoints.glob(f"{prefix}*")
                  if d.is_dir() and (c := latest_checkpoint(d)) is not None]
        if not newest:
            raise NotFoundError(f"no training run {prefix}* to resume in {home.checkpoints}", flag="--resume")
        return max(newest)[1]
    found = latest_checkpoint(home.checkpoints / spec)
    if found is None:
        raise NotFoundError(f"no checkpoints of training run {spec!r} in {home.checkpoints}", flag="--resume")
    return found
