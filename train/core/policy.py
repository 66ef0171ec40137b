"""The actor-critic network, its weight hash, and checkpoint files.

A checkpoint is one ``.pt`` file written by :func:`save_checkpoint`: a dict with ``format`` ("drivelog.checkpoint"),
``format_version`` (1), ``model`` (the state_dict), ``config`` (plain data), ``versions`` (drivelog, torch),
``state_hash`` (:func:`state_hash` of ``model``) and the caller's ``extra`` keys. It holds tensors and plain data
only, so it loads with ``torch.load(weights_only=True)``: opening a checkpoint runs no pickled code.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.distributions import Categorical

from drivelog.errors import FormatError, NotFoundError
from drivelog.version import __version__

CHECKPOINT_FORMAT = "drivelog.checkpoint"
CHECKPOINT_VERSION = 1
_RESERVED_KEYS = ("format", "format_version", "model", "config", "versions", "state_hash")


def _linear(in_features: int, out_features: int, gain: float, generator: torch.Generator) -> nn.Linear:
    """A Linear layer with orthogonal weights of ``gain`` and zero bias, drawn from ``generator`` only."""
    layer = nn.utils.skip_init(nn.Linear, in_features, out_features)  # no draw from the global RNG
    nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(
    in_features: int, hidden: int, out_features: int, head_gain: float, generator: torch.Generator
) -> nn.Sequential:
    hidden_gain = 2.0**0.5
    return nn.Sequential(
        _linear(in_features, hidden, hidden_gain, generator),
        nn.Tanh(),
        _linear(hidden, hidden, hidden_gain, generator),
        nn.Tanh(),
        _linear(hidden, out_features, head_gain, generator),
    )


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs (two tanh hidden layers of ``hidden`` each) over a flat observation.

    Orthogonal init: gain sqrt(2) on hidden layers, 0.01 on the policy head (near-uniform first policy), 1.0 on
    the value head; biases zero. The init draws from a generator seeded with ``seed``, never the global RNG.
    Shapes: ``obs`` is [..., obs_dim] float; actions are [...] int64 in [0, n_actions); values are [...].
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: int, *, seed: int = 0) -> None:
        super().__init__()
        if obs_dim < 1 or n_actions < 1 or hidden < 1:
            raise ValueError(f"obs_dim, n_actions, hidden must be >= 1, got {obs_dim}, {n_actions}, {hidden}")
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.hidden = hidden
        generator = torch.Generator().manual_seed(seed)
        self.actor = _mlp(obs_dim, hidden, n_actions, 0.01, generator)
        self.critic = _mlp(obs_dim, hidden, 1, 1.0, generator)

    def dist(self, obs: torch.Tensor) -> Categorical:
        """The policy's action distribution at ``obs`` [..., obs_dim]; batch shape [...]."""
        return Categorical(logits=self.actor(obs))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """The critic's state value V(obs), shape [...]."""
        return self.critic(obs).squeeze(-1)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions for a rollout: (action [...] int64, log-prob [...] nats, value [...]); no gradients.

        Sampling uses ``torch.multinomial`` with ``generator`` (Categorical.sample would use the global RNG).
        """
        dist = self.dist(obs)
        flat_probs = dist.probs.reshape(-1, self.n_actions)
        action = torch.multinomial(flat_probs, 1, generator=generator).reshape(dist.batch_shape)
        return action, dist.log_prob(action), self.value(obs)

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log-prob of ``actions`` [...] nats, entropy [...] nats, value [...]) with gradients, for the update."""
        dist = self.dist(obs)
        return dist.log_prob(actions), dist.entropy(), self.value(obs)


def state_hash(model: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """SHA-256 (hex) over a state_dict in key order: each key, dtype, shape and the tensor's raw bytes.

    Two models hash equal exactly when their weights are bit-identical (device does not matter).
    """
    state = model.state_dict() if isinstance(model, nn.Module) else model
    digest = hashlib.sha256()
    for key, tensor in state.items():
        flat = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{key}|{flat.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    config: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> str:
    """Write ``model``'s weights, ``config`` and ``extra`` to ``path`` atomically; returns the weights' hash.

    ``config`` and ``extra`` must hold plain data and tensors only (they load with ``weights_only=True``).
    The file is written next to ``path`` and renamed over it, so a crash never leaves half a checkpoint.
    """
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(_RESERVED_KEYS))
    if clash:
        raise ValueError(f"extra keys {clash} are reserved in a checkpoint")
    weights = {key: tensor.detach().cpu().clone() for key, tensor in model.state_dict().items()}
    digest = state_hash(weights)
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "model": weights,
        "config": config,
        "versions": {"drivelog": __version__, "torch": str(torch.__version__)},
        "state_hash": digest,
        **extra,
    }
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".partial")
    torch.save(payload, partial)
    os.replace(partial, target)
    return digest


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, checking its format and its weights' hash.

    Raises NotFoundError when ``path`` does not exist, FormatError when it is not a readable drivelog
    checkpoint (not a torch file, wrong format or version, or weights that no longer match their hash).
    """
    target = Path(path)
    if not target.is_file():
        raise NotFoundError(f"no checkpoint at {target}", flag="--checkpoint")
    try:
        payload = torch.load(target, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors alike for a bad file
        first_line = (str(exc).strip().splitlines() or [""])[0]
        raise FormatError(
            f"{target} is not a readable torch checkpoint ({type(exc).__name__}: {first_line})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise FormatError(f"{target} is not a drivelog checkpoint (no format {CHECKPOINT_FORMAT!r})")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise FormatError(
            f"{target} has checkpoint format version {payload.get('format_version')!r}, "
            f"this drivelog reads {CHECKPOINT_VERSION}"
        )
    weights = payload.get("model")
    if not isinstance(weights, dict) or state_hash(weights) != payload.get("state_hash"):
        raise FormatError(f"{target}: the weights do not match their recorded state_hash")
    return payload
