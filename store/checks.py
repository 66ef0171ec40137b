"""Health checks of run files: what ``drivelog doctor`` reports."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from drivelog.errors import FormatError, TruncatedError
from drivelog.store import codec
from drivelog.store.channels import TICK_NS, Channel
from drivelog.store.mcap_io import RunFile, salvage
from drivelog.store.mcap_scan import crc_problems


@dataclass
class CheckReport:
    """Findings for one file. ``ok`` is True when the file is complete and consistent."""

    path: Path
    complete: bool = True
    messages: dict[str, int] = field(default_factory=dict)
    episodes_started: int = 0
    episodes_ended: int = 0
    ticks: int = 0
    last_sim_time_ns: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.complete and not self.problems


def check_run(path: Path) -> CheckReport:
    """Read the whole file with CRC validation and check the data contract's invariants.

    Every CRC the file has (chunks, attachments, data section, summary section) is checked first; a file with
    one that does not match gets a problem line for each, and what then cannot be read is one more problem
    (rather than the :class:`FormatError` an undamaged file that is not a drivelog recording raises)."""
    report = CheckReport(Path(path))
    try:
        with RunFile(path) as run:
            report.problems += crc_problems(report.path)
            try:
                run.run_info()
                _check_messages(run, report)
            except TruncatedError:
                raise
            except FormatError as exc:
                if not report.problems:
                    raise
                report.problems.append(str(exc))
    except TruncatedError as exc:
        report.complete = False
        found = salvage(path)
        report.messages = dict(Counter(found.channels[m.channel_id].topic for m in found.messages))
        report.problems.append(str(exc))
        for m in found.messages:
            topic = found.channels[m.channel_id].topic
            if topic == Channel.EVENTS.topic:
                kind = codec.decode(Channel.EVENTS, m.data)
                assert isinstance(kind, codec.Event)
                report.episodes_started += kind.kind == "episode_start"
                report.episodes_ended += kind.kind == "episode_end"
            elif topic == Channel.EGO.topic:
                report.ticks += 1
            report.last_sim_time_ns = max(report.last_sim_time_ns, m.log_time)
    return report


def _check_messages(run: RunFile, report: CheckReport) -> None:
    """The tick grid, the episodes' starts and ends and the run end, from every message in log-time order."""
    counts: Counter[str] = Counter()
    expected_ns = None
    run_end = False
    run_end_seq, sequences = 0, []  # the recorder writes run_end last: nothing may follow it in write order
    try:
        for msg in run.messages():
            counts[msg.channel.value] += 1
            sequences.append(msg.sequence)
            report.last_sim_time_ns = max(report.last_sim_time_ns, msg.log_time_ns)
            if msg.channel is Channel.EGO:
                ego = codec.decode(Channel.EGO, msg.data)
                assert isinstance(ego, codec.Ego)
                if ego.sim_time_ns != msg.log_time_ns or ego.sim_time_ns % TICK_NS:
                    report.problems.append(f"ego tick {ego.episode}/{ego.step}: log time off the 50 ms grid")
                if expected_ns is not None and ego.sim_time_ns != expected_ns:
                    report.problems.append(f"ego tick {ego.episode}/{ego.step}: not 50 ms after the last")
                expected_ns = ego.sim_time_ns + TICK_NS
                report.ticks += 1
            elif msg.channel is Channel.EVENTS:
                event = codec.decode(Channel.EVENTS, msg.data)
                assert isinstance(event, codec.Event)
                report.episodes_started += event.kind == "episode_start"
                report.episodes_ended += event.kind == "episode_end"
                if event.kind == "run_end":
                    run_end, run_end_seq = True, msg.sequence
    finally:
        report.messages = dict(counts)
    if not run_end:
        report.problems.append("no run_end event (recording did not finish)")
    elif after := sum(seq > run_end_seq for seq in sequences):
        report.problems.append(f"{after} message(s) written after the run_end event (a recording ends with it)")
    if report.episodes_started != report.episodes_ended:
        report.problems.append(f"{report.episodes_started - report.episodes_ended} episode(s) without an end")


def report_json(report: CheckReport) -> str:
    return json.dumps({"path": str(report.path), "ok": report.ok, "complete": report.complete,
                       "messages": report.messages, "ticks": report.ticks,
                       "episodes_started": report.episodes_started, "episodes_ended": report.episodes_ended,
                       "last_sim_time_s": report.last_sim_time_ns / 1e9, "problems": report.problems})
