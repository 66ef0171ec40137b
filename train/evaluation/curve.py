"""The learning curve that answers "how long": greedy ``val`` evaluations during training, off its clock.

Every ``curve_every`` share of a run's budget (and at its end) the trainer drives its newest checkpoint
greedily on one fixed set of ``curve_episodes`` validation episodes (:data:`CURVE_SEED_BASE` of the ``val``
split) and stores the success on that iteration's ``train_iterations`` row (``val_success``). The expert's
figure on the same episodes (SUMO's driver, Krauss) is evaluated once per home and kept. The evaluation's
ticks and seconds are not the run's: they count in no budget and no ``wall_s``.

The **target** is the issue's bar: greedy ``val`` success within :data:`TARGET_GAP` (5 points) of SUMO's on the
same episodes. :func:`time_to` finds the first curve point that reaches a bar, in ticks and in training minutes
(the iterations' summed wall time up to it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.home import Home, NameLock
from drivelog.train.evaluation.evaluate import EvalConfig, evaluate, read_rows

CURVE_SEED_BASE = 500
"""The curve's episodes: ``val`` run seed 1,000,500 (episode seeds from 1,000,500,000), apart from the run seeds
the final ``val`` evaluations start at (1,000,000)."""
TARGET_GAP = 0.05
"""The target: within 5 points of SUMO's success on the same episodes."""
EXPERT = "sumo"
"""The expert beside every curve: SUMO drives the ego with its default model (Krauss)."""


@dataclass(frozen=True)
class CurvePoint:
    """One curve evaluation: after ``iteration`` updates, ``ticks`` env ticks and ``minutes`` of training."""

    iteration: int
    ticks: int
    minutes: float
    success: float
    expert: float


def expert_success(home: Home, episodes: int, max_steps: int) -> float:
    """SUMO's success on the curve's episodes, evaluated once per home (``curve-sumo-...``) and read back after.

    Training runs started together in one home share it: the first evaluates while the others wait on
    ``.locks/expert-<eval_id>.lock``, then read its rows."""
    eval_id = f"curve-{EXPERT}-val-b{CURVE_SEED_BASE}-n{episodes}-t{max_steps}"
    with NameLock(home, f"expert-{eval_id}", busy=f"evaluation {eval_id!r}", flag="--curve-episodes", wait=True):
        rows = read_rows(home, eval_id)
        if len(rows) != episodes:
            rows = evaluate(home, EvalConfig(driver=EXPERT, split="val", seed_base=CURVE_SEED_BASE,
                                             episodes=episodes, session=SessionConfig(max_steps=max_steps),
                                             eval_id=eval_id, group="curve", overwrite=True)).rows
    return sum(bool(r["success"]) for r in rows) / len(rows)


class CurveProbe:
    """Evaluates a run's checkpoints on the curve's episodes (``evaluate`` in this process, greedy)."""

    def __init__(self, home: Home, train_run: str, scenario: str, episodes: int, max_steps: int,
                 index: bool = False) -> None:
        self.home, self.train_run, self.scenario = home, train_run, scenario
        self.episodes, self.max_steps, self.index = episodes, max_steps, index
        self._expert: float | None = None

    def __call__(self, checkpoint: Path, iteration: int) -> dict[str, Any]:
        """The curve columns of ``iteration``'s row: ``val_success``, ``val_expert_success``, ``val_eval_id``,
        ``val_s`` (the evaluation's own seconds, off the training clock)."""
        if self._expert is None:
            self._expert = expert_success(self.home, self.episodes, self.max_steps)
        eval_id = f"{self.train_run}-curve-i{iteration:04d}"
        result = evaluate(self.home, EvalConfig(checkpoint=checkpoint, scenario=self.scenario, split="val",
                                                seed_base=CURVE_SEED_BASE, episodes=self.episodes,
                                                session=SessionConfig(max_steps=self.max_steps), eval_id=eval_id,
                                                group=f"curve:{self.train_run}", overwrite=True),
                          index=self.index)
        success = sum(bool(r["success"]) for r in result.rows) / len(result.rows)
        return {"val_success": success, "val_expert_success": self._expert, "val_eval_id": eval_id,
                "val_s": result.wall_s}


def curve_due(share_before: float, share_after: float, every: float) -> bool:
    """True when an iteration that moved the budget from ``share_before`` to ``share_after`` crossed a multiple
    of ``every`` (or ended the budget)."""
    if every <= 0:
        return False
    if share_after >= 1.0:
        return True
    return int(share_after / every + 1e-9) > int(share_before / every + 1e-9)


def curve_points(rows: Sequence[dict[str, Any]]) -> list[CurvePoint]:
    """The curve of a run's ``train_iterations`` rows (those with ``val_success``), with training minutes."""
    points, wall_s = [], 0.0
    for row in rows:
        wall_s += float(row["wall_s"])
        if row.get("val_success") is not None:
            points.append(CurvePoint(int(row["iteration"]), int(row["total_ticks"]), wall_s / 60.0,
                                     float(row["val_success"]), float(row["val_expert_success"])))
    return points


def time_to(points: Sequence[CurvePoint], bar: float | None = None) -> CurvePoint | None:
    """The first point whose success reaches ``bar`` (default: the target, the expert's success minus
    :data:`TARGET_GAP`), or None."""
    for p in points:
        if p.success >= (p.expert - TARGET_GAP if bar is None else bar) - 1e-12:
            return p
    return None
