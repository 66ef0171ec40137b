"""Recordings are a contract: the same arguments give the same bytes, release after release.

The digests below were retaken when session settings gained ``lane_changes`` (session format 4: ``run_start``
names it; nothing recorded drives differently: with the key left out the old digests come back); any change to what a recording holds (a message's bytes, its log time, the embedded network or routes) changes
them. When a change of format is meant, bump ``FORMAT_VERSION`` and retake them (``python -m
tests.test_recording_digests`` prints the new ones), saying why in the commit."""

from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

import pytest
from mcap.reader import make_reader

from .support import record_run

CASES: dict[tuple[str, str], str] = {
    ("urban", "idm"): "e4da5bbac250fcb7b00a38c8587a1eb86830284936aeea8eb695150b1739a71e",
    ("urban", "random"): "172cc2ae6ac6112e1229de9897be9a6866f3e765da68c4b082cca4bb77ccbb14",
    ("suburban", "idm"): "863502100ddbe52c06d33f0524e005b0aaf09e978a3a5ad8276c66d3b7e018d2",
    ("suburban", "random"): "00e84afc8142ee5f0374167b7eac5237057c9cb6e7a56c80b5800a67fa756616",
}
"""(scenario, driver) -> sha256 of a two-episode, 120-tick recording with seed 7 (see :func:`digest`)."""


def digest(path: Path) -> str:
    """sha256 over every message (topic, log time, bytes, in file order) and every attachment (name, bytes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            h.update(channel.topic.encode() + b"\0" + message.log_time.to_bytes(8, "little"))
            h.update(len(message.data).to_bytes(8, "little") + message.data)
        f.seek(0)
        for attachment in make_reader(f).iter_attachments():
            h.update(attachment.name.encode() + b"\0" + len(attachment.data).to_bytes(8, "little"))
            h.update(attachment.data)
    return h.hexdigest()


def _record(root: Path, scenario: str, driver: str) -> Path:
    return record_run(root, scenario=scenario, driver=driver, seed=7, episodes=2, max_steps=120).path


@pytest.mark.parametrize(("scenario", "driver"), sorted(CASES))
def test_recording_bytes_match_the_pinned_digest(tmp_path: Path, scenario: str, driver: str) -> None:
    assert digest(_record(tmp_path, scenario, driver)) == CASES[(scenario, driver)]


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        for i, (scenario, driver) in enumerate((s, d) for s in ("urban", "suburban") for d in ("idm", "random")):
            print(f'    ("{scenario}", "{driver}"): "{digest(_record(Path(tmp) / str(i), scenario, driver))}",',
                  file=sys.stdout)
