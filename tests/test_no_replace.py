"""Issue 33: a training run, an evaluation or a recording is never silently replaced.

A name that exists is refused in one line (exit 2, naming the flag) unless ``--overwrite`` (or, for a training
run, ``--resume``); a process that holds a run's or an evaluation's name makes a second one be refused at once.
The concurrency cases hold the lock in the test itself, so they need no timing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelog.cli import main
from drivelog.errors import UsageError
from drivelog.store.home import Home, NameLock
from drivelog.store.mcap_io import RunWriter

TINY = ["--iterations", "1", "--episodes-per-iteration", "1", "--max-steps", "20", "--envs", "1", "--quiet"]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".locks" not in p.parts}


def _refused(capsys: pytest.CaptureFixture[str], code: int, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(n in err for n in needles), err
    return err


def test_run_writer_never_replaces_a_recording(tmp_path: Path) -> None:
    path = tmp_path / "taken.mcap"
    path.write_bytes(b"recorded earlier")
    with pytest.raises(UsageError, match="already recorded.*--run-id"):
        RunWriter(path).open()
    assert path.read_bytes() == b"recorded earlier"
    with RunWriter(path, overwrite=True):  # asked for: replaced by a whole recording
        pass
    assert path.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_train_refuses_a_name_taken_by_an_earlier_recording(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    home.runs.mkdir(parents=True)
    home.run_file("r1-i0000-e00").write_bytes(b"an earlier recording")  # `record --run-id r1-i0000-e00`
    before = _files(home.root)
    _refused(capsys, main(["train", "--run-name", "r1", *TINY, "--home", str(home.root)]),
             "training run 'r1' exists", "--run-name", "--overwrite")
    assert _files(home.root) == before and not (home.checkpoints / "r1").exists()


def test_train_overwrite_replaces_the_whole_run_and_resume_rerecords_its_own_rollouts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    stale = home.checkpoints / "r1" / "iter-0007.pt"  # an older run's last checkpoint: --resume would take it
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"seed 1, iteration 7")
    assert main(["train", "--run-name", "r1", "--overwrite", "--seed", "2", *TINY, "--home", str(home.root)]) == 0
    assert sorted(p.name for p in stale.parent.iterdir()) == ["iter-0000.pt", "iter-0001.pt"]
    orphan = home.run_file("r1-i0001-e00")  # a rollout recorded before a crash, never checkpointed
    orphan.write_bytes(b"torn")
    resume = ["train", "--resume", "r1", *TINY, "--iterations", "2", "--home", str(home.root)]
    assert main(resume) == 0
    assert "resuming r1" in capsys.readouterr().err
    assert orphan.read_bytes()[:8] == b"\x89MCAP0\r\n" and (stale.parent / "iter-0002.pt").is_file()
    _refused(capsys, main(["train", "--run-name", "r1", "--overwrite", "--resume", "r1", *TINY,
                           "--home", str(home.root)]), "--overwrite")


def test_a_second_train_of_one_run_is_refused_while_the_first_holds_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    with NameLock(home, "train-r1", busy="training run 'r1'", flag="--run-name"):  # the first process
        before = _files(home.root)
        _refused(capsys, main(["train", "--run-name", "r1", "--overwrite", *TINY, "--home", str(home.root)]),
                 "training run 'r1' is being written by another drivelog process", "--run-name")
        assert _files(home.root) == before and not (home.checkpoints / "r1").exists()


def test_a_second_eval_of_one_id_is_refused_while_the_first_holds_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    rows = home.tables / "evaluations" / "same.parquet"
    rows.parent.mkdir(parents=True)
    rows.write_bytes(b"the first evaluation's rows")
    argv = ["eval", "--driver", "idm", "--eval-id", "same", "--episodes", "1", "--max-steps", "20", "--quiet",
            "--home", str(home.root)]
    with NameLock(home, "eval-same", busy="evaluation 'same'", flag="--eval-id"):
        before = _files(home.root)
        _refused(capsys, main([*argv, "--overwrite"]), "evaluation 'same' is being written by another", "--eval-id")
        assert _files(home.root) == before
    _refused(capsys, main(argv), "evaluation 'same' exists", "--overwrite")  # after it: exists, refused
    assert rows.read_bytes() == b"the first evaluation's rows"
