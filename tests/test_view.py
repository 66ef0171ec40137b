"""The rerun view: the .rrd passes ``rerun rrd verify`` and, read back, holds the recording's entities and counts."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.compute as pc
import pytest

from drivelog.cli import main
from drivelog.commands.view import demo_view
from drivelog.replay.rerun_view import entity_prefixes
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile

from .support import record_run

RUNS = ("view-idm", "view-random")
ENV = {**os.environ, "RERUN_ANALYTICS": "false"}


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("view-home")
    record_run(root, driver="idm", episodes=2, max_steps=60, run_id=RUNS[0])
    record_run(root, driver="random", episodes=1, max_steps=60, run_id=RUNS[1])
    return root


@pytest.fixture(autouse=True)
def rerun_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """conftest switches rerun off for the suite (RERUN=off); a view needs it on."""
    monkeypatch.setenv("RERUN", "on")


def _rerun_cli() -> str:
    found = Path(sys.executable).with_name("rerun")
    return str(found) if found.exists() else (shutil.which("rerun") or "rerun")


def _verify(path: Path) -> None:
    result = subprocess.run([_rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True,
                            env=ENV, timeout=120, check=False)
    assert result.returncode == 0, result.stderr


def _read_back(path: Path) -> dict[str, dict[str, int]]:
    """entity path → {"rows": n, "static_rows": n, "<Archetype:component>": total instances}."""
    from rerun.chunk import RrdReader

    found: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for chunk in RrdReader(path).stream():
        entry = found[chunk.entity_path]
        entry["static_rows" if chunk.is_static else "rows"] += chunk.num_rows
        batch = chunk.to_record_batch()
        for name, column in zip(batch.schema.names, batch.columns, strict=True):
            if ":" in name:
                entry[name] += int(pc.sum(pc.list_value_length(column)).as_py() or 0)
    return found


def _expected(path: Path) -> dict[str, int]:
    counts = {"ticks": 0, "ttc_finite": 0, "actor_states": 0, "actor_ticks": 0, "tls_points": 0, "events": 0}
    with RunFile(path) as run:
        for channel, record in run.records():
            if channel is Channel.EGO:
                assert isinstance(record, codec.Ego)
                counts["ticks"] += 1
                counts["ttc_finite"] += math.isfinite(record.ttc_s)
            elif channel is Channel.ACTORS:
                assert isinstance(record, codec.Actors)
                counts["actor_states"] += len(record)
                counts["actor_ticks"] += 1
            elif channel is Channel.TLS:
                assert isinstance(record, codec.Tls)
                counts["tls_points"] += sum(len(s) for s in record.state)  # a point per controlled link
            else:
                counts["events"] += 1
    return counts


def _check_run(found: dict[str, dict[str, int]], prefix: str, want: dict[str, int]) -> None:
    ego, actors, tls = (found[f"/{prefix}/{c.entity_path}"] for c in (Channel.EGO, Channel.ACTORS, Channel.TLS))
    assert ego["rows"] == ego["LineStrips2D:strips"] == ego["LineStrips2D:labels"] == want["ticks"]
    assert actors["rows"] == want["actor_ticks"] and actors["LineStrips2D:strips"] == want["actor_states"]
    assert tls["Points2D:positions"] == tls["Points2D:class_ids"] == want["tls_points"]
    for series in ("speed_mps", "accel_mps2", "jerk_mps3"):
        plot = found[f"/{prefix}/plots/{series}"]
        assert plot["rows"] == plot["Scalars:scalars"] == want["ticks"], series
    ttc = found[f"/{prefix}/plots/ttc_s"]  # a value per tick with a leader closing in, a gap otherwise
    assert ttc["Scalars:scalars"] == want["ttc_finite"] and ttc["rows"] <= want["ticks"]
    assert (ttc["Clear:is_recursive"] > 0) == (want["ttc_finite"] < want["ticks"])
    assert found[f"/{prefix}/{Channel.EVENTS.entity_path}"]["TextLog:text"] == want["events"]
    lanes = found[f"/{prefix}/world/map"]
    assert lanes["static_rows"] == 1 and lanes["rows"] == 0 and lanes["LineStrips2D:strips"] > 50


def test_view_of_one_run_verifies_and_matches_the_recording(home: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "one.rrd"
    assert main(["view", RUNS[0], "--home", str(home), "--out", str(out)]) == 0
    assert f"open it with: rerun {out}" in capsys.readouterr().out
    _verify(out)
    found = _read_back(out)
    _check_run(found, RUNS[0], _expected(home / "runs" / f"{RUNS[0]}.mcap"))
    assert not any(p.startswith(f"/{RUNS[1]}") for p in found)


def test_two_runs_side_by_side_in_one_recording(home: Path) -> None:
    assert main(["view", *RUNS, "--home", str(home)]) == 0
    out = Home(home).rerun / f"{RUNS[0]}+{RUNS[1]}.rrd"
    _verify(out)
    found = _read_back(out)
    for run_id in RUNS:
        _check_run(found, entity_prefixes([run_id])[0], _expected(home / "runs" / f"{run_id}.mcap"))
    from rerun.chunk import RrdReader

    reader = RrdReader(out)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1  # one timeline, one layout
    views = {c.entity_path.split("/")[2] for c in reader.stream(store=reader.blueprints()[0])
             if c.entity_path.startswith("/view/")}
    assert len(views) == 2 * 2 + 4 + 1  # two maps per run (network, following the ego), four plots, the log


def test_view_of_selected_episodes(home: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep1.rrd"
    assert main(["view", RUNS[0], "--home", str(home), "--episodes", "1", "--out", str(out)]) == 0
    with RunFile(home / "runs" / f"{RUNS[0]}.mcap") as run:
        ticks = sum(1 for ch, r in run.records([Channel.EGO]) if r.episode == 1)
    assert _read_back(out)[f"/{RUNS[0]}/world/ego"]["rows"] == ticks


def test_demo_hook_writes_the_rrd(home: Path) -> None:
    lines = demo_view(Home(home), RUNS[1])
    path = Home(home).rerun / f"{RUNS[1]}.rrd"
    assert path.exists() and any(f"rerun {path}" in line for line in lines)


def test_view_bad_input(home: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for args, needle in ((["view", RUNS[0], "--home", str(home), "--out", str(blocker / "x.rrd")], "--out"),
                         (["view", RUNS[0], "--home", str(home), "--out", str(tmp_path)], "is a directory"),
                         (["view", "ghost-run", "--home", str(home)], "unknown run 'ghost-run'"),
                         (["view", RUNS[0], "--home", str(home), "--episodes", "4"], "not in this run"),
                         (["view", str(tmp_path / "missing.mcap")], "no such file")):
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err


def test_view_says_so_when_rerun_is_switched_off(home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("RERUN", "off")
    assert main(["view", RUNS[0], "--home", str(home), "--out", str(tmp_path / "x.rrd")]) == 2
    assert "RERUN=off" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


def test_entity_prefixes_are_path_safe_and_unique() -> None:
    assert entity_prefixes(["a b/c", "a b/c", "ok-1.2"]) == ["a_b_c", "a_b_c_2", "ok-1.2"]


def test_view_out_never_replaces_a_file_unasked_nor_writes_into_the_store(
        home: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "kept.rrd"
    out.write_bytes(b"an earlier view")
    for target in (out, home / "runs" / f"{RUNS[1]}.mcap", home / "tables" / "x.rrd"):
        assert main(["view", RUNS[0], "--home", str(home), "--out", str(target)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--out" in err, err
    assert out.read_bytes() == b"an earlier view" and not (home / "tables" / "x.rrd").exists()
    assert main(["view", RUNS[0], "--home", str(home), "--out", str(out), "--overwrite"]) == 0
    _verify(out)
