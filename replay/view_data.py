"""A run's data gathered into columns for viewing (no rerun here): one pass over a replay, numpy out.

Times are integer nanoseconds of sim time (the replay's ``log_time_ns``), positions metres in SUMO network
coordinates. Per-tick variable-length data (actors, traffic lights) is flattened, with a count per tick, so a
viewer can send whole series at once.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.replay.source import ReplayRecord
from drivelog.replay.stop_lines import link_positions, stop_lines
from drivelog.store import codec

EGO_SERIES = ("speed_mps", "accel_mps2", "jerk_mps3", "ttc_s")
"""Ego fields plotted as time series, one sample per tick."""
_EGO_NUMBERS = ("x_m", "y_m", "heading_deg", "tls_distance_m", *EGO_SERIES)


@dataclass(frozen=True)
class RunSeries:
    """Columns of one run (or its selected episodes), in recorded order."""

    run_id: str
    label: str
    """Short name for legends and log lines: ``<driver> s<seed>`` from the run_start event, else the run id."""
    network_name: str | None
    """The SUMO network file attached to the recording; None when the file has none."""
    lanes: list[np.ndarray]
    """Lane centre lines, each (n, 2) metres (normal and internal lanes)."""
    ego_time_ns: np.ndarray
    """(ticks,) int64."""
    ego_xy: np.ndarray
    """(ticks, 2) float64 metres."""
    ego_episode: np.ndarray
    """(ticks,) int64 episode of each tick."""
    ego_heading_deg: np.ndarray
    """(ticks,) float64 SUMO heading (0 = north, clockwise)."""
    ego_tls_state: list[str]
    """Per tick, the SUMO link state char of the next light on the ego's route ("" none)."""
    ego_tls_distance_m: np.ndarray
    """(ticks,) float64 metres to that light (+inf none)."""
    ego_series: dict[str, np.ndarray]
    """:data:`EGO_SERIES` name → (ticks,) float64 (TTC +inf when not closing)."""
    actor_time_ns: np.ndarray
    actor_counts: np.ndarray
    """(actor ticks,) int64 vehicles per tick; ``actor_xy`` holds them tick after tick."""
    actor_xy: np.ndarray
    """(actor states, 2) float32 metres (SUMO's position: the front bumper's centre)."""
    actor_angle_deg: np.ndarray
    """(actor states,) float32 SUMO heading of each vehicle (0 = north, clockwise)."""
    tls_time_ns: np.ndarray
    tls_counts: np.ndarray
    """(tls ticks,) int64 controlled links per tick, over all lights."""
    tls_xy: np.ndarray
    """(links × ticks, 2) float32 metres: each link's stop line (its light's position where the network has
    none), light after light, link after link, tick after tick."""
    tls_link_state: str
    """The SUMO state char of each of those links (``r``, ``y``, ``G``...), in the same order."""
    event_time_ns: np.ndarray
    event_kind: list[str]
    event_text: list[str]
    """Message first: ``collision with veh7 (episode 0, step 41)``."""
    event_episode: np.ndarray
    """(events,) int64."""

    @property
    def ticks(self) -> int:
        return len(self.ego_time_ns)

    @property
    def actor_states(self) -> int:
        return len(self.actor_xy)


def event_text(event: codec.Event) -> str:
    """One human line for an event, message first: ``episode end: success, 412 steps, min TTC 3.20 s (episode 1,
    step 411)``."""
    detail: dict[str, object] = {}
    if event.detail_json:
        try:
            detail = json.loads(event.detail_json)
        except ValueError:
            detail = {}
    where = f" (episode {event.episode}, step {event.step})"
    if event.kind == "episode_end":
        ttc = detail.get("min_ttc_s")
        ttc_text = f"{ttc:.2f} s" if isinstance(ttc, (int, float)) and math.isfinite(ttc) else "inf"
        return f"episode end: {event.outcome}, {detail.get('steps', '?')} steps, min TTC {ttc_text}{where}"
    if event.kind == "episode_start":
        return f"episode start: seed {detail.get('seed', '?')}, {detail.get('ego_from', '?')} → " \
               f"{detail.get('ego_to', '?')}{where}"
    if event.kind == "collision":
        return f"collision with {event.other_id or '?'}{where}"
    if event.kind == "run_start":
        return f"run start: {detail.get('scenario', '?')} / {detail.get('driver', '?')} seed {detail.get('seed', '?')}"
    if event.kind == "run_end":
        return f"run end: {detail.get('episodes', '?')} episodes, outcomes {detail.get('outcomes', {})}"
    return f"{event.kind.replace('_', ' ')}{where}"


def run_label(event: codec.Event) -> str | None:
    """``<driver> s<seed>`` of a run_start event (None for other events or when the detail lacks them)."""
    if event.kind != "run_start" or not event.detail_json:
        return None
    try:
        detail = json.loads(event.detail_json)
    except ValueError:
        return None
    driver, seed = detail.get("driver"), detail.get("seed")
    return f"{driver} s{seed}" if driver is not None and seed is not None else None


def load_lanes(attachments: dict[str, bytes]) -> tuple[str | None, list[np.ndarray]]:
    """The attached SUMO network's name and lane shapes (empty when the recording carries no network)."""
    name, lanes, _ = load_network(attachments, with_stop_lines=False)
    return name, lanes


def load_network(attachments: dict[str, bytes], *, with_stop_lines: bool = True
                 ) -> tuple[str | None, list[np.ndarray], dict[str, np.ndarray]]:
    """The attached SUMO network's name, lane shapes and each light's per-link stop lines
    (:func:`.stop_lines.stop_lines`); empty when the recording carries no network."""
    name = next((n for n in sorted(attachments) if n.endswith(".net.xml")), None)
    if name is None:
        return None, [], {}
    with tempfile.TemporaryDirectory(prefix="drivelog-view-") as tmp:
        path = Path(tmp) / name
        path.write_bytes(attachments[name])
        lanes = RoadNet.load(path).lane_shapes(include_internal=True)
        return name, lanes, stop_lines(path) if with_stop_lines else {}


class _Columns:
    """Accumulates one pass of records; :meth:`finish` builds the :class:`RunSeries`."""

    def __init__(self) -> None:
        self.ego_t: list[int] = []
        self.ego: dict[str, list[float]] = {n: [] for n in _EGO_NUMBERS}
        self.ego_ep: list[int] = []
        self.ego_tls: list[str] = []
        self.label: str | None = None
        self.act_t: list[int] = []
        self.act_n: list[int] = []
        self.act_x: list[np.ndarray] = []
        self.act_y: list[np.ndarray] = []
        self.act_a: list[np.ndarray] = []
        self.tls_t: list[int] = []
        self.tls: list[codec.Tls] = []
        self.ev_t: list[int] = []
        self.ev_kind: list[str] = []
        self.ev_text: list[str] = []
        self.ev_ep: list[int] = []

    def add(self, rec: ReplayRecord) -> None:
        r = rec.record
        if isinstance(r, codec.Ego):
            self.ego_t.append(rec.log_time_ns)
            self.ego_ep.append(r.episode)
            self.ego_tls.append(r.tls_state)
            for name, values in self.ego.items():
                values.append(getattr(r, name))
        elif isinstance(r, codec.Actors):
            self.act_t.append(rec.log_time_ns)
            self.act_n.append(len(r.x_m))
            self.act_x.append(r.x_m)
            self.act_y.append(r.y_m)
            self.act_a.append(r.angle_deg)
        elif isinstance(r, codec.Tls):
            self.tls_t.append(rec.log_time_ns)
            self.tls.append(r)
        elif isinstance(r, codec.Event):
            self.ev_t.append(rec.log_time_ns)
            self.ev_kind.append(r.kind)
            self.ev_text.append(event_text(r))
            self.ev_ep.append(r.episode)
            self.label = self.label or run_label(r)

    def links(self, stops: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, str]:
        """Per tick, the number of controlled links; each link's stop line and state char, tick after tick."""
        layouts: dict[tuple[tuple[str, ...], tuple[int, ...]], np.ndarray] = {}
        xy: list[np.ndarray] = []
        for r in self.tls:
            key = (tuple(r.id), tuple(len(s) for s in r.state))
            if key not in layouts:  # the same lights on every tick of an episode: place their links once
                layouts[key] = link_positions(stops, r.id, r.state, np.column_stack([r.x_m, r.y_m]))
            xy.append(layouts[key])
        counts = np.array([sum(len(s) for s in r.state) for r in self.tls], dtype=np.int64)
        chars = "".join(s for r in self.tls for s in r.state)
        return counts, (np.concatenate(xy) if xy else np.zeros((0, 2), np.float32)), chars

    def finish(self, run_id: str, network_name: str | None, lanes: list[np.ndarray],
               stops: dict[str, np.ndarray]) -> RunSeries:
        def xy(xs: list[np.ndarray], ys: list[np.ndarray]) -> np.ndarray:
            if not xs:
                return np.zeros((0, 2), np.float32)
            return np.column_stack([np.concatenate(xs), np.concatenate(ys)]).astype(np.float32, copy=False)

        def ns(values: list[int]) -> np.ndarray:
            return np.asarray(values, dtype=np.int64)

        def f64(name: str) -> np.ndarray:
            return np.asarray(self.ego[name], dtype=float)

        link_counts, link_xy, link_chars = self.links(stops)
        return RunSeries(
            run_id=run_id, label=self.label or run_id, network_name=network_name, lanes=lanes,
            ego_time_ns=ns(self.ego_t), ego_xy=np.column_stack([f64("x_m"), f64("y_m")]).reshape(-1, 2),
            ego_episode=ns(self.ego_ep), ego_heading_deg=f64("heading_deg"), ego_tls_state=self.ego_tls,
            ego_tls_distance_m=f64("tls_distance_m"), ego_series={n: f64(n) for n in EGO_SERIES},
            actor_time_ns=ns(self.act_t), actor_counts=ns(self.act_n), actor_xy=xy(self.act_x, self.act_y),
            actor_angle_deg=np.concatenate(self.act_a).astype(np.float32) if self.act_a else np.zeros(0, np.float32),
            tls_time_ns=ns(self.tls_t), tls_counts=link_counts, tls_xy=link_xy, tls_link_state=link_chars,
            event_time_ns=ns(self.ev_t), event_kind=self.ev_kind, event_text=self.ev_text,
            event_episode=ns(self.ev_ep))


def collect(run_id: str, records: Iterable[ReplayRecord], attachments: dict[str, bytes]) -> RunSeries:
    """Gather a replay's records (any channels; usually unpaced) into a :class:`RunSeries`."""
    columns = _Columns()
    for rec in records:
        columns.add(rec)
    network_name, lanes, stops = load_network(attachments)
    return columns.finish(run_id, network_name, lanes, stops)
