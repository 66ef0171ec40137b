"""The plot and log side of the rerun view: ``<p>/plots``, ``<p>/events`` and the shared ``reference`` lines.

A plot carries only what was measured: TTC with no leader (+inf) or NaN is a gap (a ``Clear`` where a gap
begins, no value), finite TTC is clipped to 0–:data:`TTC_PLOT_MAX_S`. Reference lines (TTC classes, the
emergency-brake threshold) span every run's time; events are markers on each plot.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr

from drivelog.replay.rerun_world import times
from drivelog.replay.view_data import EGO_SERIES, RunSeries
from drivelog.replay.view_style import (
    ACCEL_REFERENCES,
    EPISODE_TIMELINE,
    MARKED_EVENTS,
    PLOT_MARKS_PATH,
    PLOTS_PATH,
    REFERENCE_PATH,
    TIMELINE,
    TTC_PLOT_MAX_S,
    TTC_REFERENCES_S,
    episode_time_ns,
    tick_index,
)
from drivelog.store.channels import Channel

REFERENCE_COLOR = (200, 200, 200)
REFERENCES = {"ttc_s": TTC_REFERENCES_S, "accel_mps2": ACCEL_REFERENCES}
"""Plot name → (value, series name) of each horizontal reference line."""


def plotted(name: str, values: np.ndarray) -> np.ndarray:
    """The values as plotted: TTC clipped to 0–:data:`TTC_PLOT_MAX_S` with +inf/NaN kept as NaN (a gap)."""
    out = np.asarray(values, dtype=np.float64)
    if name != "ttc_s":
        return out
    return np.where(np.isfinite(out), np.clip(out, 0.0, TTC_PLOT_MAX_S), np.nan)


def log_series(rec: rr.RecordingStream, path: str, run: RunSeries, values: np.ndarray) -> None:
    """Finite values as scalars; a ``Clear`` on the first tick of each stretch without one (a gap)."""
    finite = np.isfinite(values)
    if finite.any():
        rec.send_columns(path, indexes=times(run, run.ego_time_ns[finite]),
                         columns=rr.Scalars.columns(scalars=values[finite]))
    gap_starts = np.flatnonzero(~finite & np.r_[True, finite[:-1]])
    if len(gap_starts):
        rec.send_columns(path, indexes=times(run, run.ego_time_ns[gap_starts]),
                         columns=rr.Clear.columns(is_recursive=[False] * len(gap_starts)))


def log_plots(rec: rr.RecordingStream, prefix: str, run: RunSeries, color: tuple[int, int, int]) -> None:
    """Speed, acceleration, jerk and TTC: one scalar per tick (TTC: per tick with a leader closing in)."""
    if not run.ticks:
        return
    for name in EGO_SERIES:
        path = f"{prefix}/{PLOTS_PATH}/{name}"
        rec.log(path, rr.SeriesLines(colors=color, names=run.label, widths=1.5), static=True)
        log_series(rec, path, run, plotted(name, run.ego_series[name]))
    log_plot_marks(rec, prefix, run, color)


def log_plot_marks(rec: rr.RecordingStream, prefix: str, run: RunSeries, color: tuple[int, int, int]) -> None:
    """Collisions, red lights and emergency brakes as markers on every plot, at the series' value then (TTC
    without a leader at the clip)."""
    picked = [k for k, kind in enumerate(run.event_kind) if kind in MARKED_EVENTS]
    if not picked:
        return
    at = run.event_time_ns[picked]
    ticks = tick_index(at, run.ego_time_ns)
    for name in EGO_SERIES:
        values = np.nan_to_num(plotted(name, run.ego_series[name])[ticks], nan=TTC_PLOT_MAX_S)
        path = f"{prefix}/{PLOT_MARKS_PATH}/{name}"
        rec.log(path, rr.SeriesPoints(colors=color, markers="cross", marker_sizes=6.0,
                                      names=f"{run.label} events"), static=True)
        rec.send_columns(path, indexes=times(run, at), columns=rr.Scalars.columns(scalars=values))


def log_references(rec: rr.RecordingStream, runs: Sequence[RunSeries]) -> None:
    """Horizontal lines over every run's whole span, once for all runs (``reference/<plot>/<k>``)."""
    ticked = [r for r in runs if r.ticks]
    if not ticked:
        return
    sim = np.array([min(int(r.ego_time_ns[0]) for r in ticked), max(int(r.ego_time_ns[-1]) for r in ticked)])
    longest = max(int(episode_time_ns(r.ego_time_ns, r.ego_time_ns, r.ego_episode).max()) for r in ticked)
    idx = [rr.TimeColumn(TIMELINE, duration=sim.astype("timedelta64[ns]")),
           rr.TimeColumn(EPISODE_TIMELINE, duration=np.array([0, longest]).astype("timedelta64[ns]"))]
    for name, lines in REFERENCES.items():
        for k, (value, label) in enumerate(lines):
            path = f"{REFERENCE_PATH}/{name}/{k}"
            rec.log(path, rr.SeriesLines(colors=REFERENCE_COLOR, names=label, widths=0.75), static=True)
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=[value, value]))


def event_level(kind: str) -> str:
    """rerun's text-log level of an event kind: collisions are errors, braking and red lights warnings."""
    if kind == "collision":
        return "ERROR"
    return "WARN" if kind in ("red_light", "emergency_brake") else "INFO"


def log_events(rec: rr.RecordingStream, prefix: str, run: RunSeries) -> None:
    """Run and episode events as text lines at their sim time, message first, naming the run."""
    if not len(run.event_time_ns):
        return
    lines = [f"{text} · {run.label}" for text in run.event_text]
    rec.send_columns(f"{prefix}/{Channel.EVENTS.entity_path}", indexes=times(run, run.event_time_ns),
                     columns=rr.TextLog.columns(text=lines, level=[event_level(k) for k in run.event_kind]))
