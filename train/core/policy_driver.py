"""The ``policy`` driver: an :class:`~drivelog.train.core.policy.ActorCritic` choosing the ego's actions.

Two modes. ``greedy`` (the default of ``policy:<checkpoint>`` in ``drivelog record`` and for evaluation): the
most probable action, deterministic; its behaviour log-prob is logged as 0.0 because a deterministic policy
picks that action with probability 1 (what an off-policy learner must divide by). ``sample``: an action drawn
from the policy's distribution with a generator reseeded at every episode from (``sample_seed``,
episode seed), so an episode's actions depend only on the weights, the seeds and the observations; its
behaviour log-prob is log pi(a|s). Training rollouts sample. Both log the critic's value V(s) and
``policy_version`` (the number of PPO updates behind the weights).

The driver's ``name`` is "policy" and its ``version`` the first 12 hex digits of the weights'
:func:`~drivelog.train.core.policy.state_hash`, so a recorded run names the exact weights that drove it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from drivelog.errors import FormatError, NotFoundError
from drivelog.ingest.sim.drivers import Decision
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS, OBS_LAYOUTS
from drivelog.store.codec import Ego
from drivelog.train.core.policy import ActorCritic, load_checkpoint, state_hash
from drivelog.train.core.session_hints import policy_session

Mode = Literal["greedy", "sample"]
VERSION_DIGITS = 12


def episode_generator_seed(sample_seed: int, episode_seed: int) -> int:
    """Seed of the action-sampling generator of one episode: a 63-bit mix of both seeds (numpy SeedSequence)."""
    high, low = np.random.SeedSequence([sample_seed, episode_seed, 0x5A3]).generate_state(2, dtype=np.uint32)
    return (int(high) & 0x7FFF_FFFF) << 32 | int(low)


class PolicyDriver:
    """Drives the ego with ``model``; see the module docstring for the modes. Implements ``ingest``'s Driver."""

    name = "policy"
    controls = True

    def __init__(self, model: ActorCritic, *, policy_version: int, mode: Mode = "greedy",
                 sample_seed: int = 0, version: str | None = None,
                 session_hints: dict[str, object] | None = None) -> None:
        if mode not in ("greedy", "sample"):
            raise ValueError(f"mode must be 'greedy' or 'sample', got {mode!r}")
        if model.obs_dim != OBS_DIM or model.n_actions != N_ACTIONS:
            raise FormatError(f"policy has obs_dim {model.obs_dim} and {model.n_actions} actions; "
                              f"drivelog's ego needs {OBS_DIM} and {N_ACTIONS}")
        self.model = model.eval()
        self.session_hints = dict(session_hints or {})
        """The decision interval and action set the weights were trained with (from a checkpoint)."""
        self.mode: Mode = mode
        self.policy_version = int(policy_version)
        self.sample_seed = int(sample_seed)
        self.version = version or state_hash(model)[:VERSION_DIGITS]
        self._generator = torch.Generator().manual_seed(episode_generator_seed(self.sample_seed, 0))
        self._actor, self._critic = _tanh_mlp(model.actor), _tanh_mlp(model.critic)

    def reset(self, episode_seed: int) -> None:
        """Reseed the sampling generator for the episode with SUMO seed ``episode_seed``."""
        self._generator.manual_seed(episode_generator_seed(self.sample_seed, episode_seed))

    @torch.no_grad()
    def act(self, ego: Ego) -> Decision:
        """The action at ``ego.obs`` (read as float32, as recorded) with its log-prob (nats) and value."""
        obs = torch.from_numpy(np.asarray(ego.obs, dtype=np.float32))
        value = float(self._critic(obs)[0])
        logits = self._actor(obs)
        if self.mode == "greedy":
            return Decision(int(logits.argmax()), 0.0, value, self.policy_version)
        # Categorical's maths (log-softmax, then a multinomial draw from the probabilities) without its
        # per-call overhead, which costs as much as the simulation step itself at one row per tick.
        logprobs = torch.log_softmax(logits, dim=-1)
        action = int(torch.multinomial(logprobs.exp(), 1, generator=self._generator))
        return Decision(action, float(logprobs[action]), value, self.policy_version)

    @torch.no_grad()
    def value_of(self, obs: np.ndarray) -> float:
        """V(obs) for one float32 observation [OBS_DIM] (the bootstrap value of a truncated episode)."""
        return float(self._critic(torch.from_numpy(np.asarray(obs, dtype=np.float32)))[0])


def _tanh_mlp(seq: nn.Sequential) -> Callable[[torch.Tensor], torch.Tensor]:
    """``seq``'s forward pass as plain ``F.linear``/``tanh`` calls on its own weights: the same operations, so
    bit-identical results, without nn.Module's per-call overhead (half the cost at one row per tick).
    Falls back to ``seq`` itself for any other layout than Linear, Tanh, ..., Linear."""
    modules = list(seq)
    linear = modules[::2]
    if not (all(isinstance(m, nn.Linear) for m in linear) and all(isinstance(m, nn.Tanh) for m in modules[1::2])
            and len(modules) % 2 == 1):
        return seq
    layers: list[tuple[torch.Tensor, torch.Tensor]] = [(m.weight, m.bias) for m in linear]  # type: ignore[misc]
    last_weight, last_bias = layers[-1]

    def forward(x: torch.Tensor) -> torch.Tensor:
        for weight, bias in layers[:-1]:
            x = torch.tanh(F.linear(x, weight, bias))
        return F.linear(x, last_weight, last_bias)

    return forward


def model_from_state(state: Mapping[str, torch.Tensor], hidden: int) -> ActorCritic:
    """An ActorCritic for drivelog's ego (OBS_DIM inputs, N_ACTIONS outputs) holding the weights ``state``; a
    policy of an earlier observation (``shaping.OBS_LAYOUTS``) with its first layers widened to OBS_DIM, zero
    weights for the fields it never saw, so it computes what it did on the fields it knows."""
    state = dict(state)
    first = state.get("actor.0.weight")
    layout = OBS_LAYOUTS.get(int(first.shape[1])) if first is not None and first.ndim == 2 else None
    if layout is not None:
        columns = torch.tensor([OBS_FIELDS.index(name) for name in layout])
        for key in ("actor.0.weight", "critic.0.weight"):
            old = state[key]
            state[key] = old.new_zeros((old.shape[0], OBS_DIM)).index_copy_(1, columns, old)
    model = ActorCritic(OBS_DIM, N_ACTIONS, hidden)
    model.load_state_dict(state)
    return model


def hidden_of(state: Mapping[str, torch.Tensor]) -> int:
    """Hidden width of an ActorCritic state_dict (rows of the first actor layer)."""
    try:
        return int(state["actor.0.weight"].shape[0])
    except KeyError as exc:
        raise FormatError("checkpoint weights are not an ActorCritic (no actor.0.weight)") from exc


BUNDLED_POLICIES = {"urban-ppo": "urban-ppo.pt", "urban-lfppo": "urban-lfppo.pt"}
"""Policies shipped inside the package (``drivelog/train/policies/``): ``policy:urban-ppo`` drives one
(``urban-lfppo``: the same task, observation and budget trained by LFPPO)."""


def resolve_policy(path: str | os.PathLike[str]) -> Path:
    """``path`` itself when it exists; a bundled policy's file for its name (``urban-ppo``); else ``path``."""
    given = Path(path)
    if given.exists() or str(path) not in BUNDLED_POLICIES:
        return given
    return Path(__file__).parents[1] / "policies" / BUNDLED_POLICIES[str(path)]


def load_policy_driver(path: str | os.PathLike[str], *, mode: Mode = "greedy",
                       sample_seed: int = 0) -> PolicyDriver:
    """A policy driver from a checkpoint file (``policy:<checkpoint.pt>``); greedy unless told otherwise.

    Raises NotFoundError for a missing file and FormatError for one that is not a drivelog checkpoint of an
    ego policy. ``policy_version`` is the checkpoint's ``iteration`` (0 when it has none).
    """
    path = resolve_policy(path)
    try:
        payload: dict[str, Any] = load_checkpoint(path)
    except NotFoundError as exc:
        raise NotFoundError(f"no checkpoint at {path}", flag="--driver") from exc
    weights = payload["model"]
    try:
        model = model_from_state(weights, hidden_of(weights))
    except RuntimeError as exc:  # shape mismatch: a policy for another observation or action space
        first = (str(exc).strip().splitlines() or [""])[0]
        raise FormatError(f"{path}: not a drivelog ego policy ({first})") from exc
    return PolicyDriver(model, policy_version=int(payload.get("iteration", 0)), mode=mode,
                        sample_seed=sample_seed, version=str(payload["state_hash"])[:VERSION_DIGITS],
                        session_hints=policy_session(payload.get("config", {})))
