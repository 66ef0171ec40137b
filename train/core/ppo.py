"""PPO, LFPPO and the Gaussian ablation over batches of transitions: pure torch, no simulator, no broker.

Reading order: :class:`Batch` (what a source hands the learner), :func:`compute_gae`, the loss pieces
(:func:`importance_weights`, :func:`clipped_surrogate`), :class:`PPO`, :class:`LFPPO`, :func:`make_learner`.

Off-policy correction. A batch carries the log-probs mu(a|s) of the policy that acted (the *behaviour* policy: a
stale actor, a Lévy-perturbed policy, a replayed run). The update starts from pi_old, the weights at the start
of the update, and optimises (Hilton et al. 2021, "decoupled" PPO; truncation as in V-trace, Espeholt et al.)::

    L_pi = -mean_i[ w_i * min(r_i A_i, clip(r_i, 1 - eps, 1 + eps) A_i) ]
    r_i  = pi_theta(a_i|s_i) / pi_old(a_i|s_i)        trust region around the current policy
    w_i  = min(pi_old(a_i|s_i) / mu(a_i|s_i), c)      importance weight, c = ``PPOConfig.off_policy_clip``

so the full ratio pi_theta / mu = r * (pi_old / mu) is split into a part clipped at 1 +- eps and a part truncated
at c. On-policy (mu = pi_old) w = 1 and this is textbook PPO; the ratio stays comparable to eps however stale
the data. Advantages come from the batch's logged values (GAE) and are not re-weighted, and the value loss is
unweighted: both are biased for very stale data, which the source should drop past a lag limit.

Determinism: every draw (minibatch shuffles, Lévy/Gauss steps) comes from a ``torch.Generator`` seeded from the
learner's seed; on the CPU the same seed, model and batches give bit-identical weights (see ``state_hash``).
"""

from __future__ import annotations

import copy
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from drivelog.errors import ConfigError, FormatError, TrainError
from drivelog.train.core.config import ALGOS, Algo, LevyConfig, PPOConfig
from drivelog.train.core.levy import gaussian_steps, mantegna_steps
from drivelog.train.core.policy import ActorCritic

_SHUFFLE_STREAM = 0
_NOISE_STREAM = 1


@dataclass(frozen=True)
class Batch:
    """Transitions in time-major order, leading shape L = [T, N] (T ticks of N envs) or [T] (one env).

    Fields (all tensors on one device): ``obs`` [*L, obs_dim] float, s_t; ``actions`` [*L] int64;
    ``behaviour_logprobs`` [*L] log mu(a_t|s_t) in nats, logged by the policy that acted; ``rewards`` [*L];
    ``terminated`` [*L] bool, s_{t+1} is terminal (no bootstrap); ``truncated`` [*L] bool, the episode was cut
    (time limit) after step t, bootstrap from V(s_{t+1}); ``values`` [*L] V(s_t) from the acting critic;
    ``next_values`` [*L] V(s_{t+1}) of the true next observation: values[t + 1] inside an episode, the value of
    the observation after the last row at t = T - 1, the value of the *final* observation (before the reset) at a
    truncation; ignored where terminated. Build it with :func:`next_values_from`.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    behaviour_logprobs: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    values: torch.Tensor
    next_values: torch.Tensor

    def __post_init__(self) -> None:
        lead = self.rewards.shape
        if len(lead) not in (1, 2) or self.rewards.numel() == 0:
            raise TrainError(
                f"batch rewards must be a non-empty [T] or [T, N] tensor, got shape {tuple(lead)}"
            )
        if self.obs.shape[:-1] != lead or self.obs.dim() != len(lead) + 1:
            raise TrainError(f"batch obs must be {tuple(lead)} + [obs_dim], got {tuple(self.obs.shape)}")
        for name in ("actions", "behaviour_logprobs", "terminated", "truncated", "values", "next_values"):
            shape = getattr(self, name).shape
            if shape != lead:
                raise TrainError(f"batch {name} has shape {tuple(shape)}, rewards have {tuple(lead)}")

    @property
    def size(self) -> int:
        """Number of transitions (T * N)."""
        return self.rewards.numel()


def next_values_from(
    values: torch.Tensor,
    last_values: torch.Tensor,
    truncated: torch.Tensor | None = None,
    final_values: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Batch.next_values`` from a rollout: values shifted by one tick, ``last_values`` [N] (or []) for the last
    row, and ``final_values`` [*L] (V of the final observation before the reset) wherever ``truncated``."""
    shifted = torch.cat([values[1:], last_values.reshape(values.shape[1:]).unsqueeze(0)], dim=0)
    if truncated is None:
        return shifted
    if final_values is None:
        raise TrainError("truncated steps need final_values: V of the observation the episode was cut at")
    return torch.where(truncated.bool(), final_values, shifted)


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and returns, both shaped like ``rewards`` ([T] or [T, N], time first).

    delta_t = r_t + gamma (1 - terminated_t) next_values_t - values_t;
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1} with done = terminated or truncated, A_T = 0;
    returns = A + values. A truncated step still bootstraps (from V of its final observation) but, like a
    terminated one, stops the advantage flowing back from the next episode.
    """
    not_terminal = 1.0 - terminated.to(rewards.dtype)
    not_done = 1.0 - (terminated.bool() | truncated.bool()).to(rewards.dtype)
    deltas = rewards + gamma * not_terminal * next_values - values
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


def importance_weights(
    old_logprobs: torch.Tensor, behaviour_logprobs: torch.Tensor, clip: float
) -> torch.Tensor:
    """Truncated importance weights w = min(pi_old / mu, clip), from log-probs in nats; same shape."""
    return torch.exp(old_logprobs - behaviour_logprobs).clamp(max=clip)


def clipped_surrogate(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    weights: torch.Tensor,
    eps_clip: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(policy loss, ratio): -mean(w * min(r A, clip(r, 1 - eps, 1 + eps) A)) with r = exp(logp - logp_old)."""
    ratio = torch.exp(logprobs - old_logprobs)
    surrogate = torch.min(ratio * advantages, ratio.clamp(1.0 - eps_clip, 1.0 + eps_clip) * advantages)
    return -(weights * surrogate).mean(), ratio


def derive_seed(seed: int, stream: int) -> int:
    """An independent 63-bit seed for ``stream`` of a learner seeded with ``seed`` (numpy SeedSequence)."""
    if seed < 0:
        raise ConfigError(f"seed must be >= 0, got {seed}", flag="--seed")
    high, low = np.random.SeedSequence([seed, stream]).generate_state(2, dtype=np.uint32)
    return (int(high) & 0x7FFF_FFFF) << 32 | int(low)


INIT_STREAM = 3
"""``derive_seed`` stream of the weights' initialisation (0-2: shuffles, jumps, rollout sampling): PPO's and every
offline learner's, so that runs of one seed start from equal weights."""


def initial_model(obs_dim: int, n_actions: int, hidden: int, seed: int) -> ActorCritic:
    """The network every learner of ``seed`` starts from (``hidden`` wide)."""
    return ActorCritic(obs_dim, n_actions, hidden, seed=derive_seed(seed, INIT_STREAM))


class PPO:
    """Clipped-surrogate PPO with GAE, advantage normalisation, value loss, entropy bonus, grad-norm clip, Adam.

    ``update`` runs ``k_epochs`` passes over a :class:`Batch` in shuffled minibatches and updates ``model`` in
    place. Owns the optimizer and the shuffle generator; ``iteration`` counts completed updates.
    """

    algo: str = "ppo"

    def __init__(
        self, model: ActorCritic, config: PPOConfig, seed: int, *, weight_decay: float | None = None
    ) -> None:
        self.model = model
        self.config = config
        self.seed = seed
        self.iteration = 0
        self.generator = torch.Generator().manual_seed(derive_seed(seed, _SHUFFLE_STREAM))
        self.optimizer = torch.optim.Adam(
            model.parameters(),
            lr=config.lr,
            eps=config.adam_eps,
            weight_decay=config.weight_decay if weight_decay is None else weight_decay,
        )

    def set_lr_fraction(self, fraction: float) -> None:
        """Set Adam's learning rate to ``fraction`` × ``config.lr`` (linear annealing)."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.lr * fraction

    def update(self, batch: Batch) -> dict[str, float]:
        """One PPO update on ``batch``; returns means over minibatch steps of policy_loss, value_loss,
        entropy (nats), approx_kl (k3 estimator of KL(pi_old || pi_new)), clip_fraction, grad_norm (before
        clipping), plus importance_weight_mean and importance_clip_fraction (share of w truncated at c)."""
        data = self._prepare(batch)
        size = batch.size
        sums: dict[str, float] = defaultdict(float)
        steps = 0
        parts = (-(-size // self.config.minibatch_size) if self.config.minibatch_size else
                 min(self.config.minibatches, size))
        for _ in range(self.config.k_epochs):
            order = torch.randperm(size, generator=self.generator).to(data["obs"].device)
            for index in torch.tensor_split(order, parts):
                for key, value in self._step({key: tensor[index] for key, tensor in data.items()}).items():
                    sums[key] += value
                steps += 1
        metrics = {key: total / steps for key, total in sums.items()}
        weights = data["weights"]
        metrics["importance_weight_mean"] = float(weights.mean())
        metrics["importance_clip_fraction"] = float((weights >= self.config.off_policy_clip).float().mean())
        self.iteration += 1
        return metrics

    @torch.no_grad()
    def _prepare(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Flat tensors for the minibatch loop: normalised advantages, returns, pi_old log-probs, weights."""
        cfg = self.config
        advantages, returns = compute_gae(
            batch.rewards.float(),
            batch.values.float(),
            batch.next_values.float(),
            batch.terminated,
            batch.truncated,
            cfg.gamma,
            cfg.gae_lambda,
        )
        advantages = advantages.reshape(-1)
        # Normalised over the whole batch (not per minibatch): stable for small batches, same for all epochs.
        advantages = (advantages - advantages.mean()) / (advantages.std(unbiased=False) + 1e-8)
        obs = batch.obs.reshape(-1, batch.obs.shape[-1]).float()
        actions = batch.actions.reshape(-1).long()
        old_logprobs, _, _ = self.model.evaluate(obs, actions)
        behaviour = batch.behaviour_logprobs.reshape(-1).float()
        return {
            "obs": obs,
            "actions": actions,
            "advantages": advantages,
            "returns": returns.reshape(-1),
            "old_logprobs": old_logprobs,
            "weights": importance_weights(old_logprobs, behaviour, cfg.off_policy_clip),
        }

    def _step(self, mb: dict[str, torch.Tensor]) -> dict[str, float]:
        """One Adam step on one minibatch; returns its loss terms and diagnostics."""
        cfg = self.config
        logprobs, entropy, values = self.model.evaluate(mb["obs"], mb["actions"])
        policy_loss, ratio = clipped_surrogate(
            logprobs, mb["old_logprobs"], mb["advantages"], mb["weights"], cfg.eps_clip
        )
        value_loss = (values - mb["returns"]).pow(2).mean()
        entropy_mean = entropy.mean()
        loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy_mean
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_norm)
        self.optimizer.step()
        with torch.no_grad():
            log_ratio = logprobs - mb["old_logprobs"]
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_fraction = ((ratio - 1.0).abs() > cfg.eps_clip).float().mean()
        return {
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy_mean.item(),
            "approx_kl": approx_kl.item(),
            "clip_fraction": clip_fraction.item(),
            "grad_norm": grad_norm.item(),
        }

    def state_dict(self) -> dict[str, Any]:
        """Learner state for an exact resume (not the model's weights: save those with the model).

        A deep copy: later updates do not change it. Holds tensors and plain data only.
        """
        return {
            "algo": self.algo,
            "seed": self.seed,
            "iteration": self.iteration,
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "shuffle_generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned; the model must already hold the matching weights."""
        if state.get("algo") != self.algo:
            raise FormatError(f"learner state is for {state.get('algo')!r}, this learner is {self.algo!r}")
        self.seed = int(state["seed"])
        self.iteration = int(state["iteration"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.generator.set_state(state["shuffle_generator"].clone())


class LFPPO(PPO):
    """PPO followed, after each update, by a random jump of every parameter: theta <- theta + beta_t clip(L).

    L is drawn per parameter element by Mantegna's algorithm with index ``levy_lambda`` (``noise="levy"``) or
    from N(0, 1) (``noise="gauss"``, the ``ppo_gauss`` ablation: the same schedule, clip and scale, light tails),
    clipped to [-clip, clip], scaled by beta_t. Then beta_{t+1} = beta_t decay_rate (``decay_target="scale"``) or
    lambda_{t+1} = max(lambda_t decay_rate, lambda_min) with beta fixed (``"lambda"``; Gaussian steps have no
    lambda, so there the ablation's scale stays beta0). Adam uses ``LevyConfig.weight_decay``. The perturbed
    policy is the one that collects the next batch, so its log-probs are that batch's behaviour log-probs.
    """

    def __init__(
        self,
        model: ActorCritic,
        config: PPOConfig,
        levy: LevyConfig,
        seed: int,
        *,
        noise: Literal["levy", "gauss"] = "levy",
    ) -> None:
        super().__init__(model, config, seed, weight_decay=levy.weight_decay)
        if noise not in ("levy", "gauss"):
            raise ConfigError(f"noise must be 'levy' or 'gauss', got {noise!r}", flag="--algo")
        self.levy = levy
        self.noise = noise
        self.algo = "lfppo" if noise == "levy" else "ppo_gauss"
        self.beta = levy.beta0
        self.levy_lambda = levy.levy_lambda
        self.noise_generator = torch.Generator().manual_seed(derive_seed(seed, _NOISE_STREAM))

    def update(self, batch: Batch) -> dict[str, float]:
        """PPO's update, then the perturbation and the decay; adds levy_beta and levy_lambda (the values used
        for this jump) and levy_step_abs_mean (mean |delta theta| over all parameter elements)."""
        metrics = super().update(batch)
        metrics["levy_beta"] = self.beta
        metrics["levy_lambda"] = self.levy_lambda
        metrics["levy_step_abs_mean"] = self.perturb()
        if self.levy.decay_target == "scale":
            self.beta *= self.levy.decay_rate
        else:
            self.levy_lambda = max(self.levy_lambda * self.levy.decay_rate, self.levy.lambda_min)
        return metrics

    def draw_steps(self, shape: torch.Size) -> torch.Tensor:
        """Clipped unit steps clip(L) for one parameter, float64 on the CPU, from the noise generator."""
        if self.noise == "levy":
            steps = mantegna_steps(shape, self.levy_lambda, self.noise_generator, dtype=torch.float64)
        else:
            steps = gaussian_steps(shape, self.noise_generator, dtype=torch.float64)
        return steps.clamp_(-self.levy.clip, self.levy.clip)

    @torch.no_grad()
    def perturb(self) -> float:
        """Add beta * clip(L) to every parameter, in ``model.parameters()`` order; returns mean |delta|."""
        total = 0.0
        count = 0
        for parameter in self.model.parameters():
            delta = (self.draw_steps(parameter.shape) * self.beta).to(parameter.device, parameter.dtype)
            parameter.add_(delta)
            total += float(delta.abs().sum())
            count += parameter.numel()
        return total / max(count, 1)

    def state_dict(self) -> dict[str, Any]:
        """PPO's state plus beta, lambda and the noise generator's state."""
        state = super().state_dict()
        state.update(
            beta=self.beta, levy_lambda=self.levy_lambda, noise_generator=self.noise_generator.get_state()
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.beta = float(state["beta"])
        self.levy_lambda = float(state["levy_lambda"])
        self.noise_generator.set_state(state["noise_generator"].clone())


def make_learner(
    algo: str, model: ActorCritic, ppo_cfg: PPOConfig, levy_cfg: LevyConfig | None, seed: int
) -> PPO:
    """The learner for ``algo``: "ppo", "lfppo" (Lévy jumps) or "ppo_gauss" (Gaussian jumps, same schedule)."""
    if algo == Algo.PPO:
        return PPO(model, ppo_cfg, seed)
    if algo in (Algo.LFPPO, Algo.PPO_GAUSS):
        levy = levy_cfg if levy_cfg is not None else LevyConfig()
        return LFPPO(model, ppo_cfg, levy, seed, noise="levy" if algo == Algo.LFPPO else "gauss")
    raise ConfigError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}", flag="--algo")
