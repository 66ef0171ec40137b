"""Recordings are a contract: the same arguments give the same bytes, release after release.

The digests below were retaken when session settings gained ``guard`` (session format 3: ``run_start`` names
it, and the random driver's skills now drive inside SUMO's safety checks by default); any change to what a recording holds (a message's bytes, its log time, the embedded network or routes) changes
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
    ("urban", "idm"): "7768e660da4af5e485d78fbd12a1993b7186d6c8eede814471de4701c6c9c109",
    ("urban", "random"): "cbfe52d7db0c270f7ce4eac6695a3a9a5ae3f47fc54a288b38d3404dfc9f2b7a",
    ("suburban", "idm"): "13f8faf82431be19ca18755a5fe4679606679d4e940bc0cb45524d4de9f8ac61",
    ("suburban", "random"): "c61eba6dfa7142b889b30b9fcc5e640b277ba96e0b057371e5afe21ff30817c2",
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
