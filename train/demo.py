"""The training step of ``drivelog demo``: a few LFPPO iterations on short episodes, embedded defaults."""

from __future__ import annotations

from pathlib import Path

from drivelog.store.home import Home

from .config import PPOConfig
from .trainer import RunIndexer, TrainConfig, Trainer

DEMO_ITERATIONS = 3
DEMO_EPISODES = 2
DEMO_MAX_STEPS = 150
DEMO_LR = 3e-4
"""Ten times Table 1's 3e-5: three short iterations at the paper's rate would not move the policy visibly."""


def demo_config(scenario: str, seed: int) -> TrainConfig:
    """The demo's training config: LFPPO, 3 iterations x 2 episodes x 150 ticks (7.5 s of driving each)."""
    return TrainConfig(algo="lfppo", scenario=scenario, seed=seed, iterations=DEMO_ITERATIONS,
                       episodes_per_iteration=DEMO_EPISODES, max_steps=DEMO_MAX_STEPS, envs=1,
                       ppo=PPOConfig(lr=DEMO_LR))


def demo_train(home: Home, scenario: str, seed: int, *, indexer: RunIndexer | None = None
               ) -> tuple[Path, list[str]]:
    """Train the demo's LFPPO run into ``home``; returns the last checkpoint and lines for the user.

    Takes about 15-30 s on two cores; the checkpoint drives ``drivelog record --driver policy:<path>``.
    """
    trainer = Trainer(home, demo_config(scenario, seed), indexer=indexer)
    lines: list[str] = []

    def line(row: dict[str, object]) -> None:
        lines.append(f"   iteration {row['iteration']}: return {row['return_mean']:.1f}, "
                     f"success {row['success_rate']:.0%}, entropy {row['entropy']:.3f}, "
                     f"{row['steps_per_s']:.0f} steps/s")

    result = trainer.run(line)
    lines.insert(0, f"trained {result.train_run}: LFPPO, {result.iterations} iterations x "
                    f"{DEMO_EPISODES} episodes of up to {DEMO_MAX_STEPS} ticks, rollouts recorded as runs")
    lines.append(f"   checkpoint {result.checkpoint} (weights {result.state_hash[:12]})")
    lines.append(f"   drive it:  drivelog record --scenario {scenario} --driver policy:{result.checkpoint}")
    return result.checkpoint, lines
