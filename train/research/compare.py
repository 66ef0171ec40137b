"""Compare learners: train every arm over the same training seeds, evaluate on the same held-out seeds, report.

Reading order: :class:`~drivelog.train.research.compare_config.CompareConfig` (each field is a ``drivelog
compare`` flag), :func:`plan_jobs`, :func:`run_compare` (sweep -> choose the tuned setting -> train and
evaluate -> report). Resumable: a run whose final checkpoint exists is not trained again, one with fewer
checkpoints resumes from its latest, and an evaluation whose table exists is not driven again. The arms, the
``table1`` and ``tuned`` settings and the run names: docs/compare.md."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from drivelog.store.home import Home
from drivelog.train.evaluation.evaluate import EvalConfig, evaluate, read_rows
from drivelog.train.research.compare_config import TABLE1_LR, CompareConfig
from drivelog.train.research.sweep import choose_lr

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Job:
    """Train one (algo, seed, lr) run and evaluate its final checkpoint."""

    algo: str
    seed: int
    lr: float


@dataclass
class CompareResult:
    """What :func:`run_compare` did: the tuned lr, the jobs run or skipped, the report and the wall time."""

    config: CompareConfig
    tuned_lr: float
    trained: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    report: Path | None = None
    wall_s: float = 0.0


def plan_jobs(config: CompareConfig, lrs: Sequence[float], seeds: Sequence[int]) -> list[Job]:
    """Jobs seed by seed (every arm and lr of seed 1 first), so a cut-short comparison stays balanced."""
    return [Job(a, s, lr) for s in seeds for lr in lrs for a in config.algos]


def final_checkpoint(home: Home, config: CompareConfig, job: Job) -> Path:
    from drivelog.train.base.checkpoints import checkpoint_path

    done = config.bc_epochs if job.algo == "bc" else config.iterations
    return checkpoint_path(home, config.run_name(job.algo, job.seed, job.lr), done)


def _clone(home: Home, config: CompareConfig, seed: int, progress: Progress) -> Path:
    """The bc arm's checkpoint of ``seed``, trained unless it exists."""
    from drivelog.train.offline.bc import train_bc

    final = final_checkpoint(home, config, Job("bc", seed, TABLE1_LR))
    if not final.is_file():
        started = time.perf_counter()
        result = train_bc(home, config.bc_config(seed), overwrite=True)  # a clone cut short is trained again
        progress(f"cloned {result.train_run} in {time.perf_counter() - started:.0f} s: validation accuracy "
                 f"{result.rows[-1]['val_accuracy']:.3f}")
    return final


def run_job(home: Home, config: CompareConfig, job: Job, *, index: bool, progress: Progress) -> bool:
    """Train (or resume, or skip) one run, then evaluate it unless its evaluation exists; True when trained."""
    from drivelog.train.base.checkpoints import latest_checkpoint
    from drivelog.train.trainer import Trainer

    name = config.run_name(job.algo, job.seed, job.lr)
    final = final_checkpoint(home, config, job)
    trained = False
    if job.algo == "bc":
        trained = not final.is_file()
        _clone(home, config, job.seed, progress)
    elif not final.is_file():
        resume = latest_checkpoint(home.checkpoints / name)
        init = _clone(home, config, job.seed, progress) if job.algo == "bc+ppo" and resume is None else None
        trainer = Trainer(home, config.train_config(job.algo, job.seed, job.lr), resume=resume, index=index,
                          init=init)
        started = time.perf_counter()
        trainer.run(lambda row: progress(f"  {name} iteration {row['iteration']}/{config.iterations}: "
                                         f"return {row['return_mean']:.1f}, success {row['success_rate']:.0%}"))
        progress(f"trained {name} in {time.perf_counter() - started:.0f} s")
        trained = True
    eval_id = config.eval_id(job.algo, job.seed, job.lr)
    if trained or not read_rows(home, eval_id):
        result = evaluate(home, EvalConfig(checkpoint=final, episodes=config.episodes, seed_base=config.seed_base,
                                           sample=config.sample, session=config.eval_session, eval_id=eval_id,
                                           group=f"{config.label}/lr{job.lr:g}", overwrite=True), index=index)
        progress(f"evaluated {name}: success {result.summary.success.fmt(pct=True)} (Wilson 95%) "
                 f"on {config.episodes} held-out episodes in {result.wall_s:.0f} s")
    return trained


def run_compare(home: Home, config: CompareConfig, *, index: bool = False,
                progress: Progress = lambda line: None, report: bool = True) -> CompareResult:
    """Sweep (every arm, sweep seeds), choose the tuned lr, train and evaluate the rest, write the report."""
    started = time.perf_counter()
    home.ensure_writable()
    result = CompareResult(config, TABLE1_LR)
    sweep_seeds = range(1, config.sweep_seeds + 1)
    for job in plan_jobs(config, config.lrs, sweep_seeds):
        (result.trained if run_job(home, config, job, index=index, progress=progress)
         else result.skipped).append(config.run_name(job.algo, job.seed, job.lr))
    result.tuned_lr = choose_lr(home, config)
    progress(f"sweep over lr {', '.join(f'{lr:g}' for lr in config.lrs)}: tuned lr {result.tuned_lr:g}")
    lrs = sorted({TABLE1_LR, result.tuned_lr}, key=lambda lr: lr != TABLE1_LR)
    for job in plan_jobs(config, lrs, range(config.sweep_seeds + 1, config.seeds + 1)):
        (result.trained if run_job(home, config, job, index=index, progress=progress)
         else result.skipped).append(config.run_name(job.algo, job.seed, job.lr))
    result.wall_s = time.perf_counter() - started
    if report:
        from drivelog.train.research.report import (
            write_report,  # matplotlib loads only when a report is written
        )

        result.report = write_report(home, config, tuned_lr=result.tuned_lr, compare_wall_s=result.wall_s)
    return result
