"""Ego drivers: who chooses the ego's action each tick.

``idm`` and ``sumo``: SUMO drives the ego itself (no actions), with the Intelligent Driver Model (``idm``) or
Krauss, SUMO's default and the background traffic's model (``sumo``), for car following and LC2013 for lane
changes. ``random``: uniform random actions through the same interface a policy uses. ``action:<name>``: one
action held for the whole episode (the trivial baseline beside a policy). ``policy:<checkpoint>``: a trained
policy; the loader is provided by a higher layer (``drivelog.train``) through :class:`PolicyLoader`, since
``ingest`` must not import ``train``.
:class:`ReplayDriver` plays given action sequences back (a dataset's, to check its labels).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from drivelog.errors import UsageError
from drivelog.ingest.sim.shaping import ACTION_SETS, N_ACTIONS
from drivelog.store.codec import Ego


@dataclass(frozen=True, slots=True)
class Decision:
    """A driver's choice at one tick: the action index and, for policies, its log-prob, value and version."""

    action: int
    logprob: float = math.nan
    value: float = math.nan
    policy_version: int = -1


class Driver(Protocol):
    """Chooses actions for the ego. ``controls`` False means SUMO drives and :meth:`act` is never called."""

    name: str
    controls: bool
    session_hints: dict[str, object]
    """Session settings the driver's actions assume (a policy's decision interval and action set); a
    recorder applies them unless told otherwise. Empty for drivers that work under any."""

    @property
    def version(self) -> str:
        """What the driver is, precisely: a model name, or a policy's weights hash."""

    def reset(self, episode_seed: int) -> None: ...

    def act(self, ego: Ego) -> Decision: ...


class SumoDriver:
    """SUMO drives the ego with its own models: Krauss car following (SUMO's default), LC2013 lane changes.
    The session gives the ego :attr:`car_follow_model` (``Session.begin_episode``)."""

    name, version, controls = "sumo", "Krauss", False
    car_follow_model = "Krauss"
    """SUMO's name of the ego's car-following model (a vType's ``carFollowModel``)."""
    session_hints: dict[str, object] = {}  # noqa: RUF012 - read-only

    def reset(self, episode_seed: int) -> None:
        pass

    def act(self, ego: Ego) -> Decision:
        raise AssertionError(f"{type(self).__name__} does not choose actions")


class IdmDriver(SumoDriver):
    """SUMO drives the ego with the Intelligent Driver Model (``carFollowModel="IDM"``), LC2013 lane changes."""

    name, version = "idm", "IDM"
    car_follow_model = "IDM"


def car_follow_model(driver: Driver) -> str | None:
    """The car-following model SUMO drives ``driver``'s ego with; None for a driver that chooses actions (the
    ego keeps SUMO's default, used only where SUMO's safe speed applies: assisted episodes)."""
    return driver.car_follow_model if isinstance(driver, SumoDriver) else None


class RandomDriver:
    """Uniform random actions, seeded per episode so a run is repeatable."""

    name, version, controls = "random", "1", True
    session_hints: dict[str, object] = {}  # noqa: RUF012 - read-only

    def __init__(self) -> None:
        self._rng = np.random.default_rng(0)

    def reset(self, episode_seed: int) -> None:
        self._rng = np.random.default_rng(episode_seed)

    def act(self, ego: Ego) -> Decision:
        return Decision(int(self._rng.integers(N_ACTIONS)), logprob=-math.log(N_ACTIONS))


class ReplayDriver:
    """Plays given action sequences back: at each decision tick the action recorded (or labelled) for that
    episode tick. For re-simulating a dataset's episodes (``drivelog dataset check``), never from the command line.

    ``actions``: episode seed -> {decision tick (``ego.step``) -> action index}. A decision tick the sequence
    has no action for (the re-simulated episode outlasts the recorded one) holds the last action given and is
    counted in :attr:`missing`.
    """

    name, controls = "replay", True
    session_hints: dict[str, object] = {}  # noqa: RUF012 - read-only

    def __init__(self, actions: dict[int, dict[int, int]], *, version: str = "1") -> None:
        self.actions, self.version = actions, version
        self.missing: dict[int, int] = {}
        """episode seed -> decision ticks played without an action of their own."""
        self._episode: dict[int, int] = {}
        self._seed, self._last = -1, 0

    def reset(self, episode_seed: int) -> None:
        if episode_seed not in self.actions:
            raise UsageError(f"no actions to replay for episode seed {episode_seed}")
        self._episode, self._seed, self._last = self.actions[episode_seed], episode_seed, 0
        self.missing[episode_seed] = 0

    def act(self, ego: Ego) -> Decision:
        action = self._episode.get(ego.step)
        if action is None:
            self.missing[self._seed] += 1
            action = self._last
        self._last = action
        return Decision(action, logprob=0.0)


PolicyLoader = Callable[[Path], Driver]
"""Builds a driver from a checkpoint path (filled by ``drivelog.train``)."""


class ConstantDriver:
    """One action for the whole episode (``action:<name>``): the baseline a learned policy has to beat. The name
    is an action of the ``skills`` set (``follow``, ``v100``...) or, failing that, of the first other set that
    has it, or ``<set>/<name>`` for that set's (``speed/v100``); the driver asks for that set
    (:attr:`session_hints`)."""

    name, controls = "action", True

    def __init__(self, action: str) -> None:
        wanted, _, name = action.rpartition("/")
        if wanted and wanted not in ACTION_SETS:
            raise UsageError(f"no action set {wanted!r}; choose one of: {', '.join(ACTION_SETS)}", flag="--driver")
        found = [(set_name, [a.name for a in actions].index(name)) for set_name, actions in ACTION_SETS.items()
                 if set_name == (wanted or set_name) and name in [a.name for a in actions]]
        if not found:
            names = sorted({a.name for s, actions in ACTION_SETS.items() if s == (wanted or s) for a in actions})
            raise UsageError(f"no action named {name!r}{f' in the {wanted} set' if wanted else ''}; choose one "
                             f"of: {', '.join(names)}", flag="--driver")
        self.version = action
        self.action_set, self.index = found[0]
        self.session_hints: dict[str, object] = {"action_set": self.action_set}

    def reset(self, episode_seed: int) -> None:
        pass

    def act(self, ego: Ego) -> Decision:
        return Decision(self.index, logprob=0.0)


BUILTIN_DRIVERS = ("idm", "sumo", "random")
"""Drivers that need no checkpoint (and ``action:<name>``)."""
DRIVER_SPECS = (*BUILTIN_DRIVERS, "action:<name>", "policy:<checkpoint.pt>")


def is_builtin(spec: str) -> bool:
    """A driver spec that needs no checkpoint: a built-in driver or ``action:<name>``."""
    return spec in BUILTIN_DRIVERS or spec.startswith("action:")


def make_driver(spec: str, policy_loader: PolicyLoader | None = None) -> Driver:
    """A driver from its command-line spec: ``idm``, ``sumo``, ``random``, ``action:<name>`` or ``policy:<path>``."""
    if spec == "idm":
        return IdmDriver()
    if spec == "sumo":
        return SumoDriver()
    if spec == "random":
        return RandomDriver()
    if spec.startswith("action:"):
        return ConstantDriver(spec.removeprefix("action:"))
    if spec.startswith("policy:"):
        path = Path(spec.removeprefix("policy:"))
        if not str(path):
            raise UsageError("policy driver needs a checkpoint: policy:<path.pt>", flag="--driver")
        if policy_loader is None:
            raise UsageError("policy drivers need drivelog.train, which is not wired here", flag="--driver")
        return policy_loader(path)
    raise UsageError(f"unknown driver {spec!r}; choose one of: {', '.join(DRIVER_SPECS)}", flag="--driver")
