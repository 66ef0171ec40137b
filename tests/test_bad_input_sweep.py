"""The bad-input sweep (issue 12): every verb that reads a file, given each kind of bad file, and every verb on a
read-only home: exit 1 or 2, one line on stderr, no traceback, and the data home left exactly as it was. Issue 33:
every numeric flag out of its range, and Kafka client settings librdkafka refuses: exit 2, one line naming the
flag, nothing written.

Verbs run in this process (``drivelog.cli.main``), so an escaping exception fails the test with its traceback.
Root reads and writes through file modes, so the unreadable-file and read-only-home cases run the CLI as the
``nobody`` user (``setpriv``) in a subprocess when the tests run as root.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drivelog.cli import build_parser, main
from drivelog.commands._ranges import range_of

from .test_hardening import synthetic_run

Argv = Callable[[Path, Path], list[str]]

FILE_VERBS: dict[str, Argv] = {
    "index": lambda p, h: ["index", str(p), "--home", str(h), "--quiet"],
    "doctor": lambda p, h: ["doctor", str(p), "--home", str(h)],
    "replay": lambda p, h: ["replay", str(p), "--to", "null", "--home", str(h), "--quiet"],
    "view": lambda p, h: ["view", str(p), "--out", str(h / "out.rrd"), "--home", str(h)],
    "eval": lambda p, h: ["eval", "--checkpoint", str(p), "--episodes", "1", "--max-steps", "20", "--home", str(h),
                          "--quiet"],
    "record": lambda p, h: ["record", "--driver", f"policy:{p}", "--episodes", "1", "--max-steps", "20",
                            "--home", str(h), "--quiet"],
    "train": lambda p, h: ["train", "--resume", str(p), "--iterations", "1", "--home", str(h), "--quiet"],
    "train-replay": lambda p, h: ["train", "--source", f"replay:{p}", "--iterations", "1", "--home", str(h),
                                  "--quiet"],
    # an address nothing listens on: a bad config must be refused before any connection is tried
    "archive": lambda p, h: ["archive", "--kafka", "127.0.0.1:9", "--kafka-config", str(p), "--until-idle", "1",
                             "--home", str(h), "--quiet"],
    "actor": lambda p, h: ["actor", "--kafka", "127.0.0.1:9", "--kafka-config", str(p), "--episodes", "1",
                           "--home", str(h)],
}
"""Each verb's file-taking argument, filled with the bad path ``p`` (home ``h``)."""

BAD_FILES: dict[str, Callable[[Path], None]] = {
    "missing": lambda p: None,
    "empty": lambda p: p.write_bytes(b""),
    "mcap-10-bytes": lambda p: p.write_bytes(b"\x89MCAP0\r\n\x01\x02"),
    "random-bytes": lambda p: p.write_bytes(bytes((i * 193 + 71) % 256 for i in range(4096))),
    "directory": lambda p: p.mkdir(),
}

HOME_VERBS: dict[str, list[str]] = {
    "record": ["record", "--episodes", "1", "--max-steps", "20", "--quiet"],
    "index": ["index", "--quiet"],
    "train": ["train", "--iterations", "1", "--episodes-per-iteration", "1", "--max-steps", "20", "--quiet"],
    "eval": ["eval", "--driver", "idm", "--episodes", "1", "--max-steps", "20", "--quiet"],
    "compare": ["compare", "--seeds", "1", "--iterations", "1", "--episodes", "1", "--max-steps", "20"],
    "view": ["view", "syn"],
    "doctor": ["doctor", "cut", "--recover"],
    "demo": ["demo", "--episodes", "1", "--quiet"],
}
"""Verbs that write into the home; on a read-only home each must refuse in one line."""

READ_VERBS: dict[str, list[str]] = {
    "sql": ["sql", "SELECT count(*) AS n FROM runs"],
    "runs": ["runs"],
    "episodes": ["episodes"],
    "doctor": ["doctor", "syn"],
}
"""Verbs that only read the home: on a read-only home they answer (exit 0) or refuse in one line."""


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root``: (size, mtime) by relative path, the home's state to compare."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def store_home() -> Iterator[Path]:
    """A home with one indexed recording; world-readable so the ``nobody`` cases can read it."""
    root = Path(tempfile.mkdtemp(prefix="drivelog-sweep-"))
    root.chmod(0o755)
    home = root / "home"
    synthetic_run(home / "runs" / "syn.mcap")
    assert main(["index", "--home", str(home), "--quiet"]) == 0
    data = (home / "runs" / "syn.mcap").read_bytes()
    (home / "runs" / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])  # a crashed recorder's file
    yield home
    shutil.rmtree(root, ignore_errors=True)


def _check(code: int, err: str, *, allowed: tuple[int, ...] = (1, 2)) -> None:
    assert code in allowed, err
    if code:
        text = err.strip()
        assert "Traceback" not in text and len(text.splitlines()) == 1, text


def _fresh_home(store_home: Path, tmp: Path) -> Path:
    home = tmp / "home"
    shutil.copytree(store_home, home)
    return home


VALID_EMPTY = {"archive", "actor"}
"""Verbs whose file argument may be empty (an empty Kafka properties file sets nothing)."""


@pytest.mark.parametrize(("verb", "kind"), [(v, k) for v in FILE_VERBS for k in BAD_FILES
                                            if not (k == "empty" and v in VALID_EMPTY)])
def test_a_bad_file_gives_one_line(verb: str, kind: str, store_home: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    home = _fresh_home(store_home, tmp_path)
    before = snapshot(home)
    bad = tmp_path / f"bad-{kind}.mcap"
    BAD_FILES[kind](bad)
    capsys.readouterr()
    code = main(FILE_VERBS[verb](bad, home))
    _check(code, capsys.readouterr().err)
    assert snapshot(home) == before


def _as_nobody(args: list[str]) -> subprocess.CompletedProcess[str]:
    """``python -m drivelog ARGS`` as the unprivileged ``nobody`` user when we are root, else as ourselves."""
    prefix = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"] if os.geteuid() == 0 else []
    env = {**os.environ, "HOME": "/tmp", "MPLCONFIGDIR": "/tmp", "RERUN": "off"}
    return subprocess.run([*prefix, sys.executable, "-m", "drivelog", *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd="/")


@pytest.fixture
def shared_tmp() -> Iterator[Path]:
    """A temporary folder ``nobody`` can enter (pytest's tmp_path is private to its user)."""
    root = Path(tempfile.mkdtemp(prefix="drivelog-sweep-"))
    root.chmod(0o755)
    yield root
    shutil.rmtree(root, ignore_errors=True)


needs_setpriv = pytest.mark.skipif(os.geteuid() == 0 and shutil.which("setpriv") is None,
                                   reason="running as root without setpriv: file modes do not bind root")


@needs_setpriv
@pytest.mark.parametrize("verb", list(FILE_VERBS))
def test_an_unreadable_file_gives_one_line(verb: str, store_home: Path, shared_tmp: Path) -> None:
    home = shared_tmp / "home"
    shutil.copytree(store_home, home)
    subprocess.run(["chown", "-R", "65534:65534", str(home)], check=True) if os.geteuid() == 0 else None
    bad = shared_tmp / "unreadable.mcap"
    shutil.copy(store_home / "runs" / "syn.mcap", bad)
    bad.chmod(0o000)
    before = snapshot(home)
    done = _as_nobody(FILE_VERBS[verb](bad, home))
    _check(done.returncode, done.stderr)
    assert snapshot(home) == before


def _read_only_home(store_home: Path, shared_tmp: Path) -> Path:
    home = shared_tmp / "home"
    shutil.copytree(store_home, home)
    for path in [home, *home.rglob("*")]:
        path.chmod(0o555 if path.is_dir() else 0o444)
    return home


READ_ONLY_CASES = [(args, (1, 2)) for args in HOME_VERBS.values()] + [(args, (0, 1, 2)) for args in READ_VERBS.values()]
"""Writing verbs must refuse (exit 1 or 2); reading verbs may answer (exit 0) or refuse in one line."""


@needs_setpriv
@pytest.mark.parametrize(("args", "allowed"), READ_ONLY_CASES,
                         ids=[f"write-{v}" for v in HOME_VERBS] + [f"read-{v}" for v in READ_VERBS])
def test_a_read_only_home_refuses_writes_and_answers_reads(args: list[str], allowed: tuple[int, ...],
                                                           store_home: Path, shared_tmp: Path) -> None:
    home = _read_only_home(store_home, shared_tmp)
    before = snapshot(home)
    done = _as_nobody([*args, "--home", str(home)])
    _check(done.returncode, done.stderr, allowed=allowed)
    assert snapshot(home) == before


BIG = "99999999999999999999"
KAFKA_AT = ["--kafka", "127.0.0.1:9"]
"""An address nothing listens on: bad client settings must be refused before any connection is tried."""

RANGE_CASES: dict[str, tuple[list[str], str]] = {
    "record-max-steps": (["record", "--max-steps", BIG], "--max-steps"),
    "train-max-steps": (["train", "--max-steps", BIG], "--max-steps"),
    "eval-max-steps": (["eval", "--driver", "idm", "--max-steps", BIG], "--max-steps"),
    "compare-max-steps": (["compare", "--max-steps", BIG], "--max-steps"),
    "train-seed-float": (["train", "--seed", "1e20"], "--seed"),
    "train-seed-big": (["train", "--seed", BIG, "--iterations", "1"], "--seed"),
    "train-lr": (["train", "--lr", "1e308"], "--lr"),
    "train-hidden-huge": (["train", "--hidden", "99999999"], "--hidden"),
    "train-hidden-20000": (["train", "--hidden", "20000"], "--hidden"),
    "train-threads": (["train", "--threads", "1024"], "--threads"),
    "replay-rate": (["replay", "syn", "--to", "null", "--rate", "1e-300"], "--rate"),
    "replay-start": (["replay", "syn", "--to", "null", "--start", "1e308"], "--start"),
    "replay-episodes": (["replay", "syn", "--to", "null", "--episodes", f"0-{BIG}"], "--episodes"),
    "view-episodes": (["view", "syn", "--episodes", f"0-{BIG}"], "--episodes"),
    "compare-seeds": (["compare", "--seeds", "1e20"], "--seeds"),
    "compare-seeds-big": (["compare", "--seeds", BIG], "--seeds"),
    "compare-runs": (["compare", "--protocol", "paper", "--runs", BIG], "--runs"),
    "compare-bc-epochs": (["compare", "--bc-epochs", "-1"], "--bc-epochs"),
    "sql-max-rows": (["sql", "--max-rows", BIG, "SELECT 1"], "--max-rows"),
    "record-actor-radius-nan": (["record", "--actor-radius", "nan"], "--actor-radius"),
    "archive-until-idle-nan": (["archive", *KAFKA_AT, "--until-idle", "nan"], "--until-idle"),
    # SUMO takes seeds < 2**31; run seed r plays episode seeds r * 1000 + k
    "record-seed-sumo": (["record", "--seed", "2147483648"], "--seed"),
    "record-seed-episodes": (["record", "--seed", "2147484"], "--seed"),
    "record-kafka-X": (["record", *KAFKA_AT, "-X", "unknown.prop=1"], "-X"),
    "replay-kafka-X": (["replay", "syn", "--to", "kafka", *KAFKA_AT, "-X", "unknown.prop=1"], "-X"),
    "archive-kafka-X": (["archive", *KAFKA_AT, "-X", "unknown.prop=1", "--until-idle", "1"], "-X"),
    "actor-kafka-X": (["actor", *KAFKA_AT, "-X", "linger.ms=abc", "--episodes", "1"], "-X"),
    "record-kafka-config": (["record", *KAFKA_AT, "--kafka-config", "{props}"], "--kafka-config"),
    "archive-kafka-config": (["archive", *KAFKA_AT, "--kafka-config", "{props}", "--until-idle", "1"],
                             "--kafka-config"),
}
"""The hostile sweep's numeric and Kafka-setting cases (issue 33): argv, and the flag the one line must name."""


@pytest.mark.parametrize("case", list(RANGE_CASES))
def test_a_value_out_of_range_gives_one_line_naming_its_flag(case: str, store_home: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    home = _fresh_home(store_home, tmp_path)
    before = snapshot(home)
    props = tmp_path / "client.properties"
    props.write_text("security.protocol=bogus\n")
    args, flag = RANGE_CASES[case]
    capsys.readouterr()
    code = main([a.replace("{props}", str(props)) for a in args] + ["--home", str(home)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert flag in err, err
    assert snapshot(home) == before


def _actions(parser: argparse.ArgumentParser, path: str = "drivelog") -> Iterator[tuple[str, argparse.Action]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, f"{path} {name}")
        elif action.option_strings:
            yield path, action


def test_every_numeric_flag_has_a_range_shown_in_its_help() -> None:
    ranged = 0
    for verb, action in _actions(build_parser()):
        assert action.type not in (int, float), f"{verb} {action.option_strings[0]} is a number without a range"
        found = range_of(action.type)
        if found is not None:
            ranged += 1
            assert str(found) in (action.help or ""), f"{verb} {action.option_strings[0]}: no range in --help"
    assert ranged > 80  # every verb's counts, steps, seeds, rates and learner settings


def test_every_action_set_flag_offers_every_action_set() -> None:
    """``dataset build --action-set`` listed three of the four sets by hand, so a gentle-set dataset (release
    r3's actions) could not be built: every verb's flag offers the sets the simulator has."""
    from drivelog.ingest.sim.shaping import ACTION_SETS

    flags = [(verb, action) for verb, action in _actions(build_parser()) if "--action-set" in action.option_strings]
    assert {verb for verb, _ in flags} >= {"drivelog train", "drivelog record", "drivelog dataset build"}
    for verb, action in flags:
        assert list(action.choices or []) == list(ACTION_SETS), verb
