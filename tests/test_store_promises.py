"""The store keeps its promises (issue 33): doctor checks every CRC the MCAP format has, one bad recording
does not stop the index, a copied home indexes in place, ``--max-steps`` takes only what the store holds."""

from __future__ import annotations

import io
import shutil
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import DataEnd
from mcap.stream_reader import StreamReader

from drivelog.cli import main
from drivelog.errors import ConfigError, FormatError
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store import codec
from drivelog.store.catalog import CatalogWriter
from drivelog.store.channels import TICK_NS, Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RUN_METADATA, RunFile, RunWriter, WriterConfig

from .test_hardening import synthetic_run

NETWORK = b"<net>" + bytes(range(256)) * 8 + b"</net>"


def _run_with_attachment(path: Path) -> bytes:
    """A synthetic run with an attachment (as the recorder attaches the network); its bytes."""
    synthetic_run(path)
    with RunFile(path) as run:
        records = list(run.messages())
    with RunWriter(path, WriterConfig(chunk_size=1024), overwrite=True) as out:  # rewrites the synthetic run
        out.add_metadata(RUN_METADATA, {"run_id": "syn", "scenario": "urban", "seed": 0})
        out.add_attachment("urban.net.xml", NETWORK, create_time_ns=1)
        for m in records:
            out.copy_message(m.channel.topic, m.log_time_ns, m.data, m.publish_time_ns, m.sequence)
    return path.read_bytes()


def _damaged(whole: bytes, at: int) -> bytes:
    return whole[:at] + bytes([whole[at] ^ 0xFF]) + whole[at + 1:]


def _where(whole: bytes) -> dict[str, tuple[int, str]]:
    """Byte offsets to damage -> the words doctor's problem line has for each."""
    summary_start = struct.unpack_from("<Q", whole, len(whole) - 8 - 20)[0]  # the footer's first field
    summary = make_reader(io.BytesIO(whole)).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[0]
    return {"attachment": (whole.index(NETWORK) + 100, "attachment 'urban.net.xml'"),
            "summary": (summary_start + 200, "summary section's CRC"),  # in a schema's bytes
            "chunk": (chunk.chunk_start_offset + chunk.chunk_length - 20, "chunk 1"),
            "metadata": (whole.index(b"scenario"), "data section's CRC")}


def test_new_files_carry_a_data_section_crc_the_mcap_library_accepts(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _run_with_attachment(path)
    with open(path, "rb") as f:
        ends = [r for r in StreamReader(f, validate_crcs=True).records if isinstance(r, DataEnd)]
    assert len(ends) == 1 and ends[0].data_section_crc != 0


@pytest.mark.parametrize("part", ["attachment", "summary", "chunk", "metadata"])
def test_doctor_finds_every_damaged_crc(tmp_path: Path, capsys: pytest.CaptureFixture[str], part: str) -> None:
    whole = _run_with_attachment(tmp_path / "whole.mcap")
    assert main(["doctor", str(tmp_path / "whole.mcap")]) == 0
    assert ": ok;" in capsys.readouterr().out
    at, words = _where(whole)[part]
    path = tmp_path / f"{part}.mcap"
    path.write_bytes(_damaged(whole, at))
    assert main(["doctor", str(path)]) == 1
    out, err = capsys.readouterr()
    assert out.startswith(f"{path}: problems;") and words in out and err == "", (out, err)
    assert "Traceback" not in out


def test_a_damaged_attachment_is_our_error_for_its_readers(tmp_path: Path) -> None:
    whole = _run_with_attachment(tmp_path / "whole.mcap")
    with RunFile(tmp_path / "whole.mcap") as run:
        assert run.attachments() == {"urban.net.xml": NETWORK}
    path = tmp_path / "bad.mcap"
    path.write_bytes(_damaged(whole, _where(whole)["attachment"][0]))
    with RunFile(path) as run, pytest.raises(FormatError, match="attachment 'urban.net.xml' does not match its CRC"):
        run.attachments()


def test_doctor_finds_a_message_written_after_run_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """What an archive held when it took a forged message past the run's end (seq N+1, every header right)."""
    path = tmp_path / "forged.mcap"
    synthetic_run(path)
    with RunFile(path) as run:
        records = sorted(run.messages(), key=lambda m: m.sequence)
    last = codec.decode(Channel.EGO, next(m.data for m in reversed(records) if m.channel is Channel.EGO))
    forged = codec.Ego(episode=last.episode, step=last.step + 1, sim_time_ns=last.sim_time_ns + TICK_NS)
    with RunWriter(path, WriterConfig(chunk_size=1024), overwrite=True) as out:  # rewrites the synthetic run
        out.add_metadata(RUN_METADATA, {"run_id": "syn", "scenario": "urban", "seed": 0})
        for m in records:
            out.copy_message(m.channel.topic, m.log_time_ns, m.data, m.publish_time_ns, m.sequence)
        out.copy_message(Channel.EGO.topic, forged.sim_time_ns, codec.encode(forged), 0, len(records) + 1)
    assert main(["doctor", str(path)]) == 1
    assert "1 message(s) written after the run_end event" in capsys.readouterr().out


# ------------------------------------------------------------ 2. one bad recording does not stop the index
def _run_the_store_cannot_hold(path: Path, run_id: str) -> None:
    """A recording whose session says ``max_steps`` 2**31 (what ``--max-steps 2147483648`` wrote)."""
    synthetic_run(path, run_id=run_id)
    with RunFile(path) as run:
        records = list(run.messages())
    with RunWriter(path, WriterConfig(chunk_size=1024), overwrite=True) as out:  # rewrites the synthetic run
        out.add_metadata(RUN_METADATA, {"run_id": run_id, "scenario": "urban", "seed": 0,
                                        "session": {"max_steps": 2**31}})
        for m in records:
            out.copy_message(m.channel.topic, m.log_time_ns, m.data, m.publish_time_ns, m.sequence)


def test_index_goes_on_past_a_run_the_store_cannot_hold(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    synthetic_run(home.run_file("good-a"), run_id="good-a")
    _run_the_store_cannot_hold(home.run_file("big"), "big")
    synthetic_run(home.run_file("good-b"), run_id="good-b")
    assert main(["index", "--home", str(home.root), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    lines = [line for line in err if line.startswith("drivelog index: error:")]
    assert len(lines) == 1 and "run big" in lines[0] and "max_steps = 2147483648" in lines[0], err
    assert "Traceback" not in "\n".join(err)
    assert main(["sql", "SELECT run_id FROM runs ORDER BY run_id", "--format", "csv",
                 "--home", str(home.root)]) == 0
    assert capsys.readouterr().out.split() == ["run_id", "good-a", "good-b"]
    assert not [p for p in home.tables.rglob("big-*")]  # no part of it left behind
    assert main(["index", "--home", str(home.root), "--quiet"]) == 1  # and again: the same one line
    assert sum("run big" in line for line in capsys.readouterr().err.splitlines()) == 1


def test_the_index_of_a_bad_file_still_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = Home(tmp_path / "home")
    _run_the_store_cannot_hold(home.run_file("big"), "big")
    home.run_file("junk").write_bytes(b"not a recording")
    assert main(["index", "--home", str(home.root), "--quiet"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 2


MAX_STEPS_VERBS = {
    "record": ["record", "--episodes", "1", "--max-steps", "2147483648"],
    "eval": ["eval", "--driver", "idm", "--episodes", "1", "--max-steps", "2147483648"],
    "actor": ["actor", "--kafka", "127.0.0.1:9", "--max-steps", "2147483648"],
    "train": ["train", "--iterations", "1", "--max-steps", "2147483648"],
    "compare": ["compare", "--max-steps", "2147483648"],
    "compare-eval": ["compare", "--eval-max-steps", "2147483648"],
    "compare-protocol": ["compare", "--protocol", "paper", "--max-steps", "2147483648"],
}


@pytest.mark.parametrize("verb", sorted(MAX_STEPS_VERBS))
def test_max_steps_past_what_the_store_holds_is_refused_at_the_flag(
        verb: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = tmp_path / "home"
    assert main([*MAX_STEPS_VERBS[verb], "--home", str(home)]) == 2
    err = capsys.readouterr().err.strip()
    flag = "--eval-max-steps" if verb == "compare-eval" else "--max-steps"
    # refused at parse time by the flag's own range (tighter than what the store holds: SessionConfig's check,
    # [1, 2147483647], guards callers that are not the command line)
    assert len(err.splitlines()) == 1 and f"argument {flag}: '2147483648' is not an integer in [1, " in err, err
    assert not home.exists()


def test_max_steps_the_store_holds_is_taken() -> None:
    assert SessionConfig(max_steps=2**31 - 1).max_steps == 2**31 - 1
    with pytest.raises(ConfigError, match=r"\[1, 2147483647\]"):
        SessionConfig(max_steps=2**31)


# ------------------------------------------------------------------------ 3. a copied home indexes in place
def _catalog_paths(home: Path) -> list[tuple[str, str]]:
    with CatalogWriter(home / "catalog.duckdb") as cat:
        runs = {row["run_id"]: row["path"] for row in cat.rows("runs")}
        return sorted((row["path"], runs[row["run_id"]]) for row in cat.rows("files"))


def _index_copy(src: Path, dst: Path, capsys: pytest.CaptureFixture[str]) -> str:
    shutil.copytree(src, dst)  # as cp -r: new mtimes, same bytes
    capsys.readouterr()
    assert main(["index", "--home", str(dst)]) == 0
    out, err = capsys.readouterr()
    assert "already indexed" not in err and f"{src}/" not in out + err, (out, err)
    assert _catalog_paths(dst) == [("runs/a.mcap", "runs/a.mcap"), ("runs/b.mcap", "runs/b.mcap")]
    assert main(["sql", "SELECT count(*) AS n FROM episodes", "--format", "csv", "--home", str(dst)]) == 0
    assert capsys.readouterr().out.split() == ["n", "2"]
    return out


def _two_runs(home: Path) -> None:
    synthetic_run(home / "runs" / "a.mcap", run_id="a")
    synthetic_run(home / "runs" / "b.mcap", run_id="b")
    assert main(["index", "--home", str(home), "--quiet"]) == 0


def test_a_copied_home_indexes_without_warnings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _two_runs(tmp_path / "H")
    assert _catalog_paths(tmp_path / "H") == [("runs/a.mcap", "runs/a.mcap"), ("runs/b.mcap", "runs/b.mcap")]
    out = _index_copy(tmp_path / "H", tmp_path / "H2", capsys)
    assert "2 file(s): 2 unchanged" in out  # same bytes: nothing re-read


def test_a_catalog_with_absolute_paths_is_read_and_made_relative(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    home = tmp_path / "H"
    _two_runs(home)
    with CatalogWriter(home / "catalog.duckdb") as cat:  # what store 1.1 wrote: absolute paths
        for table in ("files", "runs"):
            cat.con.execute(f"UPDATE {table} SET path = ? || '/' || path", [str(home.resolve())])
    _index_copy(home, tmp_path / "H2", capsys)  # a copy of the old catalog
    assert main(["index", "--home", str(home)]) == 0  # and the old catalog in place
    assert "unchanged" in capsys.readouterr().out
    assert _catalog_paths(home) == [("runs/a.mcap", "runs/a.mcap"), ("runs/b.mcap", "runs/b.mcap")]


def test_a_file_outside_the_home_keeps_its_absolute_path(tmp_path: Path) -> None:
    outside = synthetic_run(tmp_path / "elsewhere" / "c.mcap", run_id="c")
    assert main(["index", str(outside), "--home", str(tmp_path / "H"), "--quiet"]) == 0
    assert _catalog_paths(tmp_path / "H") == [(str(outside.resolve()), str(outside.resolve()))]
