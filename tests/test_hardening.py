"""Hardening (issue 12): names are not paths, recordings are not replaced, short files, every SQL type in every
format, unwritable homes, output that survives a kill. Most cases need no SUMO: they fail before it loads."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from drivelog.cli import main
from drivelog.errors import ConfigError, DrivelogError, FormatError
from drivelog.store import codec
from drivelog.store.channels import TICK_NS
from drivelog.store.home import NAME_MAX_CHARS, Home, check_name
from drivelog.store.mcap_io import MAGIC, RUN_METADATA, RunFile, RunWriter, WriterConfig, salvage

BAD_NAMES = ["../../x", "/abs/x", "a/b", ".hidden", "-dash", "", "a b", "x\n", "ü", "a" * (NAME_MAX_CHARS + 1)]


def _one_line(capsys: pytest.CaptureFixture[str], code: int, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


def synthetic_run(path: Path, run_id: str = "syn", ticks: int = 40) -> Path:
    """A small, complete drivelog recording written without SUMO (several chunks of 1 KiB)."""
    last = (ticks - 1) * TICK_NS
    records: list[codec.Record] = [codec.Event(0, 0, 0, "run_start"), codec.Event(0, 0, 0, "episode_start")]
    records += [codec.Ego(episode=0, step=k, sim_time_ns=k * TICK_NS, speed_mps=k / 10) for k in range(ticks)]
    records += [codec.Event(0, ticks - 1, last, "episode_end", outcome="timeout"),
                codec.Event(0, ticks - 1, last, "run_end")]
    with RunWriter(path, WriterConfig(chunk_size=1024)) as out:
        out.add_metadata(RUN_METADATA, {"run_id": run_id, "scenario": "urban", "seed": 0})
        for record in records:
            out.write_record(record, publish_time_ns=record.sim_time_ns)  # the same bytes every time
    return path


# ------------------------------------------------------------------------------ 1. run ids are names
@pytest.mark.parametrize("name", ["a", "urban-idm-s7-20261213T003000-ab12", "A.b_c-9", "a" * NAME_MAX_CHARS])
def test_check_name_accepts_names(name: str) -> None:
    assert check_name(name, flag="--run-id") == name


@pytest.mark.parametrize("name", BAD_NAMES)
def test_check_name_refuses_paths_and_odd_names(name: str) -> None:
    with pytest.raises(ConfigError, match="--run-id") as info:
        check_name(name, flag="--run-id", what="run id")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", ["../../escaped", "ABS", "a/b", "a" * (NAME_MAX_CHARS + 1)])
def test_record_refuses_a_run_id_that_is_a_path(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                name: str) -> None:
    home = tmp_path / "deep" / "home"
    if name == "ABS":
        name = str(tmp_path / "abs" / "x")
    code = main(["record", "--run-id", name, "--home", str(home), "--max-steps", "5", "--quiet"])
    _one_line(capsys, code, "--run-id")
    assert not list(tmp_path.rglob("*.mcap"))  # nothing written, inside the home or outside it


def test_train_compare_and_eval_check_their_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = ["--home", str(tmp_path)]
    long = "a" * (NAME_MAX_CHARS + 1)  # letters only: the configs' own patterns accept it, the length does not
    # each also carries a bad pair of flags (each in its range) the config would name first: the name is checked
    # before anything but the command line's own ranges
    envs = ["--episodes-per-iteration", "1", "--envs", "2"]
    seeds = ["--seed-base", "599999", "--episodes", "2000"]  # its second run seed is past the val split's end
    _one_line(capsys, main(["train", "--run-name", long, *envs, *home]), "--run-name")
    _one_line(capsys, main(["train", "--run-name", "../x", *envs, *home]), "--run-name")
    _one_line(capsys, main(["compare", "--name", long, "--seeds", "1", "--sweep-seeds", "2", *home]), "--name")
    _one_line(capsys, main(["eval", "--driver", "idm", "--eval-id", "../../x", *seeds, *home]), "--eval-id")
    _one_line(capsys, main(["eval", "--driver", "idm", "--eval-id", "/tmp/x", *seeds, *home]), "--eval-id")


def test_view_default_file_stays_in_the_home(tmp_path: Path) -> None:
    from drivelog.commands.view import default_out

    home = Home(tmp_path / "home")
    for runs in (["../../evil"], ["/abs/dir/run.mcap"], ["..", "/"], ["x/../../y.mcap", "r2"],
                 [f"run-{i:03d}-" + "z" * 40 for i in range(20)]):
        out = default_out(home, runs)
        assert out.parent == home.rerun and out.suffix == ".rrd", (runs, out)
        assert len(out.name) <= 255 and not out.name.startswith("."), out.name  # one file name, not hidden
    assert default_out(home, ["r1", "dir/r2.mcap"]).name == "r1+r2.rrd"


# --------------------------------------------------------------------- 2. recordings are not replaced
def test_record_refuses_to_replace_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    taken = tmp_path / "runs" / "taken.mcap"
    taken.parent.mkdir(parents=True)
    taken.write_bytes(b"precious")
    code = main(["record", "--run-id", "taken", "--home", str(tmp_path), "--max-steps", "5", "--quiet"])
    _one_line(capsys, code, "--run-id", "--overwrite", str(taken))
    assert taken.read_bytes() == b"precious"


def test_record_overwrite_replaces_and_says_where_first(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    taken = tmp_path / "runs" / "taken.mcap"
    taken.parent.mkdir(parents=True)
    taken.write_bytes(b"old")
    code = main(["record", "--run-id", "taken", "--overwrite", "--home", str(tmp_path), "--max-steps", "5",
                 "--quiet"])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert out[:2] == ["run taken", f"file {taken}"]  # first, before the episodes
    with RunFile(taken) as run:
        assert run.run_info()["run_id"] == "taken"


def test_sql_out_is_replaced_whole_or_not_at_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from drivelog.commands import sql

    out = tmp_path / "result.csv"
    out.write_text("previous result\n")

    def torn(table: Any, fmt: str, stream: io.TextIOBase, max_rows: int) -> None:
        stream.write("half a ")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sql, "_write", torn)
    argv = ["sql", "SELECT 1 AS x", "--out", str(out), "--overwrite", "--home", str(tmp_path)]
    _one_line(capsys, main(argv), "--out")
    assert out.read_text() == "previous result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.csv"]  # no temporary file left
    monkeypatch.undo()
    assert main(argv) == 0
    assert out.read_bytes() == b"x\n1\n"


# ------------------------------------------------------------------------------ 3. short and odd files
@pytest.mark.parametrize("size", [8, 10, 36, 44])
def test_short_mcap_files_give_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], size: int) -> None:
    path = tmp_path / "short.mcap"
    path.write_bytes((MAGIC + bytes(range(64)))[:size])
    for args in (["doctor", str(path)], ["doctor", "--recover", str(path)],
                 ["replay", str(path), "--to", "null", "--quiet"],
                 ["view", str(path), "--out", str(tmp_path / "v.rrd")],
                 ["index", str(path), "--home", str(tmp_path / "home"), "--quiet"]):
        _one_line(capsys, main(args), str(path), "truncated", f"{size} bytes")
    assert path.read_bytes() == (MAGIC + bytes(range(64)))[:size]  # --recover touched nothing
    with pytest.raises(FormatError, match="truncated"):
        RunFile(path)
    with pytest.raises(FormatError, match="truncated"):
        salvage(path)


def test_every_prefix_and_damaged_byte_is_our_error(tmp_path: Path) -> None:
    """Readers raise drivelog errors (one line at the CLI) for any torn or damaged file, never a foreign one."""
    from drivelog.replay import RunSource
    from drivelog.store.checks import check_run

    whole = synthetic_run(tmp_path / "whole.mcap", ticks=20).read_bytes()
    damaged = [whole[:n] for n in [*range(64), *range(64, len(whole), 17)]]
    damaged += [whole[:i] + bytes([whole[i] ^ 0xFF]) + whole[i + 1:] for i in range(0, len(whole), 37)]
    path = tmp_path / "case.mcap"
    for data in damaged:
        path.write_bytes(data)
        for read in (check_run, salvage, lambda p: list(RunSource(p))):
            try:
                read(path)
            except DrivelogError:
                pass


# ------------------------------------------------------------------- 4. every type in every format
TYPES = {  # column -> (SQL, its JSON value); None: not compared (random or client-dependent)
    "h": ("1::HUGEINT", 1), "big": ("170141183460469231731687303715884105727::HUGEINT",
                                     170141183460469231731687303715884105727),
    "d": ("1.5::DECIMAL(10,2)", 1.5), "d30": ("0.1::DECIMAL(38,30)", 0.1), "b": ("'\\xAA'::BLOB", "aa"),
    "s": ("{'a': 1, 'b': '\\x01'::BLOB}", {"a": 1, "b": "01"}), "l": ("[1, NULL]", [1, None]),
    "m": ("MAP {'k': 1}", {"k": 1}), "mi": ("MAP {1: 'x'}", {"1": "x"}),
    "dt": ("DATE '2024-01-02'", "2024-01-02"), "t": ("TIME '01:02:03'", "01:02:03"),
    "ts": ("TIMESTAMP '2024-01-02 03:04:05'", "2024-01-02 03:04:05"),
    "tsns": ("'2024-01-01 00:00:00.123456789'::TIMESTAMP_NS", "2024-01-01 00:00:00.123456789"),
    "tsinf": ("'infinity'::TIMESTAMP", "infinity"), "dinf": ("'-infinity'::DATE", "-infinity"),
    "iv": ("INTERVAL '1 year 2 months 3 days 04:05:06.7'", "1 year 2 months 3 days 04:05:06.7"),
    "ivn": ("-INTERVAL 90 MINUTE", "-01:30:00"), "u": ("uuid()", None),
    "nan": ("'nan'::DOUBLE", None), "inf": ("'-inf'::FLOAT", None), "tz": ("TIMESTAMPTZ '2024-01-02 03:04:05+00'", None),
    "e": ("'a'::ENUM('a', 'b')", "a"), "bit": ("'0101'::BIT", None), "nul": ("NULL", None),
    "nest": ("[{'x': [1.5::DECIMAL(4,1), 'nan'::DOUBLE]}]", [{"x": [1.5, None]}]), "q": ("'x,\"y\"'", 'x,"y"'),
}
TYPES_QUERY = "SELECT " + ", ".join(f"{sql} AS {name}" for name, (sql, _) in TYPES.items())


def _refuse(name: str) -> None:
    raise AssertionError(f"not strict JSON: {name}")


def test_sql_renders_every_type_in_every_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = ["--home", str(tmp_path)]
    assert main(["sql", TYPES_QUERY, "--format", "json", *home]) == 0
    row = json.loads(capsys.readouterr().out, parse_constant=_refuse)
    assert list(row) == list(TYPES)
    for name, (_sql, want) in TYPES.items():
        if want is not None:
            assert row[name] == want, name
    assert row["nan"] is None and row["inf"] is None and row["nul"] is None and len(row["u"]) == 36
    assert main(["sql", TYPES_QUERY, "--format", "csv", *home]) == 0
    out = capsys.readouterr().out
    assert "\r" not in out and out.endswith("\n")
    header, fields = list(csv.reader(io.StringIO(out)))
    assert header == list(TYPES) and len(fields) == len(TYPES)
    got = dict(zip(header, fields))
    assert (got["d"], got["b"], got["nan"], got["nul"], got["q"]) == ("1.50", "aa", "nan", "", 'x,"y"')
    assert json.loads(got["s"]) == {"a": 1, "b": "01"} and got["iv"] == "1 year 2 months 3 days 04:05:06.7"
    assert main(["sql", TYPES_QUERY, "--format", "table", "--max-rows", "0", *home]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == list(TYPES) and table[-1] == "(1 row)"


def test_sql_sums_and_settings_render(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = ["--home", str(tmp_path)]
    for fmt in ("json", "csv", "table"):
        assert main(["sql", "SELECT sum(steps) AS s, avg(steps) AS a FROM episodes", "--format", fmt, *home]) == 0
    capsys.readouterr()
    code = main(["sql", "SELECT * FROM duckdb_settings()", "--format", "csv", *home])
    if code == 2:  # a store that refuses table functions outside it: nothing more to check here
        return
    out = capsys.readouterr().out
    assert code == 0 and "\r" not in out and len(list(csv.reader(io.StringIO(out)))) > 10
    assert main(["sql", "SELECT * FROM duckdb_settings()", "--format", "json", *home]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert all(json.loads(line, parse_constant=_refuse) for line in lines)


# ------------------------------------------------------------------------------------ 5. permissions
def test_index_on_a_home_it_cannot_create(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = synthetic_run(tmp_path / "syn.mcap")
    blocker = tmp_path / "file"
    blocker.write_text("a regular file")
    _one_line(capsys, main(["index", str(run), "--home", str(blocker / "home"), "--quiet"]), "--home")


def test_index_when_the_lock_cannot_be_opened(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = synthetic_run(tmp_path / "syn.mcap")
    home = tmp_path / "home"
    (home / ".index.lock").mkdir(parents=True)  # open(..., "a+") fails, as on a home the user cannot write
    _one_line(capsys, main(["index", str(run), "--home", str(home), "--quiet"]), "--home", str(home))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod; the lock case above covers the path")
def test_index_on_a_read_only_home(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = synthetic_run(tmp_path / "syn.mcap")
    home = tmp_path / "home"
    (home / "tables").mkdir(parents=True)
    home.chmod(0o500)
    try:
        _one_line(capsys, main(["index", str(run), "--home", str(home), "--quiet"]), "--home")
    finally:
        home.chmod(0o700)


def test_doctor_takes_home_and_run_ids(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = synthetic_run(Home(tmp_path).run_file("syn"))
    assert main(["doctor", "syn", "--home", str(tmp_path)]) == 0
    assert capsys.readouterr().out.startswith(f"{path}: ok;")
    assert main(["doctor", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True
    _one_line(capsys, main(["doctor", "nope", "--home", str(tmp_path)]), "unknown run 'nope'")


# ------------------------------------------------------------------------------- 6. survives a kill
def test_record_says_run_and_file_before_it_is_killed(tmp_path: Path) -> None:
    path = tmp_path / "runs" / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "drivelog", "record", "--run-id", "killed", "--episodes", "3",
                             "--home", str(tmp_path), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        out, err = proc.communicate()
    assert path.exists(), err.decode()
    assert out.decode().splitlines()[:2] == ["run killed", f"file {path}"]


def test_doctor_recover_never_replaces_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    whole = synthetic_run(tmp_path / "whole.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    earlier = cut.with_name("cut.mcap.crashed")
    earlier.write_bytes(b"an earlier recovery's original")
    _one_line(capsys, main(["doctor", str(cut), "--recover"]), "cut.mcap.crashed exists")
    assert earlier.read_bytes() == b"an earlier recovery's original" and cut.stat().st_size == len(whole) * 2 // 3
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"keep me")
    _one_line(capsys, main(["doctor", str(cut), "--recover", "--out", str(taken)]), "--out")
    assert taken.read_bytes() == b"keep me"
    earlier.unlink()
    assert main(["doctor", str(cut), "--recover"]) == 0  # in place: the original kept beside it
    assert earlier.stat().st_size == len(whole) * 2 // 3 and main(["doctor", str(cut)]) in (0, 1)
