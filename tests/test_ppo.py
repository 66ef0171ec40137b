"""The learning core: GAE, PPO on a toy bandit, LFPPO's perturbation and decay, determinism, resume, checkpoints."""

from __future__ import annotations

import ast
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from drivelog.errors import ConfigError, FormatError, NotFoundError, TrainError
from drivelog.train.core.config import LevyConfig, PPOConfig, ppo_preset
from drivelog.train.core.levy import mantegna_steps
from drivelog.train.core.policy import ActorCritic, load_checkpoint, save_checkpoint, state_hash
from drivelog.train.core.ppo import (
    LFPPO,
    PPO,
    Batch,
    clipped_surrogate,
    compute_gae,
    derive_seed,
    importance_weights,
    make_learner,
    next_values_from,
)

torch.set_num_threads(1)

N_CONTEXTS = 4
HIDDEN = 32
FAST = PPOConfig(**{**ppo_preset("table1"), "hidden": HIDDEN, "lr": 1e-3})  # type: ignore[arg-type]
"""Table 1's split (4 minibatches per epoch) at lr 1e-3: the paper's 3e-5 is for the driving task."""


def bandit_batch(model: ActorCritic, n_envs: int, generator: torch.Generator) -> Batch:
    """One tick of ``n_envs`` one-step episodes: obs one-hot of a random context, reward 1 for the same action."""
    contexts = torch.randint(0, N_CONTEXTS, (1, n_envs), generator=generator)
    obs = F.one_hot(contexts, N_CONTEXTS).float()
    actions, logprobs, values = model.act(obs, generator)
    rewards = (actions == contexts).float()
    return Batch(
        obs=obs,
        actions=actions,
        behaviour_logprobs=logprobs,
        rewards=rewards,
        terminated=torch.ones_like(rewards, dtype=torch.bool),
        truncated=torch.zeros_like(rewards, dtype=torch.bool),
        values=values,
        next_values=torch.zeros_like(values),
    )


def accuracy(model: ActorCritic) -> float:
    """Mean probability of the matching action over the contexts."""
    with torch.no_grad():
        return float(model.dist(torch.eye(N_CONTEXTS)).probs.diagonal().mean())


def train(algo: str, seed: int, iterations: int, levy: LevyConfig | None = None) -> tuple[ActorCritic, PPO]:
    model = ActorCritic(N_CONTEXTS, N_CONTEXTS, HIDDEN, seed=seed)
    learner = make_learner(algo, model, FAST, levy or LevyConfig(), seed)
    rollouts = torch.Generator().manual_seed(seed + 1000)
    for _ in range(iterations):
        learner.update(bandit_batch(model, 64, rollouts))
    return model, learner


# --- GAE ------------------------------------------------------------------------------------------------------
# rewards 1..4, V(s_t) = 1, V(s_4) = 2, gamma = lam = 0.5 (gamma * lam = 0.25); answers worked by hand.
REWARDS = torch.tensor([1.0, 2.0, 3.0, 4.0])
VALUES = torch.ones(4)
NO = torch.zeros(4, dtype=torch.bool)
AT_1 = torch.tensor([False, True, False, False])


def gae(next_values: torch.Tensor, terminated: torch.Tensor, truncated: torch.Tensor) -> torch.Tensor:
    return compute_gae(REWARDS, VALUES, next_values, terminated, truncated, 0.5, 0.5)[0]


def test_gae_without_episode_end() -> None:
    next_values = next_values_from(VALUES, torch.tensor(2.0))
    assert next_values.tolist() == [1.0, 1.0, 1.0, 2.0]
    # deltas 0.5, 1.5, 2.5, 4.0
    assert gae(next_values, NO, NO).tolist() == [1.09375, 2.375, 3.5, 4.0]


def test_gae_terminated_does_not_bootstrap() -> None:
    next_values = next_values_from(VALUES, torch.tensor(2.0))
    advantages, returns = compute_gae(REWARDS, VALUES, next_values, AT_1, NO, 0.5, 0.5)
    # delta_1 = 2 - 1 = 1 (no bootstrap) and nothing flows back from t = 2
    assert advantages.tolist() == [0.75, 1.0, 3.5, 4.0]
    assert returns.tolist() == [1.75, 2.0, 4.5, 5.0]


def test_gae_truncated_bootstraps_from_final_observation() -> None:
    final_values = torch.full((4,), 3.0)  # V of the observation the episode was cut at
    next_values = next_values_from(VALUES, torch.tensor(2.0), AT_1, final_values)
    assert next_values.tolist() == [1.0, 3.0, 1.0, 2.0]
    # delta_1 = 2 + 0.5 * 3 - 1 = 2.5, nothing flows back from t = 2
    assert gae(next_values, NO, AT_1).tolist() == [1.125, 2.5, 3.5, 4.0]


def test_gae_over_envs_matches_each_column() -> None:
    rewards = torch.stack([REWARDS, REWARDS.flip(0)], dim=1)
    terminated = torch.stack([AT_1, NO], dim=1)
    values = torch.ones(4, 2)
    next_values = next_values_from(values, torch.tensor([2.0, 0.5]))
    advantages, _ = compute_gae(
        rewards, values, next_values, terminated, torch.zeros_like(terminated), 0.5, 0.5
    )
    for env in range(2):
        column, _ = compute_gae(
            rewards[:, env], values[:, env], next_values[:, env], terminated[:, env], NO, 0.5, 0.5
        )
        assert torch.equal(advantages[:, env], column)


def test_truncation_without_final_values_is_refused() -> None:
    with pytest.raises(TrainError):
        next_values_from(VALUES, torch.tensor(2.0), AT_1)


def test_batch_rejects_mismatched_shapes() -> None:
    good = bandit_batch(ActorCritic(4, 4, 8), 8, torch.Generator().manual_seed(0))
    with pytest.raises(TrainError, match="values"):
        Batch(**{**good.__dict__, "values": good.values[:, :4]})


# --- learning ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "lfppo", "ppo_gauss"])
def test_bandit_is_learned(algo: str) -> None:
    model, _ = train(algo, seed=0, iterations=8)
    assert accuracy(model) > 0.9


def test_metrics_are_reported() -> None:
    model = ActorCritic(N_CONTEXTS, N_CONTEXTS, HIDDEN)
    metrics = make_learner("lfppo", model, FAST, LevyConfig(), 0).update(
        bandit_batch(model, 64, torch.Generator().manual_seed(0))
    )
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "levy_beta"):
        assert math.isfinite(metrics[key]), key
    assert metrics["importance_weight_mean"] == pytest.approx(1.0, abs=1e-5)  # on-policy: w = 1
    assert metrics["importance_clip_fraction"] == 0.0


# --- LFPPO ------------------------------------------------------------------------------------------------------
def test_lfppo_jump_is_beta_times_clipped_levy_steps() -> None:
    seed, levy = 3, LevyConfig(beta0=1e-3)
    ppo_model, lf_model = ActorCritic(4, 4, HIDDEN, seed=seed), ActorCritic(4, 4, HIDDEN, seed=seed)
    batch = bandit_batch(ppo_model, 64, torch.Generator().manual_seed(0))
    # Same seed, same batch, same weight decay: the only difference left is the jump.
    PPO(ppo_model, replace(FAST, weight_decay=levy.weight_decay), seed).update(batch)
    metrics = LFPPO(lf_model, FAST, levy, seed).update(batch)
    noise = torch.Generator().manual_seed(derive_seed(seed, 1))
    deltas, expected = [], []
    for p_ppo, p_lf in zip(ppo_model.parameters(), lf_model.parameters(), strict=True):
        deltas.append((p_lf - p_ppo).detach().reshape(-1))
        steps = mantegna_steps(p_lf.shape, 1.5, noise, dtype=torch.float64).clamp(-levy.clip, levy.clip)
        expected.append((steps * levy.beta0).float().reshape(-1))
    delta, want = torch.cat(deltas), torch.cat(expected)
    assert torch.allclose(delta, want, rtol=0, atol=1e-7)
    assert delta.abs().max() <= levy.beta0 * levy.clip * (1 + 1e-5)
    assert delta.abs().mean() / levy.beta0 == pytest.approx(1.14, rel=0.15)  # E|clip(L)| ~ 1.14 at lam 1.5
    assert metrics["levy_step_abs_mean"] == pytest.approx(float(delta.abs().mean()), rel=1e-3)


def test_gauss_ablation_has_same_scale_lighter_tail() -> None:
    levy = LevyConfig(beta0=1e-2)
    model = ActorCritic(4, 4, 64, seed=0)
    learner = make_learner("ppo_gauss", model, FAST, levy, 0)
    assert isinstance(learner, LFPPO) and learner.algo == "ppo_gauss"
    steps = learner.draw_steps(torch.Size([20_000]))
    assert steps.abs().mean() == pytest.approx(math.sqrt(2 / math.pi), rel=0.05)
    assert steps.abs().max() < 6.0  # a Lévy draw this size reaches the clip (10) many times


def test_beta_decays_by_rate_per_iteration() -> None:
    _, learner = train("lfppo", seed=0, iterations=0)
    assert isinstance(learner, LFPPO)
    model = learner.model
    rollouts = torch.Generator().manual_seed(5)
    for t in range(4):
        metrics = learner.update(bandit_batch(model, 16, rollouts))
        assert metrics["levy_beta"] == pytest.approx(1e-3 * 0.95**t, rel=1e-12)
        assert learner.levy_lambda == 1.5
    assert learner.iteration == 4
    assert learner.beta == pytest.approx(1e-3 * 0.95**4, rel=1e-12)


def test_lambda_decay_reading_is_floored() -> None:
    levy = LevyConfig(decay_target="lambda", decay_rate=0.5, lambda_min=0.5)
    _, learner = train("lfppo", seed=0, iterations=3, levy=levy)
    assert isinstance(learner, LFPPO)
    assert learner.beta == levy.beta0
    assert learner.levy_lambda == 0.5  # 1.5 -> 0.75 -> 0.5 (floor) -> 0.5


# --- determinism and resume -------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "lfppo"])
def test_same_seed_gives_identical_weights(algo: str) -> None:
    first, _ = train(algo, seed=11, iterations=3)
    second, _ = train(algo, seed=11, iterations=3)
    other, _ = train(algo, seed=12, iterations=3)
    assert state_hash(first) == state_hash(second)
    assert state_hash(first) != state_hash(other)


def test_no_global_rng_use() -> None:
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    train("lfppo", seed=0, iterations=1)
    assert torch.equal(torch.rand(3), expected)


def test_learner_state_round_trip_resumes_bit_identically(tmp_path: Path) -> None:
    model, learner = train("lfppo", seed=4, iterations=2)
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, {"algo": "lfppo"}, {"learner": learner.state_dict()})

    def continue_training(model: ActorCritic, learner: PPO) -> str:
        rollouts = torch.Generator().manual_seed(77)
        for _ in range(2):
            learner.update(bandit_batch(model, 32, rollouts))
        return state_hash(model)

    expected = continue_training(model, learner)
    payload = load_checkpoint(path)
    resumed = ActorCritic(
        N_CONTEXTS, N_CONTEXTS, HIDDEN, seed=999
    )  # different init: all state comes from file
    resumed.load_state_dict(payload["model"])
    resumed_learner = make_learner("lfppo", resumed, FAST, LevyConfig(), 4)
    resumed_learner.load_state_dict(payload["learner"])
    assert continue_training(resumed, resumed_learner) == expected


def test_learner_state_for_another_algo_is_refused() -> None:
    _, learner = train("lfppo", seed=0, iterations=0)
    with pytest.raises(FormatError):
        make_learner("ppo", ActorCritic(4, 4, HIDDEN), FAST, None, 0).load_state_dict(learner.state_dict())


# --- off-policy correction --------------------------------------------------------------------------------------
def test_importance_weights_are_truncated_at_clip() -> None:
    generator = torch.Generator().manual_seed(0)
    old = -torch.rand(1000, generator=generator) * 5
    behaviour = -torch.rand(1000, generator=generator) * 5
    weights = importance_weights(old, behaviour, 2.0)
    assert weights.max() <= 2.0
    unclipped = torch.exp(old - behaviour) < 2.0
    assert torch.allclose(weights[unclipped], torch.exp(old - behaviour)[unclipped])


def test_off_policy_clip_bounds_the_effective_ratio() -> None:
    generator = torch.Generator().manual_seed(1)
    new, old, behaviour = (-torch.rand(1000, generator=generator) * 6 for _ in range(3))
    advantages = torch.ones(1000)
    weights = importance_weights(old, behaviour, 2.0)
    for i in range(0, 1000, 100):  # per-sample objective / A = w * min(r, clip(r)) <= c (1 + eps)
        loss, _ = clipped_surrogate(new[i : i + 1], old[i : i + 1], advantages[:1], weights[i : i + 1], 0.15)
        assert -float(loss) <= 2.0 * 1.15 + 1e-6


def test_stale_batch_weights_are_clipped_in_update() -> None:
    model = ActorCritic(N_CONTEXTS, N_CONTEXTS, HIDDEN)
    batch = bandit_batch(model, 64, torch.Generator().manual_seed(0))
    stale = Batch(**{**batch.__dict__, "behaviour_logprobs": batch.behaviour_logprobs - 5.0})  # mu << pi_old
    metrics = PPO(model, PPOConfig(hidden=HIDDEN, off_policy_clip=2.0), 0).update(stale)
    assert metrics["importance_weight_mean"] == pytest.approx(2.0)
    assert metrics["importance_clip_fraction"] == 1.0


# --- checkpoints, config, imports -------------------------------------------------------------------------------
def test_checkpoint_round_trip_and_errors(tmp_path: Path) -> None:
    model = ActorCritic(6, 3, 16, seed=1)
    digest = save_checkpoint(tmp_path / "a.pt", model, {"hidden": 16}, {"iteration": 5})
    payload = load_checkpoint(tmp_path / "a.pt")
    assert payload["state_hash"] == digest == state_hash(model) == state_hash(payload["model"])
    assert payload["config"] == {"hidden": 16} and payload["iteration"] == 5
    assert set(payload["versions"]) == {"drivelog", "torch"}
    with pytest.raises(NotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError):
        load_checkpoint(tmp_path / "junk.pt")
    payload["model"]["actor.0.bias"] += 1.0
    torch.save(payload, tmp_path / "tampered.pt")
    with pytest.raises(FormatError, match="state_hash"):
        load_checkpoint(tmp_path / "tampered.pt")


@pytest.mark.parametrize(
    ("build", "flag"),
    [
        (lambda: PPOConfig(lr=0.0), "--lr"),
        (lambda: PPOConfig(eps_clip=1.5), "--eps-clip"),
        (lambda: PPOConfig(gamma=math.nan), "--gamma"),
        (lambda: PPOConfig(off_policy_clip=0.5), "--off-policy-clip"),
        (lambda: LevyConfig(levy_lambda=2.5), "--levy-lambda"),
        (lambda: LevyConfig(beta0=-1.0), "--levy-beta0"),
        (lambda: LevyConfig(decay_target="beta"), "--levy-decay-target"),  # type: ignore[arg-type]
        (lambda: LevyConfig(lambda_min=0.1), "--levy-lambda-min"),
        (lambda: make_learner("sac", ActorCritic(2, 2, 4), PPOConfig(), None, 0), "--algo"),
    ],
)
def test_bad_config_names_the_flag(build: object, flag: str) -> None:
    with pytest.raises(ConfigError) as caught:
        build()  # type: ignore[operator]
    assert caught.value.flag == flag


def test_the_table1_preset_is_the_papers_table_1() -> None:
    ppo, levy = PPOConfig(**ppo_preset("table1")), LevyConfig()  # type: ignore[arg-type]
    assert (ppo.hidden, ppo.lr, ppo.gamma, ppo.eps_clip, ppo.k_epochs, ppo.max_norm) == (
        128,
        3e-5,
        0.99,
        0.15,
        10,
        1.0,
    )
    assert (ppo.minibatch_size, ppo.minibatches) == (0, 4)
    assert (levy.levy_lambda, levy.decay_rate, levy.weight_decay) == (1.5, 0.95, 1e-4)
    with pytest.raises(ConfigError) as err:
        ppo_preset("table2")
    assert err.value.flag == "--preset"


def test_minibatches_by_size() -> None:
    """A 300-transition batch in minibatches of 128 takes ceil(300 / 128) = 3 Adam steps per epoch."""
    model = ActorCritic(N_CONTEXTS, N_CONTEXTS, HIDDEN, seed=0)
    learner = make_learner("ppo", model, PPOConfig(hidden=HIDDEN, minibatch_size=128, k_epochs=2), None, 0)
    steps = []
    original = learner._step
    learner._step = lambda mb: (steps.append(len(mb["obs"])), original(mb))[1]  # type: ignore[method-assign]
    learner.update(bandit_batch(model, 300, torch.Generator().manual_seed(0)))
    assert steps == [100, 100, 100, 100, 100, 100]
    learner.set_lr_fraction(0.25)
    assert learner.optimizer.param_groups[0]["lr"] == pytest.approx(PPOConfig().lr * 0.25)


def test_learning_core_imports_no_simulator_or_broker() -> None:
    allowed = {
        "__future__",
        "collections",
        "copy",
        "dataclasses",
        "enum",
        "hashlib",
        "math",
        "os",
        "pathlib",
        "typing",
    }
    allowed |= {"numpy", "torch", "drivelog"}
    root = Path(__file__).resolve().parents[1] / "train" / "core"
    for name in ("config", "levy", "policy", "ppo"):
        tree = ast.parse((root / f"{name}.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                modules = [node.module or ""]
            else:
                continue
            for module in modules:
                assert module.split(".")[0] in allowed, f"train/core/{name}.py imports {module}"
                assert not module.startswith(("drivelog.ingest", "drivelog.replay")), module
