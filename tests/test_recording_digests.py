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
    ("urban", "idm"): "6a35420e62c3c1556cdc91860ca93b16cf8df605dbc0a194906b8a51170d7018",
    ("urban", "random"): "08b1f104e2ad7bb3d175db2c2903bb95dc1c5ed66e0337ef6667773dac3cb754",
    ("suburban", "idm"): "0a37ce2e9eb094df0287e34d510408b8f680c79f384164a2ea707cceab59bc33",
    ("suburban", "random"): "0546af5523c1dda38c9a2b3807df11b0217b482f899d9d1211a38a78916b9ec2",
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
