"""The rerun view of runs. With :mod:`.rerun_world` and :mod:`.rerun_plots` (split by role to stay small), the
only modules of drivelog that import rerun.

Every run is logged under its own prefix on two timelines, ``sim_time`` and ``episode_time``; the entity paths,
maps, plots and event log are described in docs/view.md. Bulk series go through ``send_columns`` (one call per
entity); the blueprint is declared in :func:`blueprint`, apart from logging. Functions take a caller-owned
``rr.RecordingStream``; nothing here touches rerun's global recording. Analytics: the caller's environment
decides (``RERUN_ANALYTICS=false``)."""

from __future__ import annotations

import dataclasses
import re
import uuid
from collections.abc import Sequence
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.api import VisualizerLike
from rerun.encodings import EntityPathLike

from drivelog.errors import UsageError
from drivelog.replay.rerun_plots import event_level, log_events, log_plots, log_references
from drivelog.replay.rerun_world import log_world
from drivelog.replay.view_data import EGO_SERIES, RunSeries
from drivelog.replay.view_style import (
    EGO_MARKER_PATH,
    EPISODE_TIMELINE,
    FOLLOW_HALF_WINDOW_M,
    FOLLOW_PATH,
    MARKS_PATH,
    NORTH_UP_PATH,
    PLOT_MARKS_PATH,
    PLOT_TITLES,
    PLOTS_PATH,
    REFERENCE_PATH,
    RUN_COLORS,
    TIMELINE,
    TLS_COLORS,
    TRAIL_PATH,
    TTC_AXIS_S,
    TTC_PLOT_MAX_S,
    tls_class,
)
from drivelog.store.channels import Channel
from drivelog.store.output import OutFile, out_file

__all__ = ["APP_ID", "EPISODE_TIMELINE", "RUN_COLORS", "TIMELINE", "TLS_COLORS", "TTC_PLOT_MAX_S", "blueprint",
           "entity_prefixes", "event_level", "new_stream", "tls_class", "write_view"]

APP_ID = "drivelog"
MAP_SHARE = 0.65
"""Share of the window the maps take (width for one run, height for several)."""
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


def _map_views(prefix: str) -> tuple[rrb.Spatial2DView, rrb.Spatial2DView]:
    """The whole network (north up) with the ego's ring, and a 100 m window following the ego (its box is
    big enough there: no ring); trail and marks up to the cursor."""
    up_to_cursor = rrb.VisibleTimeRanges([
        rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(),
                             end=rrb.TimeRangeBoundary.cursor_relative())
        for timeline in (TIMELINE, EPISODE_TIMELINE)])
    overrides: dict[EntityPathLike, VisualizerLike] = {f"/{prefix}/{path}": up_to_cursor
                                                       for path in (TRAIL_PATH, MARKS_PATH)}
    contents = f"/{prefix}/world/**"
    half = FOLLOW_HALF_WINDOW_M
    whole = rrb.Spatial2DView(name=f"{prefix} map", origin=f"/{prefix}/{NORTH_UP_PATH}", contents=contents,
                              overrides=overrides)
    follow = rrb.Spatial2DView(name=f"{prefix} ego ±{half:g} m", origin=f"/{prefix}/{FOLLOW_PATH}",
                               contents=[f"+ {contents}", f"- /{prefix}/{EGO_MARKER_PATH}"], overrides=overrides,
                               visual_bounds=rrb.VisualBounds2D(x_range=[-half, half], y_range=[-half, half]))
    return whole, follow


def _plot_views(prefixes: Sequence[str]) -> list[rrb.TimeSeriesView]:
    """One plot per quantity, every run overlaid, over the whole timeline; a legend only for several runs."""
    whole = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    views = []
    for name in EGO_SERIES:
        contents = [f"/{p}/{path}/{name}" for p in prefixes for path in (PLOTS_PATH, PLOT_MARKS_PATH)]
        axis_y = rrb.ScalarAxis(range=TTC_AXIS_S) if name == "ttc_s" else None
        views.append(rrb.TimeSeriesView(
            name=PLOT_TITLES[name], contents=[*contents, f"/{REFERENCE_PATH}/{name}/**"],
            axis_x=rrb.TimeAxis(view_range=whole), axis_y=axis_y,
            plot_legend=rrb.PlotLegend(visible=len(prefixes) > 1)))
    return views


def _events_view(prefixes: Sequence[str]) -> rrb.TextLogView:
    """Message first, then the level; the entity path column hidden (each message names its run)."""
    columns = rrb.TextLogColumns(timeline_columns=[TIMELINE], text_log_columns=[
        rrb.encodings.TextLogColumn("body"), rrb.encodings.TextLogColumn("loglevel"),
        rrb.encodings.TextLogColumn("entitypath", visible=False)])
    return rrb.TextLogView(name="events", contents=[f"/{p}/{Channel.EVENTS.entity_path}" for p in prefixes],
                           columns=columns)


def blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    """One run: both maps (:data:`MAP_SHARE` of the width) beside the plots and the event log. Several runs:
    each run's maps side by side on top (:data:`MAP_SHARE` of the height), the overlaid plots and the log
    below. Side panels collapsed."""
    maps = [_map_views(p) for p in prefixes]
    plots, events = _plot_views(prefixes), _events_view(prefixes)
    map_parts, rest = round(MAP_SHARE * 20), 20 - round(MAP_SHARE * 20)
    if len(maps) == 1:
        whole, follow = maps[0]
        layout: rrb.Container = rrb.Horizontal(
            whole, follow, rrb.Vertical(*plots, events),
            column_shares=[map_parts * 3 / 5, map_parts * 2 / 5, rest])
    else:
        columns = [rrb.Vertical(whole, follow, row_shares=[3, 2]) for whole, follow in maps]
        layout = rrb.Vertical(rrb.Horizontal(*columns), rrb.Horizontal(rrb.Grid(*plots), events,
                                                                       column_shares=[3, 1]),
                              row_shares=[map_parts, rest])
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following"),
                         collapse_panels=True)


def _distinct_labels(runs: Sequence[RunSeries]) -> list[RunSeries]:
    """The runs, with their run ids as labels where two would share one (legends must tell them apart)."""
    labels = [r.label for r in runs]
    if len(set(labels)) == len(labels):
        return list(runs)
    return [dataclasses.replace(r, label=r.run_id) for r in runs]


def write_view(runs: Sequence[RunSeries], *, out: Path | OutFile | None = None, spawn: bool = False) -> list[str]:
    """Log ``runs`` into one recording, saved to ``out`` or streamed to a spawned viewer; returns the prefixes.

    A saved ``.rrd`` is complete (footer written) when this returns; it is written whole under a temporary
    name first (``drivelog.store.output``: a plain path is replaced, an :class:`OutFile` follows its checks).
    """
    if (out is None) == (not spawn):
        raise ValueError("write_view needs exactly one of out= and spawn=True")
    if out is None:
        rec = new_stream([r.run_id for r in runs])
        rec.spawn(default_blueprint=blueprint(entity_prefixes([r.run_id for r in runs])))
        return _log_runs(rec, runs)
    target = out if isinstance(out, OutFile) else out_file(out, home=None, overwrite=True)
    with target.writing() as tmp:
        rec = new_stream([r.run_id for r in runs])
        rec.save(tmp, default_blueprint=blueprint(entity_prefixes([r.run_id for r in runs])))
        prefixes = _log_runs(rec, runs)
        if not tmp.is_file() or not tmp.stat().st_size:
            raise UsageError(f"rerun could not write {target.given}", flag=target.flag)
    return prefixes


def _log_runs(rec: rr.RecordingStream, runs: Sequence[RunSeries]) -> list[str]:
    """Log every run under its prefix, then flush and disconnect the stream."""
    prefixes = entity_prefixes([r.run_id for r in runs])
    rec.send_recording_name(" vs ".join(r.run_id for r in runs))
    runs = _distinct_labels(runs)
    for k, (prefix, run) in enumerate(zip(prefixes, runs, strict=True)):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        log_world(rec, prefix, run, color)
        log_plots(rec, prefix, run, color)
        log_events(rec, prefix, run)
    log_references(rec, runs)
    rec.flush()
    rec.disconnect()
    return prefixes
