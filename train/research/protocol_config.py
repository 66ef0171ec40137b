"""The paper's protocol as a budget: :class:`ProtocolConfig` (each field a ``drivelog compare`` flag), the
paper's figures, and the reference driver every table compares against.

:mod:`drivelog.train.research.protocol` runs it, :mod:`drivelog.train.research.paper_report` and
:mod:`drivelog.train.research.paper_summary` report it; all three read the protocol from here.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivelog.errors import ConfigError
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.store.tables import MAX_STEPS_LIMIT
from drivelog.train.core.config import ALGOS
from drivelog.train.research.compare_config import CompareConfig

PROTOCOLS = ("paper",)
"""Named protocols of ``drivelog compare --protocol``."""
PAPER_RUNS = 10
PAPER_EPISODES = 100
PAPER_MAX_STEPS = 2000
PAPER_EVAL_EPISODES = 20
PAPER_SCENARIOS = ("urban", "suburban")
"""The paper's Town 10 (urban) and Town 5 (suburban)."""
MAX_EPISODES_PER_ITERATION = 10
REFERENCE = "sumo"
"""The reference driver of every table: SUMO's own, its default Krauss model (``drivelog eval --driver sumo``;
98% on 100 held-out urban episodes, where its IDM scores 82%: docs/results.md)."""


def split_episodes(total: int) -> tuple[int, int]:
    """(episodes per iteration, iterations) whose product is exactly ``total``: the largest divisor of
    ``total`` that is at most 10 and at most its square root (100 -> 10 x 10, 50 -> 5 x 10, 2 -> 1 x 2)."""
    per = max(d for d in range(1, MAX_EPISODES_PER_ITERATION + 1) if total % d == 0 and d * d <= total)
    return per, total // per


@dataclass(frozen=True, kw_only=True)
class ProtocolConfig:
    """The paper's protocol and its overrides; the budget actually used is the report's first line."""

    runs: int = PAPER_RUNS
    """Training runs per arm (distinct training seeds 1..RUNS, shared by the arms)."""
    episodes_per_run: int = PAPER_EPISODES
    """Training episodes per run (iterations x episodes per iteration, exactly)."""
    eval_episodes: int = PAPER_EVAL_EPISODES
    """Held-out episodes each run's final policy (and SUMO's driver) is evaluated on: the same for every run."""
    max_steps: int = PAPER_MAX_STEPS
    """Ticks (0.05 s) before a training or evaluation episode ends (2,000 = 100 s, the success deadline)."""
    scenarios: tuple[str, ...] = PAPER_SCENARIOS
    """Scenarios, one comparison each."""
    algos: tuple[str, ...] = ALGOS
    name: str = "paper"
    """Name prefix: reports/<name>-<scenario>/ (plus the budget when it is not the paper's)."""
    sweep_lr: tuple[float, ...] = ()
    seed_base: int = 0
    envs: int = 1
    threads: int = 1

    def __post_init__(self) -> None:
        for flag, value in (("--runs", self.runs), ("--episodes-per-run", self.episodes_per_run),
                            ("--eval-episodes", self.eval_episodes), ("--max-steps", self.max_steps)):
            if value < 1:
                raise ConfigError(f"must be >= 1, got {value}", flag=flag)
        if self.max_steps > MAX_STEPS_LIMIT:
            raise ConfigError(f"must be in [1, {MAX_STEPS_LIMIT}] (what the store holds), got {self.max_steps}",
                              flag="--max-steps")
        if not self.scenarios or len(set(self.scenarios)) != len(self.scenarios):
            raise ConfigError("give each scenario once", flag="--scenario")
        for scenario in self.scenarios:
            get_scenario(scenario)
            self.compare_config(scenario)  # validates the rest (--algos, --envs, --name, --seed-base, ...)

    @property
    def split(self) -> tuple[int, int]:
        """(episodes per iteration, iterations) of every run."""
        return split_episodes(self.episodes_per_run)

    @property
    def is_paper_budget(self) -> bool:
        """The paper's training budget per run and episode length (runs and eval episodes may differ)."""
        return self.episodes_per_run == PAPER_EPISODES and self.max_steps == PAPER_MAX_STEPS

    def label(self, scenario: str) -> str:
        """``<name>-<scenario>``, plus ``-e<episodes>-t<ticks>`` for another budget, so that runs of
        different budgets never share a name (runs and eval episodes may grow: both resume)."""
        extra = "" if self.is_paper_budget else f"-e{self.episodes_per_run}-t{self.max_steps}"
        return f"{self.name}-{scenario}{extra}"

    def compare_config(self, scenario: str) -> CompareConfig:
        per, iterations = self.split
        return CompareConfig(algos=self.algos, scenario=scenario, seeds=self.runs, iterations=iterations,
                             episodes=self.eval_episodes, episodes_per_iteration=per, max_steps=self.max_steps,
                             eval_max_steps=self.max_steps, sweep_lr=self.sweep_lr, seed_base=self.seed_base,
                             envs=min(self.envs, per), threads=self.threads, name=self.label(scenario))

    def budget_lines(self) -> list[str]:
        """The budget actually used, against the paper's."""
        per, iterations = self.split
        paper = (self.runs, self.episodes_per_run, self.max_steps) == (PAPER_RUNS, PAPER_EPISODES, PAPER_MAX_STEPS)
        return [f"- Budget used: {self.runs} runs per arm x {self.episodes_per_run} training episodes "
                f"({iterations} iterations x {per} episodes) of at most {self.max_steps:,} ticks "
                f"({self.max_steps * 0.05:g} s); each run's final policy evaluated on the same "
                f"{self.eval_episodes} held-out episodes ({self.runs * self.eval_episodes} per arm).",
                "- The paper's: 10 runs x 100 episodes of at most 2,000 steps per arm. "
                + ("This comparison uses the paper's training budget." if paper else
                   "**This comparison does not use the paper's budget**: its numbers are not the protocol's.")]


def reference_eval_id(config: CompareConfig) -> str:
    """The SUMO driver's evaluation on the comparison's held-out episodes."""
    return f"eval-{config.label}-{REFERENCE}-b{config.seed_base}-n{config.episodes}"
