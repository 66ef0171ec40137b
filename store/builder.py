"""One run file -> its Parquet parts (ego, actors, tls, events) and its catalog rows (runs, episodes).

The payloads stream through the channel decoders of :mod:`drivelog.store.columns` into one
:class:`~drivelog.store.tables.PartWriter` per channel, a batch of ticks at a time, so memory stays bounded by
the batch, not the run. The episode rows are computed from the ego columns with
:func:`drivelog.store.metrics.summarize_episode` (the one definition) and set beside what the recorder wrote
in each ``episode_end`` event. Only complete episodes (with an ``episode_end``) are kept: the rows of an
episode a crash cut short are dropped from every part.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import FormatError, StoreError
from drivelog.store import codec
from drivelog.store.actor_columns import ActorColumns
from drivelog.store.channels import ALL_CHANNELS, TICK_S, Channel
from drivelog.store.columns import EgoColumns, EventColumns, TlsColumns, column_set
from drivelog.store.mcap_scan import ChunkSpans
from drivelog.store.metrics import EpisodeMetrics, summarize_episode
from drivelog.store.tables import EPISODES_SCHEMA, RUNS_SCHEMA, PartWriter, part_path, rows_table

_CODES = {channel: code for code, channel in enumerate(ALL_CHANNELS)}
_UNKNOWN, _UNDEFINED = -1, -2  # a channel of another topic (skipped); a channel id no record defined
_METRIC_COLUMNS = ("episode", "step", "sim_time_ns", "accel_mps2", "ttc_s", "speed_mps", "distance_m",
                   "route_progress", "reward", "collision", "red_light", "policy_version")


@dataclass
class BuiltRun:
    """What indexing one file produced: committed parts and the catalog rows that make them visible."""

    run_id: str
    parts: list[dict[str, Any]]
    runs: pa.Table
    episodes: pa.Table
    ticks: int
    actor_states: int
    complete: bool
    dropped_episodes: list[int] = field(default_factory=list)


class RunBuilder:
    """Feeds one run's messages into its parts; :meth:`finish` commits them and returns the rows."""

    def __init__(self, tables: Path, info: dict[str, Any], *, source: str, tag: str,
                 batch_ticks: int = 2048) -> None:
        """``source`` is the run file as the catalog names it (``runs.path``: :meth:`Home.catalog_path`)."""
        self.run_id = str(info["run_id"])
        self.source = source
        self.info = info
        self.scenario = str(info.get("scenario", "unknown"))
        self.batch_ticks = batch_ticks
        self.tables = tables
        self.columns = column_set(self.run_id)
        self.writers = {c: PartWriter(tables / part_path(c, self.scenario, self.run_id, tag), c)
                        for c in ALL_CHANNELS}
        self._add = {c.topic: self.columns[c].add for c in ALL_CHANNELS}
        self._metrics: list[dict[str, np.ndarray]] = []
        self._ego_pending = 0
        self.messages = 0

    def feed(self, messages: Iterable[tuple[str, int, bytes]]) -> None:
        """Consume (topic, log time ns, payload) tuples; unknown topics are skipped."""
        add, batch, ego = self._add, self.batch_ticks, Channel.EGO.topic
        count = 0
        for topic, _log_time, data in messages:
            adder = add.get(topic)
            if adder is None:
                continue
            adder(data)
            count += 1
            if topic == ego:
                self._ego_pending += 1
                if self._ego_pending >= batch:
                    self._flush()
        self.messages += count

    def feed_chunks(self, items: Iterable[ChunkSpans | tuple[str, int, bytes]], kernels: Any) -> None:
        """:meth:`feed` of what :func:`~drivelog.store.mcap_scan.scan_chunks` yields: whole chunks, a channel at
        a time (ego and actors through ``kernels``, the compiled ``drivelog.store._chunkwalk``), split where
        :meth:`feed` would flush a batch, so every part gets the batches and rows the message-by-message feed
        gives."""
        for item in items:
            if isinstance(item, ChunkSpans):
                self._feed_chunk(item, kernels)
            else:
                self.feed((item,))

    def _feed_chunk(self, chunk: ChunkSpans, kernels: Any) -> None:
        ids = chunk.channel_ids
        top = max(max(chunk.topics, default=0), int(ids.max()) if len(ids) else 0)
        table = np.full(top + 1, _UNDEFINED, dtype=np.int64)
        for cid, topic in chunk.topics.items():
            table[cid] = _CODES[Channel(topic)] if topic in self._add else _UNKNOWN
        codes = table[ids]
        if bool(np.any(codes == _UNDEFINED)):
            raise FormatError("a message names a channel no channel record defined")
        self.messages += int(np.count_nonzero(codes >= 0))
        egos = np.flatnonzero(codes == _CODES[Channel.EGO])
        start = 0
        while start < len(codes):
            room = max(1, self.batch_ticks - self._ego_pending)  # feed flushes after >= batch_ticks
            ready = egos[egos >= start]
            end = int(ready[room - 1]) + 1 if len(ready) >= room else len(codes)
            self._feed_span(chunk, codes, start, end, kernels)
            self._ego_pending += int(np.count_nonzero(codes[start:end] == _CODES[Channel.EGO]))
            if self._ego_pending >= self.batch_ticks:
                self._flush()
            start = end

    def _feed_span(self, chunk: ChunkSpans, codes: np.ndarray, start: int, end: int, kernels: Any) -> None:
        """Messages ``start:end`` of ``chunk``, a channel at a time (each channel's in file order)."""
        records, spans, codes = chunk.records, chunk.spans[start:end], codes[start:end]
        for channel in ALL_CHANNELS:
            mine = spans[codes == _CODES[channel]]
            if not len(mine):
                continue
            columns = self.columns[channel]
            if isinstance(columns, ActorColumns):
                columns.add_chunk(records, mine, kernels.cut_actors)
                continue
            if isinstance(columns, EgoColumns):
                columns.add_chunk(records, mine, kernels.decode_ego)
                continue
            if isinstance(columns, TlsColumns):
                columns.add_chunk(records, mine, kernels.heads)
                continue
            add = columns.add
            for begin, stop in mine.tolist():
                add(records[begin:stop])

    def _flush(self) -> None:
        for channel, cols in self.columns.items():
            if len(cols) or channel is Channel.EGO:
                batch = cols.take()
                if channel is Channel.EGO:
                    self._metrics.append({n: batch.column(n).to_numpy(zero_copy_only=False)
                                          for n in _METRIC_COLUMNS})
                self.writers[channel].write(batch, getattr(cols, "taken_keys", None))
        self._ego_pending = 0

    def abort(self) -> None:
        for writer in self.writers.values():
            writer.abort()

    def finish(self, *, complete_file: bool, recovered: bool) -> BuiltRun:
        """Close the parts (dropping incomplete episodes), commit them, and build the catalog rows."""
        self._flush()
        events = self.columns[Channel.EVENTS]
        assert isinstance(events, EventColumns)
        series = _by_episode(self._metrics)
        ends = {e.episode: e for e in events.records if e.kind == "episode_end"}
        starts = {e.episode: e for e in events.records if e.kind == "episode_start"}
        keep = sorted(ep for ep in series if ep in ends)
        dropped = sorted(set(series) - set(keep))
        for writer in self.writers.values():
            writer.finish()
            if dropped or not writer.sorted:
                writer.rewrite(set(keep) if dropped else None)
        rows = [self._episode_row(ep, series[ep], starts.get(ep), ends[ep]) for ep in keep]
        run_end = any(e.kind == "run_end" for e in events.records)
        complete = complete_file and run_end and not dropped
        ticks = sum(len(series[ep]["step"]) for ep in keep)
        actor_states = self.writers[Channel.ACTORS].rows
        run = self._run_row(len(rows), complete, recovered, ticks, actor_states)
        try:  # the rows before the parts: a run the catalog cannot hold leaves no part behind
            runs, episodes = rows_table(RUNS_SCHEMA, [run]), rows_table(EPISODES_SCHEMA, rows)
        except StoreError as exc:
            raise StoreError(f"run {self.run_id} cannot be indexed: {exc}") from exc
        parts = []
        for channel, writer in self.writers.items():
            size = writer.commit()
            parts.append({"run_id": self.run_id, "channel": channel.value,
                          "path": writer.path.relative_to(self.tables).as_posix(), "rows": writer.rows,
                          "bytes": size})
        return BuiltRun(self.run_id, parts, runs, episodes, ticks, actor_states, complete, dropped)

    def _episode_row(self, episode: int, s: dict[str, np.ndarray], start: codec.Event | None,
                     end: codec.Event) -> dict[str, Any]:
        try:
            m = summarize_episode(
                outcome=end.outcome, accel_mps2=s["accel_mps2"], ttc=s["ttc_s"], speed_mps=s["speed_mps"],
                distance_m=s["distance_m"], route_progress=s["route_progress"], reward=s["reward"],
                collision=s["collision"].astype(bool), red_light=s["red_light"].astype(bool))
        except ValueError as exc:
            raise FormatError(f"run {self.run_id} episode {episode}: {exc}") from exc
        try:
            match = EpisodeMetrics.from_dict(json.loads(end.detail_json)) == m
        except (TypeError, ValueError):
            match = False
        detail = _json(start.detail_json) if start is not None else {}
        info = self.info
        t0, t1 = int(s["sim_time_ns"][0]), int(s["sim_time_ns"][-1])
        return {
            "run_id": self.run_id, "scenario": self.scenario, "run_seed": info.get("seed"),
            "episode": episode,
            "seed": detail.get("seed"), "driver": info.get("driver"), "driver_name": info.get("driver_name"),
            "driver_version": _text(info.get("driver_version")),
            "policy_version": int(s["policy_version"].max()), "ego_from": detail.get("ego_from"),
            "ego_to": detail.get("ego_to"), "route_length_m": detail.get("route_length_m"),
            "outcome": m.outcome, "success": m.success, "steps": m.steps, "collisions": m.collisions,
            "red_light_violations": m.red_light_violations, "emergency_brakes": m.emergency_brakes,
            "min_ttc_s": m.min_ttc_s, "ttc_class": m.ttc_class, "mean_abs_jerk_mps3": m.mean_abs_jerk_mps3,
            "p95_abs_jerk_mps3": m.p95_abs_jerk_mps3, "min_abs_jerk_mps3": m.min_abs_jerk_mps3,
            "max_abs_jerk_mps3": m.max_abs_jerk_mps3,
            "jerk_range_mps3": m.max_abs_jerk_mps3 - m.min_abs_jerk_mps3, "mean_speed_mps": m.mean_speed_mps,
            "distance_m": m.distance_m, "route_completion": m.route_completion, "reward_sum": m.reward_sum,
            "start_sim_time_ns": t0, "end_sim_time_ns": t1, "duration_s": m.steps * TICK_S,
            "recorded_json": end.detail_json, "metrics_match": match,
        }

    def _run_row(self, episodes: int, complete: bool, recovered: bool, ticks: int,
                 actor_states: int) -> dict[str, Any]:
        info = self.info
        network = _dict(info.get("network"))
        session = _dict(info.get("session"))
        created = info.get("created_at_ns")
        return {
            "run_id": self.run_id, "scenario": self.scenario, "seed": info.get("seed"),
            "driver": info.get("driver"), "driver_name": info.get("driver_name"),
            "driver_version": _text(info.get("driver_version")), "episodes_planned": info.get("episodes"),
            "episodes": episodes, "complete": complete, "recovered": recovered, "ticks": ticks,
            "actor_states": actor_states, "messages": self.messages, "max_steps": session.get("max_steps"),
            "created_at": int(created) // 1000 if isinstance(created, int) else None,
            "host": info.get("host"),
            "sumo_version": _text(info.get("sumo_version")),
            "drivelog_version": _text(info.get("drivelog_version")),
            "format_version": _text(info.get("format_version")), "network_sha256": network.get("sha256"),
            "path": self.source, "info_json": json.dumps(_finite(info), sort_keys=True, default=str),
        }


def _by_episode(batches: list[dict[str, np.ndarray]]) -> dict[int, dict[str, np.ndarray]]:
    """The ego metric series of each episode, in step order."""
    if not batches:
        return {}
    cols = {n: np.concatenate([b[n] for b in batches]) for n in _METRIC_COLUMNS}
    order = np.lexsort((cols["step"], cols["episode"]))
    cols = {n: v[order] for n, v in cols.items()}
    episodes, first = np.unique(cols["episode"], return_index=True)
    bounds = list(first) + [len(order)]
    return {int(ep): {n: v[bounds[i]:bounds[i + 1]] for n, v in cols.items()}
            for i, ep in enumerate(episodes)}


def _json(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text) if text else {}
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _text(value: Any) -> str | None:
    return None if value is None else str(value)


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


def now_us() -> int:
    return time.time_ns() // 1000
