"""The rerun view reads at a glance (issue 17): each checked on the .rrd's content, read back with rerun's reader.

A real idm run that stops at a red light (urban, seed 3, 240 ticks) checks boxes, the key, the ego's ring,
per-link signals at their stop lines, the following map and the layout; hand-built series check what real short runs rarely have (TTC gaps and clips,
collisions, red-light violations).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.replay.rerun_view import RUN_COLORS, write_view
from drivelog.replay.view_data import EGO_SERIES, RunSeries
from drivelog.replay.view_style import ViewClass
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile

from .test_view import _verify

Rows = dict[str, list[Any]]
"""Component or timeline column name → one value per row (a list of instances for components)."""


@pytest.fixture(autouse=True)
def rerun_on(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RERUN", "on")


def _read(path: Path, *, blueprint: bool = False) -> dict[str, Rows]:
    """Entity path → its rows (static rows under ``"<path>#static"``), from the recording or the blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    out: dict[str, Rows] = defaultdict(lambda: defaultdict(list))
    counts: dict[str, int] = defaultdict(int)
    for chunk in reader.stream(store=store) if store is not None else reader.stream():
        batch = chunk.to_record_batch()
        key = chunk.entity_path + ("#static" if chunk.is_static else "")
        rows, before = out[key], counts[key]
        for name in {*batch.schema.names, *rows} - {"rerun.controls.RowId"}:
            rows[name] += [None] * (before - len(rows[name]))  # columns stay aligned row by row
            if name not in batch.schema.names:
                rows[name] += [None] * batch.num_rows
                continue
            column = batch.column(name)
            rows[name] += (column.cast(pa.int64()) if pa.types.is_temporal(column.type) else column).to_pylist()
        counts[key] += batch.num_rows
    return out


def _rgb(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def _classes(found: dict[str, Rows], prefix: str) -> dict[int, tuple[str, tuple[int, int, int]]]:
    context = found[f"/{prefix}/world#static"]["AnnotationContext:context"][0][0]
    return {c["class_id"]: (c["class_description"]["info"]["label"], _rgb(c["class_description"]["info"]["color"]))
            for c in context}


@pytest.fixture(scope="module")
def red_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(mcap, rrd) of an idm run whose ego waits at a red light."""
    from .support import record_run

    root = tmp_path_factory.mktemp("red-home")
    record_run(root, driver="sumo", seed=3, episodes=1, max_steps=240, run_id="red")
    out = root / "red.rrd"
    from drivelog.commands.view import write_rrd

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RERUN", "on")
        write_rrd(Home(root), ["red"], out=out)
    return root / "runs" / "red.mcap", out


def test_vehicles_are_oriented_boxes_with_a_key(red_run: tuple[Path, Path]) -> None:
    mcap, out = red_run
    _verify(out)
    found = _read(out)
    classes = _classes(found, "red")
    assert {label for label, _ in classes.values()} >= {"ego", "vehicle", "signal red", "signal yellow",
                                                       "signal green"}
    ego_color = classes[ViewClass.EGO][1]
    assert ego_color == RUN_COLORS[0] and all(rgb != ego_color for c, (_, rgb) in classes.items() if c != 1)
    ego = found["/red/world/ego"]
    with RunFile(mcap) as run:
        egos = [r for _, r in run.records([Channel.EGO])]
    assert len(ego["LineStrips2D:strips"]) == len(egos)
    for strips in (ego["LineStrips2D:strips"][0], found["/red/world/actors"]["LineStrips2D:strips"][-1]):
        box = np.asarray(strips[0])
        sides = np.linalg.norm(np.diff(box, axis=0), axis=1)
        assert box.shape == (5, 2) and np.allclose(box[0], box[-1])
        assert np.allclose(sorted(sides), [1.8, 1.8, 4.5, 4.5], atol=1e-3)
    assert found["/red/world/ego#static"]["LineStrips2D:class_ids"] == [[ViewClass.EGO]]
    assert found["/red/world/actors#static"]["LineStrips2D:class_ids"] == [[ViewClass.VEHICLE]]
    assert len(found["/red/world/ego/heading"]["Arrows2D:vectors"]) == len(egos)
    assert all(label[0].startswith("sumo s3 · ") for label in ego["LineStrips2D:labels"])


_LINK_CLASSES = {"r": ViewClass.SIGNAL_RED, "R": ViewClass.SIGNAL_RED, "y": ViewClass.SIGNAL_YELLOW,
                 "Y": ViewClass.SIGNAL_YELLOW, "g": ViewClass.SIGNAL_GREEN, "G": ViewClass.SIGNAL_GREEN}
"""SUMO's link state chars as the view must class them (``o``, ``O``: off)."""


def _network(mcap: Path, tmp: Path) -> RoadNet:
    with RunFile(mcap) as run:
        name, data = next((n, d) for n, d in run.attachments().items() if n.endswith(".net.xml"))
    (tmp / name).write_bytes(data)
    return RoadNet.load(tmp / name)


def _by_time(rows: Rows, *names: str) -> list[tuple[Any, ...]]:
    """The rows' values of ``names``, in sim_time order."""
    order = np.argsort(rows["sim_time"], kind="stable")
    return [tuple(rows[n][k] for n in names) for k in order]


def test_signals_per_link_at_their_stop_lines(red_run: tuple[Path, Path], tmp_path: Path) -> None:
    """One point per controlled link, at the end of a lane entering its light's junction, classed by that link's
    own char; where the ego waits at a red light, its lane's stop line shows red while the light has green or
    yellow links (a whole-light colour would have said "go")."""
    mcap, out = red_run
    net = _network(mcap, tmp_path)
    with RunFile(mcap) as run:
        egos = [r for _, r in run.records([Channel.EGO]) if isinstance(r, codec.Ego)]
        lights = [r for _, r in run.records([Channel.TLS]) if isinstance(r, codec.Tls)]
    ends = {tl: np.array([ln.shape[-1] for e in net.edges.values() if e.to_node == tl for ln in e.lanes])
            for tl in net.tls}
    rows = _by_time(_read(out)["/red/world/tls"], "Points2D:positions", "Points2D:class_ids")
    assert len(rows) == len(lights) == len(egos)
    waited = 0
    for ego, light, (positions, classes) in zip(egos, lights, rows, strict=True):
        chars = "".join(light.state)
        assert classes == [int(_LINK_CLASSES.get(c, ViewClass.SIGNAL_OFF)) for c in chars]
        xy = np.asarray(positions)
        at_light = np.repeat(light.id, [len(s) for s in light.state])
        for tl in set(light.id):  # every link on the stop line of a lane entering its junction
            gaps = np.linalg.norm(xy[at_light == tl][:, None, :] - ends[tl][None, :, :], axis=2).min(axis=1)
            assert gaps.max() <= 1.6, (tl, gaps.max())  # within half a lane width of a lane's end
        if ego.tls_state == "r" and ego.speed_mps < 0.1:
            lane_end = next(ln.shape[-1] for e in net.edges.values() for ln in e.lanes if ln.id == ego.lane_id)
            mine = np.linalg.norm(xy - lane_end, axis=1) <= 1.6
            assert ViewClass.SIGNAL_RED in [classes[k] for k in np.flatnonzero(mine)], ego.step
            light_chars = light.state[light.id.index(at_light[mine][0])]
            assert set(light_chars) & set("gGyY"), light_chars  # the same light lets others go
            waited += 1
    assert waited >= 10, "the ego should wait at a red light for a while"
    labels = _by_time(_read(out)["/red/world/ego"], "LineStrips2D:labels")
    for e, (label,) in zip(egos, labels, strict=True):
        if e.tls_state == "r":
            assert label[0].endswith(f"red in {e.tls_distance_m:.0f} m"), label


def test_the_ego_stands_out_on_the_network_map(red_run: tuple[Path, Path], tmp_path: Path) -> None:
    """A ring in the run's colour around the ego, its radius 2% of the network's diagonal (many times a
    vehicle), drawn in the whole-network view and left out of the 100 m view."""
    mcap, out = red_run
    found, layout = _read(out), _read(out, blueprint=True)
    xmin, ymin, xmax, ymax = _network(mcap, tmp_path).bounds
    rings = found["/red/world/ego/marker"]["LineStrips2D:strips"]
    boxes = found["/red/world/ego"]["LineStrips2D:strips"]
    assert len(rings) == len(boxes) > 0
    assert found["/red/world/ego/marker#static"]["LineStrips2D:class_ids"] == [[ViewClass.EGO]]
    for ring, box in zip(rings, boxes, strict=True):
        centre = np.asarray(box[0])[:4].mean(axis=0)
        radius = np.linalg.norm(np.asarray(ring[0]) - centre, axis=1)
        assert radius.min() == pytest.approx(radius.max(), rel=1e-3)
        assert radius.min() >= max(0.019 * math.hypot(xmax - xmin, ymax - ymin), 10.0, 3 * 4.5)
    queries = {rows["ViewBlueprint:space_origin"][0][0]: layout[f"{path}/ViewContents"]["ViewContents:query"][0]
               for path, rows in layout.items() if "ViewBlueprint:space_origin" in rows
               and rows["ViewBlueprint:space_origin"][0][0].startswith("/red/world")}
    assert "- /red/world/ego/marker" in queries["/red/world/follow"]
    assert not any("marker" in q for q in queries["/red/world/north_up"])


def test_trail_to_the_cursor_and_a_map_that_follows(red_run: tuple[Path, Path]) -> None:
    _, out = red_run
    found, layout = _read(out), _read(out, blueprint=True)
    ticks = len(found["/red/world/ego"]["sim_time"])
    trail = found["/red/world/ego_trail"]
    assert len(trail["Points2D:positions"]) == ticks and "/red/world/ego_trail#static" in found
    assert "Points2D:positions" not in found["/red/world/ego_trail#static"]  # no static future path
    follow = found["/red/world/follow"]
    assert len(follow["Transform3D:translation"]) == ticks
    assert found["/red/world/ego"]["episode_time"][0] == 0 and found["/red/world/ego"]["sim_time"][0] == 0
    origins = {rows["ViewBlueprint:space_origin"][0][0]: path for path, rows in layout.items()
               if "ViewBlueprint:space_origin" in rows}
    assert {"/red/world/north_up", "/red/world/follow"} <= set(origins)
    bounds = layout[origins["/red/world/follow"] + "/VisualBounds2D"]["VisualBounds2D:range"][0][0]
    assert bounds == {"x_range": [-50.0, 50.0], "y_range": [-50.0, 50.0]}
    for origin in ("/red/world/north_up", "/red/world/follow"):
        ranges = layout[f"{origins[origin]}/ViewContents/overrides/red/world/ego_trail/visualizers"]
        timelines = {r["timeline"]: r for r in ranges["VisibleTimeRanges:ranges"][0]}
        assert set(timelines) == {"sim_time", "episode_time"}
        assert all(r["range"] == {"start": None, "end": 0} for r in timelines.values())  # from the start to the cursor


def test_one_run_layout(red_run: tuple[Path, Path]) -> None:
    _, out = red_run
    layout = _read(out, blueprint=True)
    for panel in ("/blueprint_panel", "/selection_panel"):
        assert layout[panel]["PanelBlueprint:state"] == [[2]]  # collapsed
    time_panel = next(rows for rows in layout.values() if "TimePanelBlueprint:play_state" in rows)
    assert time_panel["TimePanelBlueprint:play_state"] == [[3]]  # following: the cursor opens at the run's end
    root = next(rows for rows in layout.values() if "ContainerBlueprint:col_shares" in rows)
    shares, contents = root["ContainerBlueprint:col_shares"][0], root["ContainerBlueprint:contents"][0]
    maps = [k for k, c in enumerate(contents) if "ViewBlueprint:class_identifier" in layout["/" + c]
            and layout["/" + c]["ViewBlueprint:class_identifier"] == [["2D"]]]
    assert len(maps) == 2 and sum(shares[k] for k in maps) / sum(shares) >= 0.6
    legends = [rows["PlotLegend:visible"] for path, rows in layout.items() if path.endswith("/PlotLegend")]
    assert legends == [[[False]]] * 4  # one run: no legend
    columns = next(rows for path, rows in layout.items() if path.endswith("/TextLogColumns"))
    shown = [(c["kind"], c["visible"]) for c in columns["TextLogColumns:text_log_columns"][0]]
    assert shown == [(3, True), (2, True), (1, False)]  # message, level, entity path hidden


def _series(label: str, *, t0_s: float = 0.0) -> RunSeries:
    """Two episodes of 40 ticks: TTC +inf, then closing from 30 s to 0.2 s, then +inf; a red light and a
    collision in episode 1."""
    n = 80
    t = (np.arange(n) * 50_000_000 + int(t0_s * 1e9)).astype(np.int64)
    ttc = np.full(n, math.inf)
    ttc[50:70] = np.linspace(30.0, 0.2, 20)
    ego = {name: np.linspace(-5.0, 5.0, n) for name in EGO_SERIES} | {"ttc_s": ttc}
    kinds = ["run_start", "episode_start", "episode_end", "episode_start", "red_light", "collision", "episode_end"]
    at = t[[0, 0, 39, 40, 55, 69, 69]]
    return RunSeries(
        run_id=f"run-{label}", label=label, network_name=None, lanes=[], ego_time_ns=t,
        ego_xy=np.column_stack([np.arange(n, dtype=float), np.zeros(n)]), ego_episode=(np.arange(n) >= 40) * 1,
        ego_heading_deg=np.full(n, 90.0), ego_tls_state=[""] * n, ego_tls_distance_m=np.full(n, math.inf),
        ego_series=ego, actor_time_ns=np.zeros(0, np.int64), actor_counts=np.zeros(0, np.int64),
        actor_xy=np.zeros((0, 2), np.float32), actor_angle_deg=np.zeros(0, np.float32),
        tls_time_ns=np.zeros(0, np.int64), tls_counts=np.zeros(0, np.int64), tls_xy=np.zeros((0, 2), np.float32),
        tls_link_state="", event_time_ns=at, event_kind=kinds, event_text=[f"{k} (x)" for k in kinds],
        event_episode=np.array([0, 0, 0, 1, 1, 1, 1]))


@pytest.fixture
def synthetic(tmp_path: Path) -> Callable[[list[RunSeries]], dict[str, Rows]]:
    def view(runs: list[RunSeries]) -> dict[str, Rows]:
        out = tmp_path / "synthetic.rrd"
        write_view(runs, out=out)
        _verify(out)
        return _read(out) | {f"blueprint:{k}": v for k, v in _read(out, blueprint=True).items()}
    return view


def test_ttc_gaps_clips_and_reference_lines(synthetic: Callable[[list[RunSeries]], dict[str, Rows]]) -> None:
    found = synthetic([_series("idm s7")])
    ttc = found["/run-idm_s7/plots/ttc_s"]
    values = [v[0] for v in ttc["Scalars:scalars"] if v]
    assert len(values) == 20 and max(values) == 10.0 and min(values) == pytest.approx(0.2)
    clears = [t for t, c in zip(ttc["sim_time"], ttc["Clear:is_recursive"], strict=True) if c]
    assert clears == [0, 70 * 50_000_000]  # a gap starts at tick 0 and after the leader is gone
    assert found["/run-idm_s7/plots/ttc_s#static"]["SeriesLines:names"] == [["idm s7"]]
    refs = {found[f"{p}#static"]["SeriesLines:names"][0][0]: found[p]["Scalars:scalars"]
            for p in found if p.startswith("/reference/") and not p.endswith("#static")}
    assert {name.split(":")[0]: rows[0][0] for name, rows in refs.items()} == {
        "0.5 s": 0.5, "5 s": 5.0, "10 s": 10.0, "emergency brake -4 m/s²": -4.0}
    names = [r["ViewBlueprint:display_name"][0][0] for r in found.values() if r.get("ViewBlueprint:display_name")]
    title = next(n for n in names if n.startswith("TTC"))
    assert "clipped to 0–10" in title
    ttc_view = next(p.removeprefix("blueprint:") for p, r in found.items()
                    if r.get("ViewBlueprint:display_name") == [[title]])
    low, high = found[f"blueprint:{ttc_view}/ScalarAxis"]["ScalarAxis:range"][0][0]
    assert low < 0.0 and high > 10.0 and high - low <= 12.0  # 0-10 s fills the plot, no line on an edge
    assert all(low < value < high for value in (0.5, 5.0, 10.0, *values))


def test_events_marked_on_map_plots_and_log(synthetic: Callable[[list[RunSeries]], dict[str, Rows]]) -> None:
    found = synthetic([_series("idm s7")])
    marks = found["/run-idm_s7/world/events"]
    assert [c[0] for c in marks["Points2D:class_ids"]] == [ViewClass.RED_LIGHT, ViewClass.COLLISION]
    assert [p[0][0] for p in marks["Points2D:positions"]] == [55.0, 69.0]  # where the ego was then
    assert marks["episode_time"] == [15 * 50_000_000, 29 * 50_000_000]
    for name in EGO_SERIES:
        assert len(found[f"/run-idm_s7/plots/events/{name}"]["Scalars:scalars"]) == 2, name
    log = found["/run-idm_s7/events"]
    levels = {t[0]: lv[0] for t, lv in zip(log["TextLog:text"], log["TextLog:level"], strict=True)}
    assert levels["red_light (x) · idm s7"] == "WARN" and levels["collision (x) · idm s7"] == "ERROR"
    assert levels["episode_start (x) · idm s7"] == "INFO"


def test_runs_side_by_side_with_overlaid_plots(synthetic: Callable[[list[RunSeries]], dict[str, Rows]]) -> None:
    found = synthetic([_series("idm s7"), _series("ppo s7", t0_s=100.0)])
    egos = {_classes(found, p)[ViewClass.EGO][1] for p in ("run-idm_s7", "run-ppo_s7")}
    assert len(egos) == 2
    plots = [r for r in found.values() if r.get("ViewBlueprint:class_identifier") == [["TimeSeries"]]]
    assert len(plots) == 4
    legends = [r["PlotLegend:visible"] for p, r in found.items() if p.endswith("/PlotLegend")]
    assert legends == [[[True]]] * 4
    queries = [r["ViewContents:query"][0] for p, r in found.items() if p.endswith("/ViewContents")]
    speed = next(q for q in queries if "/run-idm_s7/plots/speed_mps" in q)
    assert "/run-ppo_s7/plots/speed_mps" in speed
    for p in ("run-idm_s7", "run-ppo_s7"):  # each run's ring, in its own run's colour
        assert found[f"/{p}/world/ego/marker#static"]["LineStrips2D:class_ids"] == [[ViewClass.EGO]]
        assert len(found[f"/{p}/world/ego/marker"]["LineStrips2D:strips"]) == 80
    second = found["/run-ppo_s7/world/ego"]
    assert second["sim_time"][0] == 100_000_000_000 and second["episode_time"][0] == 0
