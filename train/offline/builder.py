"""``dataset build``: a SQL selection of episodes -> decision transitions + a manifest under ``datasets/<name>/``.

Reading order: :class:`BuildConfig`, :func:`build_dataset` (select episodes -> check their runs -> one run's
ego rows at a time -> transitions -> files), :func:`run_transitions` (one run's ego rows -> transitions).

Transitions come from :class:`~drivelog.train.sources.rollout.TransitionCollector`, the learner's own pairing
of ego ticks into decisions (obs and action at a decision tick, the held ticks' summed reward, the end flags),
fed with the store's ego rows. Episodes whose driver chose no action (SUMO's ``idm``: action -1 on every tick)
are cut into decisions every ``decision_ticks`` ticks and labelled by :mod:`.inference`; their rows say
``decided = false``. Everything written is a function of the selected rows: same query, same runs, same bytes.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import ConfigError, FormatError, NotFoundError, UsageError
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS, session_actions
from drivelog.store.codec import FORMAT_VERSION as TELEMETRY_VERSION
from drivelog.store.codec import Ego
from drivelog.store.home import Home, check_name
from drivelog.store.query import Store, open_store
from drivelog.store.tables import STORE_VERSION, write_json, write_table
from drivelog.train.sources.rollout import TransitionCollector
from drivelog.version import __version__

from . import inference
from .layout import FORMAT, FORMAT_VERSION, MANIFEST, SCHEMA, TRANSITIONS, dataset_dir

EGO_COLUMNS = ("episode", "step", "obs", "action", "reward", "terminated", "truncated", "behaviour_logprob",
               "value", "action_held", "speed_mps", "speed_limit_mps", "leader_gap_m", "leader_speed_mps",
               "tls_distance_m")
"""The ego columns a dataset is built from."""


@dataclass(frozen=True, kw_only=True)
class BuildConfig:
    """One ``drivelog dataset build``."""

    name: str
    """Dataset name: the folder datasets/<name>/."""
    where: str
    """SQL condition over the store's episodes view selecting the episodes."""
    decision_ticks: int = SessionConfig.decision_ticks
    """Decision interval (ticks) of the transitions; a run whose driver decided at another interval is refused."""
    action_set: str = SessionConfig.action_set
    """Action set of the dataset's actions; the set actions are inferred in for drivers that chose none."""
    overwrite: bool = False
    """Replace an existing dataset of that name."""

    def __post_init__(self) -> None:
        check_name(self.name, flag="NAME", what="dataset name")
        if not self.where.strip():
            raise ConfigError("give a condition over the episodes view, e.g. \"driver = 'idm'\"", flag="--where")
        SessionConfig(decision_ticks=self.decision_ticks, action_set=self.action_set)  # names the flags


@dataclass(frozen=True)
class BuildResult:
    path: Path
    manifest: dict[str, Any]


def build_dataset(home: Home, config: BuildConfig) -> BuildResult:
    """Build ``config.name`` from the store of ``home`` (see the module docstring); returns its folder."""
    folder = dataset_dir(home, config.name)
    if (folder / MANIFEST).exists() and not config.overwrite:
        raise UsageError(f"dataset {config.name!r} exists in {folder}; give --overwrite to replace it",
                         flag="--overwrite")
    with open_store(home) as store:
        if not store.indexed:
            raise NotFoundError(f"no indexed runs in {home.root}: run drivelog index first", flag="--home")
        episodes = _select(store, config.where)
        runs = _runs(store, home, sorted({e["run_id"] for e in episodes}))
        reward = _common_reward(runs)
        guard, lanes = _common(runs, "guard", "guards"), _common(runs, "lane_changes", "lane changes")
        parts, infos = [], []
        for run in runs:
            mine = [e for e in episodes if e["run_id"] == run["run_id"]]
            ego = store.sql(f"SELECT {', '.join(EGO_COLUMNS)} FROM ego WHERE run_id = ? AND episode IN "
                            "(SELECT unnest(?)) ORDER BY episode, step",
                            [run["run_id"], [e["episode"] for e in mine]]).to_pydict()
            part = run_transitions(run, ego, {e["episode"]: e["seed"] for e in mine}, config)
            parts.append(part)
            infos.append(_run_entry(run, mine, part))
    table = pa.concat_tables(parts) if parts else SCHEMA.empty_table()
    folder.mkdir(parents=True, exist_ok=True)
    size = write_table(table, folder / TRANSITIONS)
    manifest = _manifest(config, table, episodes, infos, reward, size, folder / TRANSITIONS)
    manifest["guard"], manifest["lane_changes"] = guard, lanes
    write_json(manifest, folder / MANIFEST)
    return BuildResult(folder, manifest)


def _select(store: Store, where: str) -> list[dict[str, Any]]:
    sql = f"SELECT run_id, episode, seed, outcome FROM episodes WHERE ({where}) ORDER BY run_id, episode"
    try:
        rows = store.sql(sql).to_pylist()
    except UsageError as exc:
        raise UsageError(f"bad condition {where!r}: {exc}", flag="--where") from exc
    if not rows:
        raise UsageError(f"no episode matches {where!r} (see: drivelog episodes)", flag="--where")
    return rows


def _runs(store: Store, home: Home, run_ids: Sequence[str]) -> list[dict[str, Any]]:
    rows = store.sql(
        "SELECT r.run_id, r.scenario, r.seed, r.driver, r.driver_name, r.driver_version, r.format_version, "
        "r.path, r.info_json, f.sha256 FROM runs r LEFT JOIN files f ON f.path = r.path "
        "WHERE r.run_id IN (SELECT unnest(?)) ORDER BY r.run_id", [list(run_ids)]).to_pylist()
    for row in rows:
        try:  # the session the run was recorded with (recordings of every format)
            row["session"] = SessionConfig.from_dict(json.loads(row.pop("info_json") or "{}").get("session", {}))
        except FormatError as exc:
            raise FormatError(f"run {row['run_id']}: {exc}") from None
        path = Path(row["path"])
        try:
            row["path"] = str(path.relative_to(home.root.resolve()))
        except ValueError:
            pass
    return rows


def _common_reward(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The reward weights every selected run was recorded with (as the manifest keeps them: the weights);
    ConfigError when they differ."""
    rewards = {json.dumps(asdict(r["session"].reward), sort_keys=True): r["run_id"] for r in runs}
    if len(rewards) > 1:
        raise ConfigError(f"the selected runs were recorded with {len(rewards)} different reward weights (e.g. "
                          f"{', '.join(sorted(rewards.values())[:2])}); select runs of one (drivelog record --reward NAME "
                          "records with the weights you need)", flag="--where")
    return dict(json.loads(next(iter(rewards))))


def _common(runs: Sequence[dict[str, Any]], field: str, what: str) -> str:
    """The ``SessionConfig`` ``field`` (guard, lane changes) every selected run's actions mean (for SUMO's
    driver: the task its labels are inferred in); ConfigError when they differ. An empty selection means the
    default."""
    values = {getattr(r["session"], field): r["run_id"] for r in runs}
    if len(values) > 1:
        raise ConfigError(f"the selected runs were recorded with different {what} ({', '.join(sorted(values))}); "
                          "select runs of one", flag="--where")
    return next(iter(values), getattr(SessionConfig(), field))


def _check_decided_run(run: dict[str, Any], config: BuildConfig) -> None:
    session: SessionConfig = run["session"]
    ticks, actions = session.decision_ticks, session.action_set
    if ticks != config.decision_ticks or actions != config.action_set:
        raise ConfigError(f"run {run['run_id']}'s driver decided every {ticks} ticks in the {actions!r} action "
                          f"set; this dataset is every {config.decision_ticks} in {config.action_set!r}",
                          flag="--decision-ticks")


def run_transitions(run: dict[str, Any], ego: dict[str, list[Any]], seeds: dict[int, int],
                    config: BuildConfig) -> pa.Table:
    """One run's transitions (:data:`~.layout.SCHEMA`) from its ego columns (:data:`EGO_COLUMNS`, in
    (episode, step) order, whole episodes)."""
    collector = TransitionCollector(lambda obs: 0.0)  # values are not part of a dataset
    episodes, steps = np.asarray(ego["episode"]), np.asarray(ego["step"])
    extra: dict[str, list[Any]] = {k: [] for k in ("episode", "step", "ticks", "next", "decided", "logprob",
                                                   "error")}
    starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]]).tolist() + [len(episodes)]
    # the actions as the run's session drives them (a guarded session's brake comfortably: session_actions)
    actions = session_actions(config.action_set, run["session"].guard)
    for a, b in zip(starts[:-1], starts[1:]):
        ep = int(episodes[a])
        if len(ego["obs"][a]) != OBS_DIM:
            raise FormatError(f"run {run['run_id']} has {len(ego['obs'][a])} observations per tick; this drivelog's "
                              f"policy sees {OBS_DIM} (select runs recorded with this version)")
        if not (ego["terminated"][b - 1] or ego["truncated"][b - 1]):
            raise FormatError(f"episode {ep} of run {run['run_id']} does not end (terminated or truncated)")
        decided = any(x >= 0 for x in ego["action"][a:b - 1])
        if decided:
            _check_decided_run(run, config)
            held = [bool(x) for x in ego["action_held"][a:b]]
            labels: list[tuple[int, float]] = []
        else:
            held = [int(s) % config.decision_ticks != 0 for s in steps[a:b]]
            labels = _labels(ego, a, b, held, actions, _guard_bound(run))
        label = iter(labels)
        current = (-1, float("nan"))
        decisions = [k for k in range(a, b - 1) if not held[k - a]]
        ends = decisions[1:] + [b - 1]
        for k in range(a, b):
            done = k == b - 1
            if not decided and not done and not held[k - a]:
                current = next(label)
            collector.add(_ego_row(ego, k, None if decided else current[0], held[k - a], done))
        for k, end in zip(decisions, ends):
            extra["episode"].append(ep)
            extra["step"].append(int(steps[k]))
            extra["ticks"].append(int(steps[end] - steps[k]))
            extra["next"].append(ego["obs"][end])
            extra["decided"].append(decided)
            extra["logprob"].append(float(ego["behaviour_logprob"][k]) if decided else float("nan"))
        extra["error"] += [float("nan")] * len(decisions) if decided else [e for _, e in labels]
    arrays = collector.arrays()
    n = len(arrays["actions"])
    if n != len(extra["step"]):
        raise FormatError(f"run {run['run_id']}: {n} transitions for {len(extra['step'])} decision ticks")
    return pa.table({
        "run_id": pa.array([run["run_id"]] * n, pa.string()),
        "episode": pa.array(extra["episode"], pa.int32()),
        "seed": pa.array([int(seeds[e]) for e in extra["episode"]], pa.int64()),
        "step": pa.array(extra["step"], pa.int32()), "ticks": pa.array(extra["ticks"], pa.int32()),
        "obs": _obs_column(arrays["obs"]), "action": pa.array(arrays["actions"], pa.int64()),
        "reward": pa.array(arrays["rewards"], pa.float32()),
        "terminated": pa.array(arrays["terminated"]), "truncated": pa.array(arrays["truncated"]),
        "next_obs": _obs_column(np.asarray(extra["next"], np.float32).reshape(-1, OBS_DIM)),
        "decided": pa.array(extra["decided"], pa.bool_()),
        "logprob": pa.array(np.asarray(extra["logprob"], np.float32)),
        "infer_error_mps2": pa.array(np.asarray(extra["error"], np.float32)),
    }, schema=SCHEMA)


def _guard_bound(run: dict[str, Any]) -> bool:
    """Whether the run's recorded speeds are the guard's bound (rule 2): SUMO's own driver, guarded session."""
    return run["driver_name"] in inference.GUARD_BOUND_DRIVERS and run["session"].guard != "none"


def _labels(ego: dict[str, list[Any]], a: int, b: int, held: list[bool], actions: Sequence[Any],
            bounded: bool) -> list[tuple[int, float]]:
    """The inferred (action, residual) of each decision of the episode in rows [a, b); ``bounded``: the
    recorded speeds are the guard's bound (``inference.GUARD_BOUND_DRIVERS``)."""
    out: list[tuple[int, float]] = []
    limit, j = 0.0, a
    decisions = [k for k in range(a, b - 1) if not held[k - a]]
    for k, end in zip(decisions, decisions[1:] + [b - 1]):
        while j <= k:  # the last positive limit, as the session keeps it
            limit = float(ego["speed_limit_mps"][j]) or limit
            j += 1
        state = inference.State(speed_mps=float(ego["speed_mps"][k]), limit_mps=limit,
                                leader_gap_m=float(ego["leader_gap_m"][k]),
                                leader_speed_mps=float(ego["leader_speed_mps"][k]),
                                tls_distance_m=float(ego["tls_distance_m"][k]))
        ticks = int(ego["step"][end]) - int(ego["step"][k])
        bound = [float(v) for v in ego["speed_mps"][k + 1:end + 1]] if bounded and end - k == ticks else None
        out.append(inference.infer_action(state, float(ego["speed_mps"][end]), ticks, actions, bound))
    return out


def _ego_row(ego: dict[str, list[Any]], k: int, inferred: int | None, held: bool, done: bool) -> Ego:
    """Row ``k`` as the collector's Ego; an inferred action stands in for a driver's (log-prob 0: a label)."""
    row = Ego(episode=int(ego["episode"][k]), step=int(ego["step"][k]), sim_time_ns=0, obs=ego["obs"][k],
              reward=float(ego["reward"][k]), terminated=bool(ego["terminated"][k]),
              truncated=bool(ego["truncated"][k]), action_held=held and not done)
    if inferred is None:
        row.action, row.behaviour_logprob, row.value = int(ego["action"][k]), float(ego["behaviour_logprob"][k]), \
            float(ego["value"][k])
    elif not done:
        row.action, row.behaviour_logprob, row.value = inferred, 0.0, 0.0
    return row


def _obs_column(obs: np.ndarray) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(obs, np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, OBS_DIM)


def _run_entry(run: dict[str, Any], episodes: Sequence[dict[str, Any]], part: pa.Table) -> dict[str, Any]:
    decided = part.column("decided").to_pylist()
    return {"run_id": run["run_id"], "path": run["path"], "sha256": run["sha256"], "scenario": run["scenario"],
            "seed": run["seed"], "driver": run["driver"], "driver_name": run["driver_name"],
            "driver_version": run["driver_version"], "format_version": run["format_version"],
            "episodes": [int(e["episode"]) for e in episodes], "transitions": part.num_rows,
            "actions": "inferred" if decided and not any(decided) else "recorded" if all(decided) else "mixed"}


def _manifest(config: BuildConfig, table: pa.Table, episodes: Sequence[dict[str, Any]],
              runs: list[dict[str, Any]], reward: dict[str, Any], size: int, path: Path) -> dict[str, Any]:
    import hashlib

    from drivelog.train.env import obs_bounds

    low, high = obs_bounds()
    names = inference.action_names(config.action_set)
    actions = Counter(table.column("action").to_pylist())
    decided = table.column("decided").to_pylist()
    errors = [e for e, d in zip(table.column("infer_error_mps2").to_pylist(), decided) if not d]
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "name": config.name, "query": config.where,
        "selection": f"SELECT run_id, episode FROM episodes WHERE ({config.where}) ORDER BY run_id, episode",
        "data_contract": {"telemetry_format_version": TELEMETRY_VERSION, "store_version": STORE_VERSION},
        "drivelog_version": __version__,
        "decision_ticks": config.decision_ticks, "action_set": config.action_set, "actions": names,
        "observation_space": {"type": "Box", "dtype": "float32", "shape": [OBS_DIM], "low": low.tolist(),
                              "high": high.tolist(), "fields": list(OBS_FIELDS)},
        "action_space": {"type": "Discrete", "n": N_ACTIONS},
        "reward": reward, "scenarios": sorted({r["scenario"] for r in runs}),
        "action_inference": {"rule": inference.RULE, "version": inference.RULE_VERSION,
                             "text": inference.RULE_TEXT, "action_set": config.action_set,
                             "tie_mps2": inference.TIE_MPS2, "preference": list(inference.PREFERENCE),
                             "applies_to": "episodes whose driver chose no action (action -1 on every tick)"},
        "runs": runs,
        "counts": {
            "runs": len(runs), "episodes": len(episodes), "transitions": table.num_rows,
            "ticks": int(sum(table.column("ticks").to_pylist())), "decided": int(sum(decided)),
            "inferred": len(decided) - int(sum(decided)),
            "terminated": int(sum(table.column("terminated").to_pylist())),
            "truncated": int(sum(table.column("truncated").to_pylist())),
            "actions": {names[a]: actions.get(a, 0) for a in range(N_ACTIONS)},
            "outcomes": dict(sorted(Counter(e["outcome"] for e in episodes).items())),
            "mean_infer_error_mps2": round(float(np.mean(errors)), 6) if errors else None,
        },
        "files": {"transitions": {"path": TRANSITIONS, "bytes": size,
                                  "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}},
    }
