"""``dataset check``: drive a dataset's actions back through SUMO and see whether its episodes come out as recorded.

Reading order: :class:`CheckConfig`, :func:`check_dataset` (dataset -> its runs' provenance and recorded ego path
-> one re-simulation per run -> one :class:`EpisodeCheck` per episode -> ``tables/dataset_checks/<name>.parquet``),
:func:`compare` (one episode: recorded vs re-simulated).

An episode is a pure function of (scenario, episode seed, session settings, the actions): the session loads SUMO
afresh for every episode with the traffic ``plan_episode`` derives from the seed (as ``eval --replay`` relies
on). So each episode of the dataset is re-simulated from its run's scenario, run seed, episode number and
recorded session settings (with the dataset's decision interval, action set and lane changes), a
:class:`~drivelog.ingest.sim.drivers.ReplayDriver` playing the dataset's ``action`` column at its decision ticks:
the driver's own actions where the recording holds them (``decided``), the inference rule's labels otherwise.
SUMO does not drive the re-simulated ego: the actions do, through the session's controllers, as for a policy.

An episode is **reproduced** when the re-simulation ends with the recorded outcome and the ego stays within
``max_distance_m`` (default 5 m) of its recorded position at every tick both drives have (the distance between
the recorded and re-simulated ``ego.x_m, y_m`` at the same episode tick). **Label fidelity** is the share of
episodes reproduced. A policy's own rollouts replayed with their recorded actions reproduce exactly (distance 0);
a label sequence that does not explain the recorded motion drives the ego elsewhere.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import ConfigError, FormatError, NotFoundError, UsageError
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import ReplayDriver
from drivelog.ingest.sim.scenarios import episode_seed
from drivelog.ingest.sim.session import SessionConfig, Tick
from drivelog.store.home import Home, check_name
from drivelog.store.query import Store, open_store
from drivelog.store.tables import write_table
from drivelog.train.evaluation.stats import Interval, wilson

from .layout import Dataset, read_dataset

TABLE = "dataset_checks"
"""Folder under ``tables/`` (and the store's view) of the per-episode rows: ``tables/dataset_checks/<name>.parquet``."""
DEPART_M = 1.0
"""The re-simulated ego has *departed* from the recorded path once they are this far apart (m): where a wrong
label starts to show, usually seconds before the episode diverges past the threshold."""

SCHEMA = pa.schema([
    ("dataset", pa.string()), ("dataset_sha256", pa.string()), ("run_id", pa.string()), ("episode", pa.int64()),
    ("seed", pa.int64()), ("actions", pa.string()), ("decisions", pa.int64()), ("missing_actions", pa.int64()),
    ("recorded_outcome", pa.string()), ("resim_outcome", pa.string()), ("recorded_steps", pa.int64()),
    ("resim_steps", pa.int64()), ("max_distance_m", pa.float64()), ("threshold_m", pa.float64()),
    ("reproduced", pa.bool_()), ("diverged_step", pa.int64()), ("diverged_distance_m", pa.float64()),
    ("departed_step", pa.int64()), ("departed_action", pa.string()), ("departed_speed_mps", pa.float64()),
    ("departed_tls_distance_m", pa.float64()), ("departed_tls_state", pa.string()),
    ("departed_error_mps2", pa.float64()),
])
"""Columns of ``tables/dataset_checks/<name>.parquet`` (the store's ``dataset_checks`` view), one row per episode.
``actions``: ``recorded`` (the driver's own) or ``inferred`` (labels); ``missing_actions``: decision ticks the
re-simulation reached beyond the dataset's (the last action held); ``diverged_step``: the first tick farther than
``threshold_m`` apart, or where the earlier of the two drives ended when only the outcome differs (null when
reproduced); ``departed_*``: the first tick more than :data:`DEPART_M` apart, the dataset's action in effect
there (by name), the recorded speed, stop-line distance and light state (``r``, ``y``, ``G``...; empty: none
ahead) at that decision's tick and the inference rule's residual there (``infer_error_mps2``, NaN for a
driver's own action); all null when never."""


@dataclass(frozen=True, kw_only=True)
class CheckConfig:
    """One ``drivelog dataset check``."""

    name: str
    """Dataset name (datasets/<name>/)."""
    max_distance_m: float = 5.0
    """Largest distance (m) between the recorded and re-simulated ego at the same tick for a reproduced episode."""
    overwrite: bool = False
    """Replace an existing ``tables/dataset_checks/<name>.parquet``."""

    def __post_init__(self) -> None:
        check_name(self.name, flag="NAME", what="dataset name")
        if not (math.isfinite(self.max_distance_m) and self.max_distance_m > 0):
            raise ConfigError(f"the distance must be a positive number of metres, got {self.max_distance_m}",
                              flag="--max-distance")


@dataclass(frozen=True, slots=True)
class EpisodeCheck:
    """One episode: its recorded and re-simulated outcome and how far apart the two egos went (:data:`SCHEMA`)."""

    run_id: str
    episode: int
    seed: int
    actions: str
    decisions: int
    missing_actions: int
    recorded_outcome: str
    resim_outcome: str
    recorded_steps: int
    resim_steps: int
    max_distance_m: float
    threshold_m: float
    reproduced: bool
    diverged_step: int | None
    diverged_distance_m: float | None
    departed_step: int | None
    departed_action: str | None
    departed_speed_mps: float | None
    departed_tls_distance_m: float | None
    departed_tls_state: str | None
    departed_error_mps2: float | None


@dataclass(frozen=True)
class CheckResult:
    name: str
    episodes: list[EpisodeCheck]
    path: Path

    @property
    def fidelity(self) -> Interval:
        """Share of episodes reproduced, Wilson 95%."""
        return wilson(sum(e.reproduced for e in self.episodes), len(self.episodes))

    def outcomes(self) -> Counter[tuple[str, str]]:
        """(recorded outcome, re-simulated outcome) -> episodes."""
        return Counter((e.recorded_outcome, e.resim_outcome) for e in self.episodes)

    def worst(self, n: int) -> list[EpisodeCheck]:
        """The ``n`` episodes farthest from their recording: not reproduced first, of those another outcome
        first, then by the largest distance."""
        return sorted(self.episodes, key=lambda e: (e.reproduced, e.recorded_outcome == e.resim_outcome,
                                                    -e.max_distance_m, e.run_id, e.episode))[:n]


@dataclass(frozen=True)
class _Recorded:
    """One recorded episode as the store has it: outcome, steps and the ego's path by tick."""

    outcome: str
    steps: int
    xy: np.ndarray
    """[ticks, 2] ego x_m, y_m by episode tick (NaN where a tick is missing)."""
    speed_mps: np.ndarray
    tls_distance_m: np.ndarray
    tls_state: list[str]


def check_dataset(home: Home, config: CheckConfig) -> CheckResult:
    """Re-simulate every episode of ``config.name`` with its actions and compare (module docstring)."""
    ds = read_dataset(home, config.name)
    target = home.tables / TABLE / f"{config.name}.parquet"
    if target.exists() and not config.overwrite:
        raise UsageError(f"a check of {config.name!r} exists in {home.tables / TABLE}; give --overwrite to "
                         "replace it", flag="--overwrite")
    names = list(ds.manifest["actions"])
    groups: dict[str, list[tuple[int, slice]]] = {}
    for run_id, episode, rows in ds.episodes():
        groups.setdefault(run_id, []).append((episode, rows))
    runs = {r["run_id"]: r for r in ds.manifest["runs"]}
    checks: list[EpisodeCheck] = []
    with open_store(home) as store:
        recorded = {run_id: _recorded(store, run_id, [e for e, _ in eps]) for run_id, eps in groups.items()}
        sessions = {run_id: _session(store, run_id, ds) for run_id in groups}
    for run_id, eps in groups.items():
        resim = _resimulate(home, ds, runs[run_id], sessions[run_id], eps)
        for episode, rows in eps:
            checks.append(compare(run_id, episode, ds, rows, recorded[run_id][episode], resim[episode], names,
                                  config.max_distance_m))
    table = pa.Table.from_pylist([{"dataset": config.name, "dataset_sha256": _sha(ds), **dataclasses.asdict(c)}
                                  for c in checks], schema=SCHEMA)
    write_table(table, target)
    return CheckResult(config.name, checks, target)


def _sha(ds: Dataset) -> str:
    return str(ds.manifest.get("files", {}).get("transitions", {}).get("sha256", ""))


def _session(store: Store, run_id: str, ds: Dataset) -> SessionConfig:
    """The run's recorded session settings with the dataset's decision interval, action set and lane changes."""
    rows = store.sql("SELECT info_json FROM runs WHERE run_id = ?", [run_id]).to_pylist()
    if not rows:
        raise NotFoundError(f"run {run_id} of dataset {ds.name!r} is not in the store (index it, or rebuild the "
                            "dataset)", flag="NAME")
    try:
        session = SessionConfig.from_dict(json.loads(rows[0]["info_json"] or "{}").get("session", {}))
    except FormatError as exc:
        raise FormatError(f"run {run_id}: {exc}") from None
    return dataclasses.replace(session, decision_ticks=int(ds.manifest["decision_ticks"]),
                               action_set=str(ds.manifest["action_set"]), lane_changes=ds.session.lane_changes)


def _recorded(store: Store, run_id: str, episodes: Sequence[int]) -> dict[int, _Recorded]:
    ends = {r["episode"]: r for r in store.sql(
        "SELECT episode, outcome, steps FROM episodes WHERE run_id = ? AND episode IN (SELECT unnest(?))",
        [run_id, list(episodes)]).to_pylist()}
    ego = store.sql("SELECT episode, step, x_m, y_m, speed_mps, tls_distance_m, tls_state FROM ego WHERE run_id = ? AND "
                    "episode IN (SELECT unnest(?)) ORDER BY episode, step", [run_id, list(episodes)]).to_pydict()
    out: dict[int, _Recorded] = {}
    eps, steps = np.asarray(ego["episode"], np.int64), np.asarray(ego["step"], np.int64)
    for k in episodes:
        if k not in ends or not (eps == k).any():
            raise NotFoundError(f"episode {k} of run {run_id} is not in the store (run drivelog index)", flag="NAME")
        mine = eps == k
        n = int(steps[mine].max()) + 1
        xy = np.full((n, 2), np.nan)
        xy[steps[mine], 0] = np.asarray(ego["x_m"], float)[mine]
        xy[steps[mine], 1] = np.asarray(ego["y_m"], float)[mine]
        speed, tls = np.full(n, np.nan), np.full(n, np.nan)
        speed[steps[mine]] = np.asarray(ego["speed_mps"], float)[mine]
        tls[steps[mine]] = np.asarray(ego["tls_distance_m"], float)[mine]
        state = [""] * n
        for s, light in zip(steps[mine].tolist(), np.asarray(ego["tls_state"], object)[mine].tolist()):
            state[s] = str(light or "")
        out[k] = _Recorded(str(ends[k]["outcome"]), int(ends[k]["steps"]), xy, speed, tls, state)
    return out


@dataclass
class _Resimulated:
    outcome: str = ""
    steps: int = 0
    xy: list[tuple[int, float, float]] = dataclasses.field(default_factory=list)
    missing: int = 0


def _resimulate(home: Home, ds: Dataset, run: dict[str, Any], session: SessionConfig,
                episodes: Sequence[tuple[int, slice]]) -> dict[int, _Resimulated]:
    """Drive the episodes of one run with the dataset's actions (no file is written); episode -> what happened."""
    seeds, step, action = ds.array("seed"), ds.array("step"), ds.array("action")
    run_seed = int(run["seed"])
    plans: dict[int, dict[int, int]] = {}
    for k, rows in episodes:
        seed = int(seeds[rows][0])
        if seed != episode_seed(run_seed, k):
            raise FormatError(f"episode {k} of run {run['run_id']} has seed {seed}, not {episode_seed(run_seed, k)}: "
                              "it cannot be re-simulated by seed")
        plans[seed] = dict(zip(step[rows].tolist(), action[rows].tolist(), strict=True))
    driver = ReplayDriver(plans, version=_sha(ds)[:12] or "1")
    out: dict[int, _Resimulated] = {k: _Resimulated() for k, _ in episodes}

    def on_tick(tick: Tick) -> None:
        out[tick.ego.episode].xy.append((tick.ego.step, tick.ego.x_m, tick.ego.y_m))

    config = RunConfig(scenario=str(run["scenario"]), driver="replay", seed=run_seed, episodes=len(episodes),
                       only_episodes=tuple(k for k, _ in episodes), session=session)
    summary = Recorder(home.ensure_writable(), config, driver, write_mcap=False, on_tick=on_tick).record()
    for e in summary.episodes:
        out[e.episode].outcome, out[e.episode].steps = e.metrics.outcome, e.metrics.steps
        out[e.episode].missing = driver.missing.get(e.seed, 0)
    return out


def compare(run_id: str, episode: int, ds: Dataset, rows: slice, recorded: _Recorded, resim: _Resimulated,
            names: Sequence[str], threshold_m: float) -> EpisodeCheck:
    """One episode's :class:`EpisodeCheck`: the distance at every tick both drives have, the outcomes."""
    sim = np.full((max(len(recorded.xy), 1 + max((s for s, _, _ in resim.xy), default=0)), 2), np.nan)
    for s, x, y in resim.xy:
        sim[s] = (x, y)
    n = min(len(recorded.xy), len(sim))
    dist = np.hypot(*(recorded.xy[:n] - sim[:n]).T)
    both = np.isfinite(dist)
    max_m = float(dist[both].max()) if both.any() else math.inf
    over = np.flatnonzero(both & (dist > threshold_m))
    same = recorded.outcome == resim.outcome
    reproduced = same and not len(over) and both.any()
    diverged = None if reproduced else int(over[0]) if len(over) else min(recorded.steps, resim.steps)
    departed = np.flatnonzero(both & (dist > DEPART_M))
    steps, actions = ds.array("step")[rows], ds.array("action")[rows]
    dep: dict[str, Any] = dict.fromkeys(("departed_step", "departed_action", "departed_speed_mps",
                                         "departed_tls_distance_m", "departed_tls_state", "departed_error_mps2"))
    if len(departed):
        at = int(departed[0])
        i = max(int(np.searchsorted(steps, at, side="right")) - 1, 0)  # the decision in effect at that tick
        t = int(steps[i])
        dep = {"departed_step": at, "departed_action": names[int(actions[i])],
               "departed_speed_mps": _finite(recorded.speed_mps, t),
               "departed_tls_distance_m": _finite(recorded.tls_distance_m, t),
               "departed_tls_state": recorded.tls_state[t] if t < len(recorded.tls_state) else None,
               "departed_error_mps2": _finite(ds.array("infer_error_mps2")[rows].astype(float), i)}
    decided = ds.array("decided")[rows]
    return EpisodeCheck(
        run_id=run_id, episode=episode, seed=int(ds.array("seed")[rows][0]),
        actions="recorded" if decided.all() else "inferred" if not decided.any() else "mixed",
        decisions=int(rows.stop - rows.start), missing_actions=resim.missing, recorded_outcome=recorded.outcome,
        resim_outcome=resim.outcome, recorded_steps=recorded.steps, resim_steps=resim.steps,
        max_distance_m=round(max_m, 3), threshold_m=threshold_m, reproduced=bool(reproduced),
        diverged_step=diverged, diverged_distance_m=None if diverged is None or diverged >= n or not both[diverged]
        else round(float(dist[diverged]), 3), **dep)


def _finite(values: np.ndarray, k: int) -> float | None:
    return float(values[k]) if k < len(values) and math.isfinite(values[k]) else None


def report_lines(result: CheckResult, worst: int = 5) -> list[str]:
    """What ``dataset check`` prints: the fidelity, the outcome pairs, the worst episodes."""
    f = result.fidelity
    n_ok = sum(e.reproduced for e in result.episodes)
    threshold = result.episodes[0].threshold_m if result.episodes else math.nan
    lines = [f"label fidelity {f.fmt()} (Wilson 95%): {n_ok} of {f.n} episodes reproduced (same outcome, ego "
             f"within {threshold:g} m at every tick)",
             f"same outcome {sum(e.recorded_outcome == e.resim_outcome for e in result.episodes)} of {f.n}; "
             f"outcomes (recorded -> re-simulated):"]
    for (a, b), count in sorted(result.outcomes().items()):
        lines.append(f"  {a} -> {b}: {count}")
    bad = [e for e in result.worst(worst) if not e.reproduced]
    if bad:
        lines.append(f"worst episodes ({len(bad)} of {f.n - n_ok} not reproduced):")
    for e in bad:
        where = f"diverged at tick {e.diverged_step}" + (
            f" ({e.diverged_distance_m:.1f} m)" if e.diverged_distance_m is not None else "")
        dep = "" if e.departed_step is None else (
            f"; departed at tick {e.departed_step} under {e.departed_action!r} (recorded "
            f"{_num(e.departed_speed_mps)} m/s, light {e.departed_tls_state or 'none'} "
            f"{_num(e.departed_tls_distance_m)} m ahead, rule residual {_num(e.departed_error_mps2)} m/s2)")
        lines.append(f"  {e.run_id} episode {e.episode}: {e.recorded_outcome} -> {e.resim_outcome}, {where}, max "
                     f"{e.max_distance_m:.1f} m{dep}")
    return lines


def _num(v: float | None) -> str:
    return "none" if v is None or not math.isfinite(v) else f"{v:.1f}"
