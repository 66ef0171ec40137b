"""The training step of ``drivelog demo``: a few LFPPO iterations on short episodes, embedded defaults."""

from __future__ import annotations

from pathlib import Path

from drivelog.store.home import Home
from drivelog.train.base.run_config import train_session
from drivelog.train.core.config import PPOConfig
from drivelog.train.trainer import TrainConfig, Trainer

DEMO_ITERATIONS = 3
DEMO_EPISODES = 2
DEMO_MAX_STEPS = 150
DEMO_LR = 3e-4
"""Ten times Table 1's 3e-5: three short iterations at the paper's rate would not move the policy visibly."""


def demo_config(scenario: str, seed: int) -> TrainConfig:
    """The demo's training config: LFPPO, 3 iterations x 2 episodes x 150 ticks (7.5 s of driving each)."""
    return TrainConfig(algo="lfppo", scenario=scenario, seed=seed, iterations=DEMO_ITERATIONS,
                       episodes_per_iteration=DEMO_EPISODES, session=train_session(max_steps=DEMO_MAX_STEPS),
                       envs=1,
                       ppo=PPOConfig(lr=DEMO_LR))


def demo_train(home: Home, scenario: str, seed: int, *, index: bool = False
               ) -> tuple[Path, list[str]]:
    """Train the demo's LFPPO run into ``home``; returns the last checkpoint and lines for the user.

    Takes about 15-30 s on two cores; the checkpoint drives ``drivelog record --driver policy:<path>``.
    """
    trainer = Trainer(home, demo_config(scenario, seed), index=index)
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


BUNDLED_POLICY = "urban-ppo"
BUNDLED_EPISODES = 2
"""Held-out urban episodes the demo drives with the shipped policy and with SUMO's driver."""


def demo_bundled(home: Home, *, index: bool = False) -> tuple[list[str], list[str]]:
    """For ``drivelog demo``: the policy shipped with drivelog (``policy:urban-ppo``) and SUMO's own driver on
    the same held-out urban episodes (full length, the real task); returns the two runs' ids and lines."""
    from drivelog.train.core.policy_driver import resolve_policy
    from drivelog.train.evaluation.evaluate import EvalConfig, evaluate

    if not resolve_policy(BUNDLED_POLICY).is_file():
        return [], [f"the bundled policy {BUNDLED_POLICY} is not in this build"]
    runs, lines = [], []
    for label, config in (
            ("trained policy urban-ppo", EvalConfig(checkpoint=Path(BUNDLED_POLICY), scenario="urban",
                                                    episodes=BUNDLED_EPISODES, group="demo",
                                                    eval_id="demo-urban-ppo", overwrite=True)),
            ("SUMO's driver", EvalConfig(driver="sumo", scenario="urban", episodes=BUNDLED_EPISODES, group="demo",
                                         eval_id="demo-sumo", overwrite=True))):
        result = evaluate(home, config, index=index)
        runs += [p.stem for p in result.run_paths]
        outcomes = ", ".join(f"{r['outcome']} in {r['steps'] * 0.05:.0f} s" for r in result.rows)
        lines.append(f"   {label:<26} {outcomes}")
    return runs, [f"drove the policy shipped with drivelog and SUMO's driver on the same {BUNDLED_EPISODES} "
                  "held-out urban episodes (no assistance):", *lines]
