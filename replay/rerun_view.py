"""The rerun view of runs: the only module of drivelog that imports rerun.

Layout of one recording (application ``drivelog``), every run under its own prefix ``<p>`` (the run id, made
path-safe), on one ``sim_time`` timeline (duration since the run start):

- ``<p>/world/map`` static line strips, one per lane of the attached SUMO network (drawn once);
- ``<p>/world/ego`` one point per tick; ``<p>/world/ego_trail`` static, the path of each episode;
- ``<p>/world/actors`` every other vehicle, one batch of points per tick;
- ``<p>/world/tls`` one point per traffic light per tick, coloured by its state (green, yellow, red);
- ``<p>/plots/speed_mps``, ``accel_mps2``, ``jerk_mps3``, ``ttc_s`` one scalar per tick (TTC clipped to
  :data:`TTC_PLOT_MAX_S`, so "no conflict" shows as the ceiling instead of a gap);
- ``<p>/events`` episode and run events as text log lines.

Bulk series go through ``send_columns`` (one call per entity); the blueprint (maps beside plots) is declared
in :func:`blueprint`, apart from logging. Functions take a caller-owned ``rr.RecordingStream``; nothing here
touches rerun's global recording. Analytics: the caller's environment decides (``RERUN_ANALYTICS=false``).
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from drivelog.errors import UsageError
from drivelog.replay.view_data import EGO_SERIES, RunSeries
from drivelog.store.channels import Channel

APP_ID = "drivelog"
TIMELINE = "sim_time"
TTC_PLOT_MAX_S = 20.0
"""TTC above this (or +inf, not closing) is plotted at this value (s)."""
MAP_PATH, EGO_TRAIL_PATH, PLOTS_PATH = "world/map", "world/ego_trail", "plots"
LANE_COLOR, ACTOR_COLOR = (110, 110, 110, 255), (90, 150, 230, 255)
RUN_COLORS = ((235, 80, 60), (60, 190, 120), (240, 170, 40), (170, 90, 220), (40, 190, 220))
"""Ego and plot colour of the 1st, 2nd... run."""
LANE_RADIUS_M, EGO_RADIUS_M, ACTOR_RADIUS_M, TLS_RADIUS_M = 1.6, 3.0, 1.8, 3.5
TLS_COLORS = {"green": (40, 200, 70, 255), "yellow": (250, 200, 30, 255), "red": (230, 40, 40, 255),
              "off": (150, 150, 150, 255)}
_PLOT_TITLES = {"speed_mps": "speed (m/s)", "accel_mps2": "acceleration (m/s²)", "jerk_mps3": "jerk (m/s³)",
                "ttc_s": f"TTC (s, clipped at {TTC_PLOT_MAX_S:g})"}
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def entity_prefixes(run_ids: Sequence[str]) -> list[str]:
    """A path-safe, unique prefix per run id, in order."""
    out: list[str] = []
    for run_id in run_ids:
        base = _UNSAFE.sub("_", run_id) or "run"
        name, k = base, 2
        while name in out:
            name, k = f"{base}_{k}", k + 1
        out.append(name)
    return out


def new_stream(run_ids: Sequence[str]) -> rr.RecordingStream:
    """A fresh recording for these runs; its id is derived from the run ids, so re-viewing is reproducible."""
    recording_id = uuid.uuid5(uuid.NAMESPACE_URL, "drivelog:" + "\n".join(run_ids))
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=True)
    if not rr.is_enabled(recording=rec):
        raise UsageError("rerun logging is switched off in this environment (RERUN=off); "
                         "unset RERUN or set RERUN=on to write a view")
    return rec


def _time(times_ns: np.ndarray) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=np.asarray(times_ns, dtype=np.int64).astype("timedelta64[ns]"))


def log_map(rec: rr.RecordingStream, prefix: str, lanes: Sequence[np.ndarray]) -> None:
    """The road network, once, static."""
    if lanes:
        rec.log(f"{prefix}/{MAP_PATH}", rr.LineStrips2D(list(lanes), colors=LANE_COLOR, radii=LANE_RADIUS_M,
                                                        draw_order=0.0), static=True)


def log_ego(rec: rr.RecordingStream, prefix: str, run: RunSeries, color: tuple[int, int, int]) -> None:
    """The ego's position per tick, and each episode's path as a static trail."""
    if not run.ticks:
        return
    rec.log(f"{prefix}/{Channel.EGO.entity_path}", rr.Points2D.from_fields(radii=EGO_RADIUS_M, colors=color,
                                                                        draw_order=30.0), static=True)
    rec.send_columns(f"{prefix}/{Channel.EGO.entity_path}", indexes=[_time(run.ego_time_ns)],
                     columns=rr.Points2D.columns(positions=run.ego_xy))
    cuts = np.flatnonzero(np.diff(run.ego_episode)) + 1
    trails = [t for t in np.split(run.ego_xy, cuts) if len(t) >= 2]
    if trails:
        rec.log(f"{prefix}/{EGO_TRAIL_PATH}", rr.LineStrips2D(trails, colors=(*color, 160), radii=0.6,
                                                             draw_order=5.0), static=True)


def log_actors(rec: rr.RecordingStream, prefix: str, run: RunSeries) -> None:
    """Every other vehicle: one batch of points per tick (``partition`` by the per-tick counts)."""
    if not len(run.actor_time_ns):
        return
    path = f"{prefix}/{Channel.ACTORS.entity_path}"
    rec.log(path, rr.Points2D.from_fields(radii=ACTOR_RADIUS_M, colors=ACTOR_COLOR, draw_order=10.0), static=True)
    rec.send_columns(path, indexes=[_time(run.actor_time_ns)],
                     columns=rr.Points2D.columns(positions=run.actor_xy).partition(run.actor_counts))


def tls_class(state: str) -> str:
    """green if any link may go, else yellow if any is amber, else red if any is red, else off."""
    if "G" in state or "g" in state:
        return "green"
    if "y" in state or "Y" in state:
        return "yellow"
    return "red" if ("r" in state or "R" in state or "s" in state) else "off"


def log_tls(rec: rr.RecordingStream, prefix: str, run: RunSeries) -> None:
    """Traffic lights: one point per light per tick, coloured by state, labelled with the state string."""
    if not len(run.tls_time_ns):
        return
    cache: dict[str, tuple[int, int, int, int]] = {}
    colors = np.array([cache.get(s) or cache.setdefault(s, TLS_COLORS[tls_class(s)]) for s in run.tls_state],
                      dtype=np.uint8).reshape(-1, 4)
    path = f"{prefix}/{Channel.TLS.entity_path}"
    rec.log(path, rr.Points2D.from_fields(radii=TLS_RADIUS_M, draw_order=20.0), static=True)
    rec.send_columns(path, indexes=[_time(run.tls_time_ns)],
                     columns=rr.Points2D.columns(positions=run.tls_xy, colors=colors).partition(run.tls_counts))


def log_plots(rec: rr.RecordingStream, prefix: str, run: RunSeries, color: tuple[int, int, int]) -> None:
    """Speed, acceleration, jerk and TTC: one scalar per tick each."""
    if not run.ticks:
        return
    times = _time(run.ego_time_ns)
    for name in EGO_SERIES:
        values = run.ego_series[name]
        if name == "ttc_s":
            values = np.minimum(np.nan_to_num(values, nan=TTC_PLOT_MAX_S, posinf=TTC_PLOT_MAX_S), TTC_PLOT_MAX_S)
        path = f"{prefix}/{PLOTS_PATH}/{name}"
        rec.log(path, rr.SeriesLines(colors=color, names=f"{run.run_id} {name}", widths=1.5), static=True)
        rec.send_columns(path, indexes=[times], columns=rr.Scalars.columns(scalars=values))


def event_level(kind: str) -> str:
    """rerun's text-log level of an event kind: collisions are errors, braking and red lights warnings."""
    if kind == "collision":
        return "ERROR"
    return "WARN" if kind in ("red_light", "emergency_brake") else "INFO"


def log_events(rec: rr.RecordingStream, prefix: str, run: RunSeries) -> None:
    """Run and episode events as text lines at their sim time."""
    if not len(run.event_time_ns):
        return
    rec.send_columns(f"{prefix}/{Channel.EVENTS.entity_path}", indexes=[_time(run.event_time_ns)],
                     columns=rr.TextLog.columns(text=run.event_text,
                                                level=[event_level(k) for k in run.event_kind]))


def log_run(rec: rr.RecordingStream, prefix: str, run: RunSeries, color: tuple[int, int, int]) -> None:
    """Everything of one run under ``prefix``."""
    log_map(rec, prefix, run.lanes)
    log_ego(rec, prefix, run, color)
    log_actors(rec, prefix, run)
    log_tls(rec, prefix, run)
    log_plots(rec, prefix, run, color)
    log_events(rec, prefix, run)


def blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    """Maps (one per run, side by side) beside the plots (all runs overlaid) and the event log."""
    maps = [rrb.Spatial2DView(name=f"{p} map", origin=f"/{p}/world") for p in prefixes]
    plots = [rrb.TimeSeriesView(name=_PLOT_TITLES[n], contents=[f"/{p}/{PLOTS_PATH}/{n}" for p in prefixes])
             for n in EGO_SERIES]
    events = rrb.TextLogView(name="events", contents=[f"/{p}/{Channel.EVENTS.entity_path}" for p in prefixes])
    if len(maps) == 1:
        layout: rrb.Container = rrb.Horizontal(maps[0], rrb.Vertical(*plots, events), column_shares=[3, 2])
    else:
        layout = rrb.Vertical(rrb.Horizontal(*maps), rrb.Horizontal(rrb.Grid(*plots), events,
                                                                    column_shares=[3, 1]), row_shares=[3, 2])
    return rrb.Blueprint(layout, collapse_panels=False)


def write_view(runs: Sequence[RunSeries], *, out: Path | None = None, spawn: bool = False) -> list[str]:
    """Log ``runs`` into one recording, saved to ``out`` or streamed to a spawned viewer; returns the prefixes.

    A saved ``.rrd`` is complete (footer written) when this returns.
    """
    if (out is None) == (not spawn):
        raise ValueError("write_view needs exactly one of out= and spawn=True")
    prefixes = entity_prefixes([r.run_id for r in runs])
    rec = new_stream([r.run_id for r in runs])
    layout = blueprint(prefixes)
    if out is not None:
        check_out(out)
        rec.save(out, default_blueprint=layout)
    else:
        rec.spawn(default_blueprint=layout)
    rec.send_recording_name(" vs ".join(r.run_id for r in runs))
    for k, (prefix, run) in enumerate(zip(prefixes, runs, strict=True)):
        log_run(rec, prefix, run, RUN_COLORS[k % len(RUN_COLORS)])
    rec.flush()
    rec.disconnect()
    if out is not None and not out.is_file():
        raise UsageError(f"rerun could not write {out}", flag="--out")
    return prefixes


def check_out(out: Path) -> None:
    """Fail before any work when ``out`` cannot be written (one clear line naming ``--out``)."""
    if out.is_dir():
        raise UsageError(f"{out} is a directory; give a file name ending in .rrd", flag="--out")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create {out.parent}: {exc.strerror}", flag="--out") from exc
    if not os.access(out.parent, os.W_OK):
        raise UsageError(f"{out.parent} is not writable", flag="--out")
