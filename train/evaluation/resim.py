"""``drivelog eval --replay RUN``: re-simulate recorded episodes with a new policy and set both drives side by side.

An episode is a pure function of (scenario, episode seed, session config, driver): the session loads SUMO afresh
for every episode with the routes :func:`~drivelog.ingest.sim.scenarios.plan_episode` derives from the seed. So the
recorded run's ``run_start`` event (scenario, run seed, session config, network hash) and its ``episode_start``
events (episode seeds, ego route) are all a re-simulation needs. The new run keeps the recorded episode
numbers and seeds; afterwards the two files' route attachments (``episode-NNNN.rou.xml``: background traffic
and the ego's route) and network hashes are compared byte for byte, and the result is reported
(:attr:`Resim.same_traffic`).

Output: a side-by-side table (outcome, steps, min TTC, mean |jerk|, emergency brakes, reward, route completion)
and a two-run rerun view (``<home>/rerun/<original>+<resim>.rrd``) whose runs are shifted so both start at 0 s.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivelog.errors import ConfigError, FormatError, UsageError
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.scenarios import episode_seed
from drivelog.ingest.sim.session import SessionConfig
from drivelog.replay.source import RunSource, Selection, resolve_run
from drivelog.store.channels import Channel
from drivelog.store.codec import Event
from drivelog.store.home import Home
from drivelog.store.metrics import EpisodeMetrics
from drivelog.store.output import OutFile, out_file


@dataclass(frozen=True)
class Recorded:
    """What a recorded run says about itself: run_start config and each episode's start and end."""

    path: Path
    run_id: str
    run_start: dict[str, Any]
    starts: dict[int, dict[str, Any]]
    """episode -> episode_start detail (seed, ego_from, ego_to, route_length_m, ...)."""
    ends: dict[int, EpisodeMetrics]
    routes: dict[int, bytes]
    """episode -> attached ``episode-NNNN.rou.xml``."""
    network_sha256: str


def read_recorded(path: Path) -> Recorded:
    """The run_start/episode events and route attachments of a recorded run (FormatError when absent)."""
    with RunSource(path, Selection(channels=(Channel.EVENTS,))) as source:
        run_start: dict[str, Any] | None = None
        starts: dict[int, dict[str, Any]] = {}
        ends: dict[int, EpisodeMetrics] = {}
        for rec in source:
            event = rec.record
            assert isinstance(event, Event)
            detail = json.loads(event.detail_json) if event.detail_json else {}
            if event.kind == "run_start":
                run_start = detail
            elif event.kind == "episode_start":  # type: ignore[union-attr]
                starts[event.episode] = detail
            elif event.kind == "episode_end":  # type: ignore[union-attr]
                ends[event.episode] = EpisodeMetrics.from_dict(detail)
        attachments, run_id = source.attachments(), source.run_id
    if run_start is None or not starts:
        raise FormatError(f"{path} has no run_start/episode_start events: not a drivelog recording")
    routes = {k: attachments[f"episode-{k:04d}.rou.xml"] for k in starts if f"episode-{k:04d}.rou.xml" in attachments}
    return Recorded(path, run_id, run_start, starts, ends, routes, str(run_start.get("network", {}).get("sha256", "")))


def session_of(run_start: dict[str, Any]) -> SessionConfig:
    """The recorded run's session config (timeout, stall rule, actor radius, reward weights), of any session
    format (``SessionConfig.from_dict``)."""
    return SessionConfig.from_dict(run_start.get("session", {}))


@dataclass(frozen=True)
class Resim:
    """A finished re-simulation: both runs, the episodes compared, and whether the traffic matched."""

    original: Recorded
    new_run_id: str
    new_path: Path
    episodes: list[int]
    new: dict[int, EpisodeMetrics]
    same_traffic: bool
    driver: str


def resimulate(home: Home, checkpoint: Path, run: str, *, episodes: Sequence[int] | None = None,
               sample: bool = False, index: bool = False, overwrite: bool = False) -> Resim:
    """Drive ``checkpoint`` through episodes of the recorded ``run`` (default: its first episode) into run
    ``resim-<run>-<policy>``; when that run exists it is refused (naming ``--overwrite``) unless ``overwrite``."""
    from drivelog.train.core.policy_driver import load_policy_driver

    original = read_recorded(resolve_run(run, home))
    chosen = sorted(set(episodes)) if episodes else [min(original.starts)]
    missing = [k for k in chosen if k not in original.starts]
    if missing:
        raise UsageError(f"run {original.run_id} has no episode {missing[0]} (it has "
                         f"{', '.join(map(str, sorted(original.starts)))})", flag="--episodes")
    run_seed = int(original.run_start["seed"])
    for k in chosen:
        if int(original.starts[k]["seed"]) != episode_seed(run_seed, k):
            raise FormatError(f"episode {k} of {original.run_id} has seed {original.starts[k]['seed']}, not "
                              f"{episode_seed(run_seed, k)}: it cannot be re-simulated by seed")
    driver = load_policy_driver(checkpoint, mode="sample" if sample else "greedy")
    new_id = f"resim-{original.run_id}-{driver.version[:8]}"
    if home.run_file(new_id).exists() and not overwrite:
        raise ConfigError(f"re-simulation run {new_id} exists in {home.runs}; pass --overwrite to replace it",
                          flag="--overwrite")
    config = RunConfig(scenario=str(original.run_start["scenario"]), driver=f"policy:{checkpoint}", seed=run_seed,
                       episodes=len(chosen), session=session_of(original.run_start), run_id=new_id,
                       only_episodes=tuple(chosen), overwrite=overwrite)
    summary = Recorder(home.ensure_writable(), config, driver).record()
    assert summary.path is not None
    new = read_recorded(summary.path)
    same = new.network_sha256 == original.network_sha256 and all(
        k in original.routes and new.routes.get(k) == original.routes[k] for k in chosen)
    if index:
        from drivelog.store.indexer import index_runs

        index_runs(home, [summary.path])
    return Resim(original, new_id, summary.path, chosen, {e.episode: e.metrics for e in summary.episodes}, same,
                 f"policy {driver.version}")


def side_by_side(resim: Resim) -> list[str]:
    """The comparison table, one pair of lines per episode (recorded driver first)."""
    def ttc(v: float) -> str:
        return "inf" if v == float("inf") else f"{v:.2f}"

    head = f"{'episode':>7}  {'driver':<28} {'outcome':<9} {'steps':>5} {'min TTC s':>9} {'|jerk|':>7} " \
           f"{'e-brakes':>8} {'reward':>8} {'route':>6}"
    lines = [head, "-" * len(head)]
    driver = str(resim.original.run_start.get("driver_name", "?")) + " " + \
        str(resim.original.run_start.get("driver_version", ""))[:12]
    for k in resim.episodes:
        for who, m in ((driver, resim.original.ends.get(k)), (resim.driver, resim.new.get(k))):
            if m is None:
                lines.append(f"{k:>7}  {who[:28]:<28} (no episode_end recorded)")
                continue
            lines.append(f"{k:>7}  {who[:28]:<28} {m.outcome:<9} {m.steps:>5} {ttc(m.min_ttc_s):>9} "
                         f"{m.mean_abs_jerk_mps3:>7.2f} {m.emergency_brakes:>8} {m.reward_sum:>8.1f} "
                         f"{m.route_completion:>6.0%}")
    return lines


def write_side_by_side_view(home: Home, resim: Resim, out: OutFile | None = None) -> tuple[Path, list[str]]:
    """A two-run rerun view of the compared episodes, each run shifted to start at 0 s; returns (file, prefixes).
    ``out``: a checked ``--out`` (``drivelog.store.output``); default ``<home>/rerun/<run>+<resim>.rrd``."""
    from drivelog.replay.rerun_view import write_view
    from drivelog.replay.view_data import RunSeries, collect

    target = out or out_file(home.rerun / f"{resim.original.run_id}+{resim.new_run_id}.rrd", home=home,
                             overwrite=True)
    series: list[RunSeries] = []
    for path in (resim.original.path, resim.new_path):
        with RunSource(path, Selection(episodes=tuple(resim.episodes))) as source:
            series.append(shift_to_zero(collect(source.run_id, source, source.attachments())))
    return target.given, write_view(series, out=target)


def shift_to_zero(run: Any) -> Any:
    """The same :class:`~drivelog.replay.view_data.RunSeries` with every time moved so its first tick is 0."""
    t0 = int(run.ego_time_ns[0]) if len(run.ego_time_ns) else 0
    return dataclasses.replace(run, ego_time_ns=run.ego_time_ns - t0, actor_time_ns=run.actor_time_ns - t0,
                               tls_time_ns=run.tls_time_ns - t0,
                               event_time_ns=np.maximum(run.event_time_ns - t0, 0))
