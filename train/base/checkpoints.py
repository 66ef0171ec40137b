"""Where a training run's checkpoints live, and which one ``--resume`` means (paths only: no torch here).

A training run owns its name in the home while it runs (:func:`claim_run`): a new run never takes the name of
one that exists, and two processes never write one run at once.

Layout: ``<home>/checkpoints/<train_run>/iter-<k>.pt``, k = PPO updates done (``iter-0000.pt`` is the initial
policy). The file format is :mod:`drivelog.train.core.policy` (``save_checkpoint``/``load_checkpoint``).
"""

from __future__ import annotations

import re
from pathlib import Path

from drivelog.errors import ConfigError, NotFoundError
from drivelog.store.home import Home, NameLock
from drivelog.train.base.run_config import TrainConfig

CONSUMED_DIR = "consumed"
"""``<home>/consumed/``: the streams training runs consumed (their format: :mod:`drivelog.train.sources.consumed_stream`)."""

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


def run_files(home: Home, train_run: str) -> list[Path]:
    """What training run ``train_run`` has left in ``home``: its checkpoints, its ``train_iterations`` rows, its
    rollout runs (``<run>-i<k>-e<e>``, actors' ``<run>+<actor>-r<n>``) and consumed streams."""
    from drivelog.train.base.iterations import table_path

    run_dir, consumed = home.checkpoints / train_run, home.root / CONSUMED_DIR
    return [*sorted(run_dir.glob("*.pt")), *[p for p in (table_path(home, train_run),) if p.exists()],
            *sorted(home.runs.glob(f"{train_run}-i[0-9][0-9][0-9][0-9]*-e[0-9][0-9]*.mcap")),
            *sorted(home.runs.glob(f"{train_run}+*-r[0-9][0-9][0-9][0-9]*.mcap")),
            *sorted(consumed.glob(f"{train_run}.mcap")), *sorted(consumed.glob(f"{train_run}-i[0-9]*.mcap"))]


def claim_run(home: Home, train_run: str, *, new: bool, overwrite: bool = False) -> NameLock:
    """Hold ``train_run`` for this process until the lock is released (a second process is refused at once).

    A ``new`` run whose name has files (:func:`run_files`) is refused, naming ``--run-name``, unless
    ``overwrite``: then those files are removed first, so no checkpoint or row of the old run survives to be
    resumed or read as the new one's. Raises :class:`ConfigError`; nothing is written before the check."""
    flag = "--run-name" if new else "--resume"
    lock = NameLock(home, f"train-{train_run}", busy=f"training run {train_run!r}", flag=flag)
    try:
        found = run_files(home, train_run) if new else []
        if found and not overwrite:
            raise ConfigError(f"training run {train_run!r} exists ({found[0].relative_to(home.root)}); choose "
                              f"another --run-name, --resume {train_run} to continue it or --overwrite to "
                              "replace it", flag=flag)
        for path in found:
            path.unlink(missing_ok=True)
    except BaseException:
        lock.release()
        raise
    return lock
