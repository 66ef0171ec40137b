"""``DriveEnv``: the gymnasium API over one scenario session (one SUMO simulation).

An env starts its simulation at its first :meth:`DriveEnv.reset` and ends it at :meth:`DriveEnv.close`; libsumo
runs one per process, so resetting a second env while one is open raises
:class:`~drivelog.errors.SimulationBusyError` (use ``gymnasium.make_vec(..., vectorization_mode="async")``). One
:meth:`DriveEnv.step` is one decision held for ``decision_ticks`` ticks; observations are what the recorder logs
as ``ego.obs``, and ``reset(seed=s)`` plays SUMO episode seed ``s``. When SUMO takes the ego out on a held tick,
the episode ends there and the final observation repeats the decision tick's. In full: docs/training.md ("The
environment")."""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Self

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from drivelog.errors import ConfigError, SimulationBusyError, SimulationError
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig, Tick
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS
from drivelog.train.base.run_config import TRAIN_SESSION, train_session
from drivelog.train.base.seeds import MAX_EPISODE_SEED, TRAIN_RUN_SEEDS

_OBS_BOUNDS: dict[str, tuple[float, float]] = {
    "speed": (0.0, 2.5), "accel": (-10.0, 10.0), "speed_limit": (0.0, 2.5), "route_progress": (0.0, 1.0),
    "route_remaining": (0.0, 1.0), "lane_index": (0.0, 3.0), "can_left": (0.0, 1.0), "can_right": (0.0, 1.0),
    "has_leader": (0.0, 1.0), "leader_gap": (-1.0, 1.0), "leader_rel_speed": (-3.0, 3.0), "ttc": (0.0, 1.0),
    "tls_distance": (-1.0, 1.0), "tls_red": (0.0, 1.0), "tls_yellow": (0.0, 1.0), "tls_green": (0.0, 1.0),
    "tls_none": (0.0, 1.0), "x": (-2.0, 2.0), "y": (-2.0, 2.0), "heading_sin": (-1.0, 1.0),
    "heading_cos": (-1.0, 1.0), "tls_change": (0.0, 2.0), "foe_yield": (0.0, 1.0),
    "foe_ego_distance": (-2.0, 1.0), "foe_time": (-1.0, 1.0), "tls_eta": (0.0, 1.0), "stop_decel": (0.0, 1.0),
    "foe_clear": (-1.0, 1.0), "ego_reach": (-1.0, 1.0), "ego_clear": (-1.0, 1.0), "turn_foe_time": (0.0, 1.0),
    "turn_foes": (0.0, 1.0), "turn_distance": (0.0, 1.0),
}
"""Bounds of each observation field, from its normalisation (``shaping.observe``) with a margin; the
``actor*_dx/dy`` offsets are clipped to [-1, 1], ``actor*_rel_speed`` is a speed difference / 20 m/s."""


def obs_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 arrays [OBS_DIM] of the observation space, in ``OBS_FIELDS`` order."""
    low, high = [], []
    for name in OBS_FIELDS:
        if name in _OBS_BOUNDS:
            lo, hi = _OBS_BOUNDS[name]
        else:  # actor{k}_dx / _dy / _rel_speed
            lo, hi = (-3.0, 3.0) if name.endswith("rel_speed") else (-1.0, 1.0)
        low.append(lo)
        high.append(hi)
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """A training environment: scenario, episode length and reward."""

    scenario: str = "urban"
    """Scenario name (see ``drivelog scenarios``)."""
    session: SessionConfig = TRAIN_SESSION
    """The episodes' settings: length (``max_steps``; 2,000 ticks = 100 s is the success time limit), decision
    interval, action set, reward, recorded radius, and ``assist``, the probability that an episode is assisted
    (SUMO stops the ego for red lights and keeps it behind leaders; 0, the default, is the real task)."""

    @classmethod
    def of(cls, scenario: str = "urban", **session: Any) -> EnvConfig:
        """An env config from ``SessionConfig`` field values (``reward`` may be a preset name), the rest
        ``TRAIN_SESSION``'s: ``EnvConfig.of("urban", max_steps=600, decision_ticks=5)``; what
        ``gymnasium.make``'s keyword arguments go through."""
        return cls(scenario=scenario, session=train_session(**session))

    def __post_init__(self) -> None:
        get_scenario(self.scenario)  # NotFoundError naming --scenario
        if self.session.max_steps < 2:
            raise ConfigError(f"max_steps must be >= 2, got {self.session.max_steps}", flag="--max-steps")


class DriveEnv(gym.Env[np.ndarray, np.int64]):
    """One ego in a SUMO scenario as a gymnasium environment. Call :meth:`close` (or use ``with``) when done.

    ``info`` holds ``episode_seed``, ``step`` (ticks since reset),
    ``outcome`` ("" while running; success, collision, timeout, red_light or stalled at the end) and, at the
    end, ``metrics`` (the episode's ``EpisodeMetrics`` as a dict). ``last_tick`` is the session's full
    :class:`~drivelog.ingest.sim.session.Tick` (actors, lights, events) for callers that want more.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - declared so by gymnasium.Env

    def __init__(self, config: EnvConfig = EnvConfig(), *, networks_dir: Path | None = None) -> None:
        self.config = config
        self.observation_space = spaces.Box(*obs_bounds(), shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._networks_dir = networks_dir or Path(tempfile.gettempdir()) / "drivelog-networks"
        self._session: Session | None = None  # the simulation, started by the first reset
        self._closed = False
        self._episode = -1
        self._episode_seed = -1
        self.last_tick: Tick | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: SUMO episode seed ``seed``, or one drawn from ``np_random`` when None."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, TRAIN_RUN_SEEDS * 1000))
        if not 0 <= seed <= MAX_EPISODE_SEED:
            raise ConfigError(f"episode seed must be in [0, {MAX_EPISODE_SEED}], got {seed}", flag="--seed")
        self._episode += 1
        self._episode_seed = seed
        tick = self._require_session().begin_episode(self._episode, seed, controlled=True)
        self.last_tick = tick
        return self._obs(tick), self._info(tick)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        """Hold ``action`` for ``decision_ticks`` ticks (or until the episode ends); returns (obs, summed
        reward, terminated, truncated, info) of the last tick."""
        if self.last_tick is None or self.last_tick.done:
            raise SimulationError("step() called without a running episode; call reset() first")
        if not self.action_space.contains(action):
            raise ConfigError(f"action must be an int in [0, {N_ACTIONS}), got {action!r}")
        session, reward, act = self._require_session(), 0.0, int(action)
        self.last_tick.ego.action, self.last_tick.ego.action_held = act, False
        tick, held, last = self.last_tick, None, self.config.session.decision_ticks - 1
        for k in range(last + 1):
            raw = session.step_raw(act, observe=k == last, lean=k < last)  # held ticks' records go unread
            reward += raw.record.reward if raw.record is not None else 0.0  # the tick's reward (assemble's ego.reward)
            if k < last and raw.outcome is None:
                held = raw  # not built
                continue
            if raw.ego_state is None and held is not None:  # the ego left: its last record is repeated, so built
                before = session.assemble(held, observe=False).ego
                before.action, before.action_held = act, True
                before.obs = tick.ego.obs  # held ticks are captured lean: the last observation is the decision's
            tick = session.assemble(raw, observe=k == last)
            break
        self.last_tick = tick
        ego = tick.ego
        return self._obs(tick), reward, bool(ego.terminated), bool(ego.truncated), self._info(tick)

    def close(self) -> None:
        """End the simulation (frees the process's one slot for another env); safe to call twice."""
        self._closed = True
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> Literal[False]:
        self.close()
        return False

    def _require_session(self) -> Session:
        """The env's session, its simulation started on first use (the first :meth:`reset`)."""
        if self._closed:
            raise SimulationError("the environment is closed")
        if self._session is None:
            scenario = get_scenario(self.config.scenario)
            session = Session(scenario, scenario.network(self._networks_dir), self.config.session)
            try:
                session.__enter__()
            except BaseException as exc:
                session.close()
                if isinstance(exc, SimulationBusyError):
                    raise SimulationBusyError(
                        "another drivelog env or session is running a simulation in this process and libsumo "
                        "runs one per process: close the other env first, or give each env its own process "
                        "(gymnasium.make_vec(..., vectorization_mode=\"async\"))") from exc
                raise
            self._session = session
        return self._session

    @staticmethod
    def _obs(tick: Tick) -> np.ndarray:
        # float32, exactly the values a recording stores (packed repeated float on the wire)
        return np.asarray(tick.ego.obs, dtype=np.float32)

    def _info(self, tick: Tick) -> dict[str, Any]:
        info: dict[str, Any] = {"episode_seed": self._episode_seed, "step": int(tick.ego.step),
                                "outcome": tick.outcome or ""}
        if tick.metrics is not None:
            info["metrics"] = {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                               for k, v in tick.metrics.to_dict().items()}
        return info
