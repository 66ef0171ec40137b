"""``drivelog doctor``: check a recording and salvage what a crashed recorder left."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from drivelog.commands._home import add_home, resolve_home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("doctor", help="check a recording; --recover salvages a crashed one",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="RUN|FILE", help="run id (see drivelog runs) or path of an .mcap file")
    p.add_argument("--recover", action="store_true",
                   help="write every whole message into a finished file; the original is kept as FILE.crashed")
    p.add_argument("--out", type=Path, default=None, help="with --recover: write here instead of in place")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check a recording (CRCs, schemas, 50 ms tick grid, episode starts and ends, run end).

    examples:
      drivelog doctor drivelog-data/runs/urban-idm-s7-....mcap
      drivelog doctor --recover drivelog-data/runs/urban-idm-s7-....mcap
      drivelog doctor urban-idm-s7-20261213T003000-ab12 --home /tmp/dl      # a run id, found in the home
    Every CRC the file has is checked (each chunk's, each attachment's, the data section's, the summary's).
    Exit code 0 when healthy (or recovered), 1 when problems were found (a CRC that does not match
    included), 2 for a file that is not MCAP or not a drivelog recording.
    A run recorded with --kafka whose Kafka copy is incomplete (delivery failed) gets a "kafka copy
    incomplete" line, with how many messages did not arrive; the file itself is still judged on its own.
    """
    from drivelog.store.channels import KAFKA_PREFIX
    from drivelog.store.checks import check_run, report_json
    from drivelog.store.home import Home, resolve_run

    path = resolve_run(args.file, Home(resolve_home(args.home)))
    report = check_run(path)
    kafka = _kafka_copy(path) if report.complete else None
    if args.json:
        print(report_json(report) if kafka is None else
              json.dumps({**json.loads(report_json(report)), "kafka": kafka}))
    else:
        state = "ok" if report.ok else ("truncated" if not report.complete else "problems")
        counts = ", ".join(f"{k} {v}" for k, v in sorted(report.messages.items()))
        print(f"{path}: {state}; {report.ticks} ticks, episodes {report.episodes_ended}/"
              f"{report.episodes_started} ended, last sim time {report.last_sim_time_ns / 1e9:.2f} s; {counts}")
        for problem in report.problems:
            print(f"  - {problem}")
        if kafka is not None and not kafka.get("complete", True):
            prefix = kafka.get("topic_prefix", KAFKA_PREFIX)
            print(f"  note: kafka copy incomplete: {_kafka_line(kafka)}; republish it with: drivelog replay "
                  f"{path} --to kafka --kafka {kafka.get('bootstrap', 'HOST:PORT')} --rate max"
                  + (f" --topic-prefix {prefix}" if prefix != KAFKA_PREFIX else ""))
    if not args.recover or report.complete:
        if args.recover:
            print("nothing to recover: the file is complete")
        return 0 if report.ok else 1
    return _recover(path, args.out, Home(resolve_home(args.home)))


def _recover(path: Path, out: Path | None, home: Any) -> int:
    """Recover a torn recording: into ``out``, or in place with the original kept as ``<file>.crashed``
    (never replacing a file; on a write failure the original goes back where it was). ``out`` follows
    ``drivelog.store.output`` and is never a file that exists, nor one of the data home's own."""
    from drivelog.errors import ConfigError
    from drivelog.store.mcap_io import recover
    from drivelog.store.output import out_file

    if out is not None:
        target = out_file(out, home=home, overwrite=False, hint="recovery never replaces a file: choose another --out")
        with target.writing() as tmp:
            found = recover(path, tmp)
        print(f"recovered {len(found.messages)} messages into {out}")
        return 0
    src, dst = path.with_name(path.name + ".crashed"), path
    if src.exists():  # an earlier recovery's original: never replaced
        raise ConfigError(f"{src} exists (an earlier recovery's original); move it away or pass --out",
                          flag="--recover")
    try:
        path.replace(src)
    except OSError as exc:
        raise ConfigError(f"cannot recover {path} in place: {(exc.strerror or str(exc)).lower()} in {path.parent}; "
                          "pass --out FILE", flag="--recover") from exc
    try:
        found = recover(src, dst)
    except OSError as exc:
        if not dst.exists():
            src.replace(dst)  # the crashed file goes back where it was: nothing recorded is lost
        raise ConfigError(f"cannot write {dst}: {exc.strerror.lower() if exc.strerror else exc}",
                          flag="--recover") from exc
    print(f"recovered {len(found.messages)} messages into {dst} (original kept as {src})")
    return 0


def _kafka_copy(path: Path) -> dict[str, Any] | None:
    """The file's Kafka delivery record (written by the recorder when delivery failed), or None (also for
    metadata that damage makes unreadable: the check has reported the damage)."""
    from drivelog.errors import FormatError
    from drivelog.ingest.recorder import KAFKA_METADATA
    from drivelog.store.mcap_io import RunFile, decode_metadata

    try:
        with RunFile(path) as run_file:
            raw = run_file.metadata().get(KAFKA_METADATA)
    except FormatError:
        return None
    return None if raw is None else decode_metadata(raw)


def _kafka_line(kafka: dict[str, Any]) -> str:
    counts = (f"{kafka['undelivered']} of {kafka['sent']} messages not delivered"
              if "undelivered" in kafka and "sent" in kafka else "delivery failed")
    return f"{counts} to {kafka.get('bootstrap', 'Kafka')} ({kafka.get('error', 'no detail')})"
