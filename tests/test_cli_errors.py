"""Bad input: one clear line on stderr, exit code 2, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from .support import run_cli


def _assert_one_line_error(result, needle: str) -> None:
    assert result.returncode == 2, (result.stdout, result.stderr)
    err = result.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert needle in err


@pytest.mark.parametrize(("args", "needle"), [
    (["record", "--scenario", "moon"], "unknown scenario 'moon'"),
    (["record", "--driver", "teleport"], "unknown driver 'teleport'"),
    (["record", "--episodes", "0"], "--episodes"),
    (["record", "--episodes", "two"], "--episodes: 'two' is not an integer in [1, 999]"),
])
def test_record_bad_input(tmp_path: Path, args: list[str], needle: str) -> None:
    _assert_one_line_error(run_cli(*args, "--home", str(tmp_path)), needle)


def test_record_unwritable_home(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    _assert_one_line_error(run_cli("record", "--home", str(blocker / "home")), "--home")


def test_doctor_on_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"hello, not mcap" * 10)
    _assert_one_line_error(run_cli("doctor", str(bogus)), "not an MCAP file")
    _assert_one_line_error(run_cli("doctor", str(tmp_path / "missing.mcap")), "no such file")


def test_every_named_verb_is_registered_and_a_misspelt_one_fails_at_start_up(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from drivelog import cli

    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(cli.COMMAND_MODULES)  # type: ignore[arg-type]
    monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "evall"))
    with pytest.raises(ModuleNotFoundError, match="drivelog.commands.evall"):
        cli.build_parser()


FOREIGN_FLAGS = {
    # SUMO's and netgenerate's options (ingest/sim/session.py, ingest/sim/networks.py), kafka-storage's (ingest/kafka/broker.py)
    "--begin", "--collision", "--ignore-route-errors", "--no-step-log", "--no-warnings", "--step-length",
    "--time-to-teleport", "--default", "--edge-files", "--grid", "--no-turnarounds", "--node-files",
    "--output-file", "--roundabouts", "--tls", "--standalone",
    # git's (train/bundle.py asks git rev-parse --short HEAD)
    "--short",
}


def test_the_code_names_only_flags_that_exist() -> None:
    """Every ``--flag`` in the packages' docstrings, help texts and errors is one of drivelog's (or a named
    foreign tool's): an error that tells the user to change a flag that does not exist is a dead end."""
    import argparse
    import re

    from drivelog import cli
    from drivelog.train import bundle

    flags: set[str] = set()

    def walk(parser: argparse.ArgumentParser) -> None:
        for action in parser._actions:
            flags.update(o for o in action.option_strings if o.startswith("--"))
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    walk(sub)

    walk(cli.build_parser())
    walk(bundle.build_parser())  # python -m drivelog.train.bundle's own flags
    root = Path(__file__).resolve().parents[1]
    unknown: dict[str, str] = {}
    for package in ("drivelog", "store", "ingest", "replay", "train"):
        for path in sorted((root / package).rglob("*.py")):
            for match in re.finditer(r"(?<![\w-])--([a-z][a-z0-9-]*[a-z0-9])(?![\w-])", path.read_text()):
                flag = f"--{match.group(1)}"
                if flag not in flags and flag not in FOREIGN_FLAGS and "foo-bar" not in flag:
                    unknown.setdefault(flag, str(path.relative_to(root)))
    assert not unknown, unknown


def test_a_full_disk_is_one_line_and_exit_1(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    """An OSError a command does not handle (here ENOSPC, as a recording's last chunk write hit it) ends the
    command with one line on stderr and exit 1, not a traceback."""
    import errno
    import os

    from drivelog import cli
    from drivelog.commands import doctor

    def full(_args: object) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(doctor, "run", full)
    assert cli.main(["doctor", str(tmp_path / "x.mcap")]) == 1
    err = capsys.readouterr().err
    assert err == "drivelog doctor: error: No space left on device\n"


def test_scenarios_takes_home_like_every_command(tmp_path: Path, capsys) -> None:
    """README: every command takes --home. ``scenarios`` refused it (exit 2); it lists the same scenarios."""
    from drivelog.cli import main

    assert main(["scenarios", "--home", str(tmp_path / "home")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("urban") and "suburban" in out
    assert not (tmp_path / "home").exists()  # nothing to write: the scenarios are built in
