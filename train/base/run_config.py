"""Configuration of a training run and of its sim source (no torch here, so ``drivelog --help`` stays fast).

Each :class:`TrainConfig` field is a ``drivelog train`` flag named after it (``episodes_per_iteration`` is
``--episodes-per-iteration``; ``actor_radius_m`` is ``--actor-radius`` as in ``drivelog record``); the field's
docstring is its ``--help``. The learner's own hyper-parameters are
:class:`~drivelog.train.core.config.PPOConfig` and :class:`~drivelog.train.core.config.LevyConfig`, whose
defaults are the paper's Table 1.
"""

from __future__ import annotations

import math
import os
import re
import socket
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from drivelog.errors import ConfigError
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.session_types import FLAT_KEYS
from drivelog.ingest.sim.shaping import reward_of, reward_preset
from drivelog.store.home import fresh_name
from drivelog.train.base.seeds import MAX_ENVS, TRAIN_RUN_SEEDS
from drivelog.train.core.config import ALGOS, LevyConfig, PPOConfig

SOURCE_KINDS = ("sim", "kafka", "replay:<run>")
TRAIN_SESSION = SessionConfig(reward=reward_preset("signal"))
"""The rollout episodes' settings by default: every ``SessionConfig`` default but the ``signal`` reward."""
TRAIN_SESSION_FIELDS = ("max_steps", "decision_ticks", "idle_ticks", "reward", "action_set", "guard",
                        "lane_changes", "actor_radius_m")
"""The session fields ``drivelog train`` has flags for."""
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_ACTOR_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def check_source_spec(spec: str) -> str:
    """Validate a ``--source`` value (``sim``, ``kafka``, ``replay:<run>``); returns it."""
    if spec in ("sim", "kafka") or (spec.startswith("replay:") and len(spec) > len("replay:")):
        return spec
    raise ConfigError(f"unknown source {spec!r}; choose one of: {', '.join(SOURCE_KINDS)}", flag="--source")


DEFAULT_TICKS = 1_000_000
"""The budget of a run that names none: env ticks (0.05 s each; 1M ticks took 11.6 minutes of training on the
2-core machine of docs/results.md, beside a second run; release r2's recipe)."""
MAX_TICKS = 10**12
"""Largest ``--ticks`` budget."""


def assist_at(start: float, until: float, share: float) -> float:
    """The curriculum's assist probability once ``share`` of the budget is spent: ``start`` falling linearly to 0
    at share ``until`` (and 0 from there on; ``until`` 0: no curriculum)."""
    if until <= 0 or share >= until:
        return 0.0
    return start * (1.0 - share / until)


@dataclass(frozen=True, kw_only=True)
class Budget:
    """A training run's budget: env ticks or iterations (exactly one). Every schedule (the learning rate's
    annealing, the curriculum) runs over the share of it spent, so the same budget and seed give the same
    weights on any machine; wall time is never an input (``--minutes`` only stops a run early)."""

    ticks: int | None = None
    iterations: int | None = None

    def __post_init__(self) -> None:
        if (self.ticks is None) == (self.iterations is None):
            raise ConfigError("give one budget: --ticks N or --iterations N", flag="--ticks")
        if self.ticks is not None and not 1 <= self.ticks <= MAX_TICKS:
            raise ConfigError(f"ticks must be in [1, {MAX_TICKS}], got {self.ticks}", flag="--ticks")
        if self.iterations is not None and self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}", flag="--iterations")

    def share(self, iterations_done: int, ticks_done: int) -> float:
        """The share spent after ``iterations_done`` iterations of ``ticks_done`` ticks in all, in [0, 1]."""
        if self.ticks is not None:
            return min(ticks_done / self.ticks, 1.0)
        assert self.iterations is not None
        return min(iterations_done / self.iterations, 1.0)

    def describe(self) -> str:
        return f"{self.ticks:,} ticks" if self.ticks is not None else f"{self.iterations} iterations"


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """The simulator source: ``episodes`` per iteration split over ``envs`` recorded runs."""

    home: Path
    """Data home the rollout runs are written to."""
    scenario: str
    train_run: str
    """Training run name; rollout run ids are ``<train_run>-i<iteration>-e<env>``."""
    seed: int
    """Training seed: run seeds and sampling seeds derive from it (``drivelog.train.base.seeds``)."""
    session: SessionConfig
    """Session of every rollout episode; its ``assist`` is replaced per iteration by the curriculum."""
    assist: float = 0.0
    """Curriculum: assist probability at the run's start ..."""
    assist_until: float = 0.0
    """... falling linearly to 0 once this share of the budget is spent (0: no curriculum)."""
    budget: Budget = Budget(iterations=1_000_000)
    """The run's budget: the curriculum runs over it, and nothing is prepared past it."""
    envs: int = 1
    episodes: int = 8
    threads: int = 1
    """torch threads per rollout process."""
    processes: bool | None = None
    """Run envs in worker processes; None means "when envs > 1". False runs them one after another here (the
    same tasks, so the same batches: a check that results do not depend on process timing)."""
    prepare_ahead: bool = True
    """In this process: open the next iteration's session and load its first episode while the learner updates
    (``sim._Prepared``); the same batches either way."""
    def __post_init__(self) -> None:
        if not 1 <= self.envs <= MAX_ENVS:
            raise ConfigError(f"envs must be in [1, {MAX_ENVS}], got {self.envs}", flag="--envs")
        if self.episodes < self.envs:
            raise ConfigError(f"episodes per iteration ({self.episodes}) must be >= envs ({self.envs})",
                              flag="--episodes-per-iteration")
        if -(-self.episodes // self.envs) > 999:
            raise ConfigError("at most 999 episodes per env and iteration", flag="--episodes-per-iteration")

    @property
    def env_episodes(self) -> tuple[int, ...]:
        """Episodes each env records per iteration: near-equal, the first ones get the remainder."""
        base, extra = divmod(self.episodes, self.envs)
        return tuple(base + (1 if e < extra else 0) for e in range(self.envs))

    def session_at(self, share: float) -> SessionConfig:
        """The rollout session once ``share`` of the budget is spent: ``session`` with the curriculum's assist
        probability."""
        return replace(self.session, assist=assist_at(self.assist, self.assist_until, share))

    @property
    def use_processes(self) -> bool:
        return self.envs > 1 if self.processes is None else self.processes


@dataclass(frozen=True, kw_only=True)
class StreamConfig:
    """The ``kafka`` and ``replay:<run>`` sources: batches of ``episodes`` whole episodes from a stream of ticks."""

    home: Path
    """Data home (the Kafka learner writes its consumed stream under ``consumed/``; replay ids resolve here)."""
    train_run: str
    """Training run name: the learner's consumer group, its actors' run-id prefix (``<train_run>+``), the
    consumed file's name."""
    episodes: int = 8
    """Episodes per batch (``--episodes-per-iteration``)."""
    max_policy_lag: int = 2
    """Drop an episode whose policy is more than this many updates behind the learner's."""
    replay_rate: float | None = None
    """Replay pace: 1.0 = 20 Hz ticks, None = as fast as possible."""
    idle_timeout_s: float = 300.0
    """The Kafka source fails when no tick of this run's actors arrives for this long (seconds)."""
    session: SessionConfig = field(default_factory=SessionConfig)
    """The learner's episode settings; the Kafka source publishes them with the weights for its actors."""


def train_session(**fields: Any) -> SessionConfig:
    """:data:`TRAIN_SESSION` with ``fields`` (``reward`` may be a preset name or a dict of weights):
    ``train_session(max_steps=60)``."""
    if "reward" in fields:
        fields["reward"] = reward_of(fields["reward"])
    return replace(TRAIN_SESSION, **fields)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run. Field ``foo_bar`` is the flag ``--foo-bar``; ``ppo`` and ``levy`` have their own."""

    algo: str = "ppo"
    """Learner: ppo, lfppo (PPO + Lévy-flight jumps) or ppo_gauss (Gaussian jumps, the ablation)."""
    scenario: str = "urban"
    """Scenario to train in (see drivelog scenarios)."""
    source: str = "sim"
    """Where batches come from: sim (SUMO here), kafka (actors), replay:<run> (a recording)."""
    ticks: int | None = None
    """Budget in env ticks (0.05 s each, every rollout tick counted): the learning rate and the curriculum run
    over it and the run ends at the first iteration boundary past it. The default budget when neither --ticks
    nor --iterations is given: 1,000,000 ticks. A resumed run keeps its budget unless one is given."""
    iterations: int | None = None
    """Budget in iterations (rollout + update) instead of ticks (small runs, tests, the paper's protocol)."""
    minutes: float = 0.0
    """A stop only: end the run early once its iterations' summed wall time passes this many minutes (0: none).
    It never changes a schedule, so a run it stops has the weights of the same run's earlier checkpoint."""
    seed: int = 1
    """Training seed: weights, shuffles, jumps, rollout traffic and action sampling derive from it."""
    envs: int = 2
    """Rollout envs: 1 runs in this process, K > 1 in K worker processes (one SUMO each)."""
    episodes_per_iteration: int = 16
    """Episodes recorded per iteration (split over the envs); the batch is all their decisions."""
    session: SessionConfig = TRAIN_SESSION
    """The rollout episodes' settings (``--max-steps``, ``--decision-ticks``, ``--idle-ticks``, ``--reward``,
    ``--action-set``, ``--actor-radius``: the flags of :data:`TRAIN_SESSION_FIELDS`, generated from
    ``SessionConfig``); its ``assist`` stays 0, the curriculum is ``assist`` below."""
    assist: float = 0.5
    """Curriculum: probability that a rollout episode is assisted (SUMO stops the ego for red lights and keeps
    it behind leaders) at the run's start, falling linearly to 0 at --assist-until. Evaluation never assists."""
    assist_until: float = 0.05
    """Share of the budget at which the curriculum's assistance reaches 0 (0: no curriculum)."""
    threads: int = 1
    """torch threads in the learner and in each rollout process."""
    curve_episodes: int = 0
    """The learning curve: greedy success on this many fixed val episodes (and SUMO's on the same ones) every
    --curve-every of the budget, stored on train_iterations (val_success); off the training clock and the
    budget (0: none; 50 is the release recipe's)."""
    curve_every: float = 0.1
    """Share of the budget between two curve evaluations (the last one is at the budget's end)."""
    init_temperature: float = 1.0
    """--init: the start checkpoint's action logits divided by this (its last actor layer scaled by 1/T): the
    same greedy actions, a policy that samples more widely. A behaviour clone is nearly deterministic (entropy
    0.2 nats of ln 8 = 2.08), and PPO from it explores little; 1 keeps the weights as they are."""
    run_name: str | None = None
    """Training run name (default <scenario>-<algo>-s<seed>-<UTC time>-<random>)."""
    index_after: bool = True
    """Index each iteration's rollout runs into the store's catalog when an indexer is wired."""
    max_policy_lag: int = 2
    """kafka and replay sources: use an episode only if its policy is at most this many updates behind the
    learner's (the logged log-probs correct the rest); older ones are dropped."""
    replay_rate: float | None = None
    """replay source: pace as 20 Hz x rate (1.0 = real time); max (the default) = as fast as possible."""
    idle_timeout_s: float = 300.0
    """kafka source: fail when no tick from this run's actors arrives for this many seconds."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    levy: LevyConfig = field(default_factory=LevyConfig)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown algorithm {self.algo!r}; choose one of {', '.join(ALGOS)}", flag="--algo")
        get_scenario(self.scenario)
        check_source_spec(self.source)
        _ = self.budget  # one budget, in range
        if not (math.isfinite(self.minutes) and self.minutes >= 0):
            raise ConfigError(f"minutes must be a number >= 0, got {self.minutes}", flag="--minutes")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}", flag="--seed")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}", flag="--threads")
        if self.session.assist:
            raise ConfigError("the session's assist is the curriculum's to set: give TrainConfig.assist instead",
                              flag="--assist")
        if not (0.0 <= self.assist <= 1.0 and 0.0 <= self.assist_until <= 1.0):
            raise ConfigError("assist and assist-until must be in [0, 1]", flag="--assist")
        if self.run_name is not None and not _RUN_NAME.fullmatch(self.run_name):
            raise ConfigError(f"run name {self.run_name!r} must be letters, digits, '.', '_' or '-'",
                              flag="--run-name")
        if not 0 <= self.curve_episodes <= 999:
            raise ConfigError(f"curve episodes must be in [0, 999], got {self.curve_episodes}",
                              flag="--curve-episodes")
        if not 0.0 < self.curve_every <= 1.0:
            raise ConfigError(f"curve every must be in (0, 1], got {self.curve_every}", flag="--curve-every")
        if not (math.isfinite(self.init_temperature) and 0.01 <= self.init_temperature <= 100.0):
            raise ConfigError(f"init temperature must be in [0.01, 100], got {self.init_temperature}",
                              flag="--init-temperature")
        self.sim_config(Path("."), "check")  # validates --max-steps, --actor-radius, --envs, --episodes-...
        if self.max_policy_lag < 0:
            raise ConfigError(f"max policy lag must be >= 0, got {self.max_policy_lag}", flag="--max-policy-lag")
        if self.replay_rate is not None and not (math.isfinite(self.replay_rate) and self.replay_rate > 0):
            raise ConfigError(f"replay rate must be a number > 0 or 'max', got {self.replay_rate}",
                              flag="--replay-rate")
        if not self.idle_timeout_s > 0:
            raise ConfigError(f"idle timeout must be > 0 s, got {self.idle_timeout_s}", flag="--idle-timeout")

    @property
    def budget(self) -> Budget:
        """The run's budget: ``ticks`` or ``iterations``, else :data:`DEFAULT_TICKS` ticks."""
        if self.ticks is None and self.iterations is None:
            return Budget(ticks=DEFAULT_TICKS)
        if self.ticks is not None and self.iterations is not None:
            raise ConfigError("give one budget, --ticks or --iterations, not both (--minutes may stop either "
                              "early)", flag="--ticks")
        return Budget(ticks=self.ticks, iterations=self.iterations)

    def sim_config(self, home_root: Path, train_run: str) -> SimConfig:
        """Config of the sim source for this run."""
        return SimConfig(home=home_root, scenario=self.scenario, train_run=train_run, seed=self.seed,
                         session=self.session, assist=self.assist, assist_until=self.assist_until,
                         envs=self.envs, episodes=self.episodes_per_iteration, threads=self.threads,
                         budget=self.budget)

    def stream_config(self, home_root: Path, train_run: str) -> StreamConfig:
        """Config of the kafka and replay sources for this run."""
        return StreamConfig(home=home_root, train_run=train_run, episodes=self.episodes_per_iteration,
                            max_policy_lag=self.max_policy_lag, replay_rate=self.replay_rate,
                            idle_timeout_s=self.idle_timeout_s, session=self.session)

    def make_run_name(self) -> str:
        """``run_name``, or a fresh ``<scenario>-<algo>-s<seed>-<UTC time>-<random>``."""
        return self.run_name or fresh_name(self.scenario, self.algo, f"s{self.seed}")

    def to_dict(self) -> dict[str, Any]:
        """Plain data (what checkpoints store as ``config``): the session's fields sit flat beside the run's,
        as in every checkpoint so far (``SessionConfig.to_flat``: with ``session_format``, ``reward`` a preset
        name where it is one; ``assist`` is the run's, the curriculum's)."""
        values = asdict(self)
        del values["session"]
        return {**values, **self.session.to_flat()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict`."""
        values = dict(data)
        legacy_assist = values.pop("assist_iterations", None)  # checkpoints before tick budgets
        if legacy_assist is not None and "assist_until" not in values:
            values["assist_until"] = min(1.0, legacy_assist / values["iterations"]) if values.get("iterations") else 0.0
        values["ppo"] = PPOConfig(**values.get("ppo", {}))
        values["levy"] = LevyConfig(**values.get("levy", {}))
        session = SessionConfig.from_flat(values)  # older checkpoints' keys mean what their format meant
        return cls(**{k: v for k, v in values.items() if k not in FLAT_KEYS}, session=session)


@dataclass(frozen=True, kw_only=True)
class ActorConfig:
    """One actor process. Field ``foo_bar`` is the flag ``--foo-bar``."""

    scenario: str = "urban"
    """Scenario to drive (see drivelog scenarios)."""
    seed: int | None = None
    """Actor seed: run k plays run seed f(seed, k) and samples actions from derived seeds (default: random)."""
    actor_id: str | None = None
    """Name in this actor's run ids, <train_run>+<actor_id>-r<k> (default: <host>-<pid>)."""
    episodes: int | None = None
    """Stop after this many episodes in total (default: until the learner finishes)."""
    episodes_per_run: int = 4
    """Episodes per recorded run; weights are refreshed before every episode, the learner only between runs."""
    session: SessionConfig = SessionConfig()
    """The episodes' length and recorded radius (``--max-steps``, ``--actor-radius``); the learner's weights
    message sets the rest (its decision interval, action set, stall rule and reward)."""
    train_run: str | None = None
    """Follow only this learner (default: the newest one publishing weights)."""
    until_idle_s: float | None = None
    """Stop when no new weights arrived for this many seconds (default: wait as long as it takes)."""
    write_mcap: bool = True
    """Also write each run's MCAP file into the home (--no-mcap: Kafka only)."""
    threads: int = 1
    """torch threads for the policy's forward passes."""

    def __post_init__(self) -> None:
        get_scenario(self.scenario)
        if self.seed is not None and not 0 <= self.seed < TRAIN_RUN_SEEDS:
            raise ConfigError(f"seed must be in [0, {TRAIN_RUN_SEEDS}), got {self.seed}", flag="--seed")
        if self.actor_id is not None and not _ACTOR_ID.fullmatch(self.actor_id):
            raise ConfigError(f"actor id {self.actor_id!r} must be 1-64 letters, digits, '.', '_' or '-'",
                              flag="--actor-id")
        if self.episodes is not None and self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}", flag="--episodes")
        if not 1 <= self.episodes_per_run <= 999:
            raise ConfigError("episodes per run must be in [1, 999]", flag="--episodes-per-run")
        if self.until_idle_s is not None and not self.until_idle_s > 0:
            raise ConfigError("--until-idle must be > 0 s", flag="--until-idle")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}", flag="--threads")

    @property
    def name(self) -> str:
        """``actor_id``, or ``<host>-<pid>`` made safe for run ids."""
        if self.actor_id:
            return self.actor_id
        host = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname().split(".")[0]) or "actor"
        return f"{host}-{os.getpid()}".lstrip("._-")[:64]

