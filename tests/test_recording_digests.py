"""Recordings are a contract: the same arguments give the same bytes, release after release.

The digests below were taken from recordings made by the code before the sub-package restructure (issue 13);
any change to what a recording holds (a message's bytes, its log time, the embedded network or routes) changes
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
    ("urban", "idm"): "1979a3e46c32c8aac88bca1f8456883607a8815ecb3222789a535713d2d3abcf",
    ("urban", "random"): "c5fa8c6bd9678aae1928377b2f0ee6ec2ae2a30177149e64c4b0517839e2a843",
    ("suburban", "idm"): "b786cb62e13293d189ebf692ec7667d47c5c55deb5fef5df64361dafeaca0df5",
    ("suburban", "random"): "53e903c3cd6600b257955a967fd341c31e2c7ccb2cf0527a982c303ac7473c8d",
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
