"""Recording real SUMO episodes: determinism, the tick grid, readability, metrics in events, crash recovery."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from drivelog.store import codec, metrics
from drivelog.store.channels import ALL_CHANNELS, TICK_NS, Channel
from drivelog.store.mcap_io import RUN_METADATA, RunFile

from .support import run_cli


def _payloads(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return [(ch.topic, m.log_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]


def test_same_arguments_give_identical_payloads(make_run) -> None:
    a = make_run(driver="random", episodes=2, max_steps=120)
    b = make_run(driver="random", episodes=2, max_steps=120)
    assert a.run_id != b.run_id  # distinct runs ...
    pa, pb = _payloads(a.path), _payloads(b.path)
    assert len(pa) == len(pb) > 4 * 120
    assert pa == pb  # ... with byte-identical payloads and log times


def test_every_tick_on_the_50ms_grid_and_channels_readable(make_run) -> None:
    run = make_run(episodes=2, max_steps=150)
    with open(run.path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics
        topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert set(topics) == {c.topic for c in ALL_CHANNELS}
        assert all(s.encoding == "protobuf" and s.data for s in topics.values())
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    by_channel: dict[str, list[int]] = defaultdict(list)
    steps: dict[int, list[int]] = defaultdict(list)
    with RunFile(run.path) as rf:
        assert rf.run_info()["run_id"] == run.run_id
        attachments = rf.attachments()
        for msg in rf.messages():
            by_channel[msg.channel.value].append(msg.log_time_ns)
            rec = codec.decode(msg.channel, msg.data)
            assert rec.sim_time_ns == msg.log_time_ns
            if msg.channel is Channel.EGO:
                steps[rec.episode].append(rec.step)
    ego_times = by_channel["ego"]
    assert ego_times == [ego_times[0] + k * TICK_NS for k in range(len(ego_times))]
    assert by_channel["actors"] == ego_times and by_channel["tls"] == ego_times
    assert sorted(steps) == [0, 1]
    for ep, s in steps.items():
        assert s == list(range(len(s)))
        assert len(s) == next(e.metrics.steps for e in run.episodes if e.episode == ep)
    assert any(n.endswith(".net.xml") for n in attachments)
    assert {"episode-0000.rou.xml", "episode-0001.rou.xml"} <= set(attachments)


def test_episode_events_carry_outcome_and_metrics(make_run) -> None:
    run = make_run(episodes=1, max_steps=200)
    ego: list[codec.Ego] = []
    ends, starts = [], []
    with RunFile(run.path) as rf:
        for _channel, rec in rf.records([Channel.EGO, Channel.EVENTS]):
            if isinstance(rec, codec.Ego):
                ego.append(rec)
            elif rec.kind == "episode_end":
                ends.append(rec)
            elif rec.kind in ("episode_start", "run_start"):
                starts.append(json.loads(rec.detail_json))
    assert len(ends) == 1 and ends[0].outcome in metrics.OUTCOMES
    recorded = metrics.EpisodeMetrics.from_dict(json.loads(ends[0].detail_json))
    arr = {k: np.array([getattr(e, k) for e in ego]) for k in (
        "accel_mps2", "ttc_s", "speed_mps", "distance_m", "route_progress", "reward", "collision", "red_light")}
    again = metrics.summarize_episode(
        outcome=ends[0].outcome, accel_mps2=arr["accel_mps2"], ttc=arr["ttc_s"], speed_mps=arr["speed_mps"],
        distance_m=arr["distance_m"], route_progress=arr["route_progress"], reward=arr["reward"],
        collision=arr["collision"], red_light=arr["red_light"])
    assert again == recorded
    assert starts[0]["scenario"] == "urban" and starts[0]["network"]["sha256"]
    assert "--step-length" in starts[1]["sumo_args"] and starts[1]["seed"] == 7000


def test_sigkill_mid_episode_is_recovered_by_doctor(tmp_path: Path, make_run) -> None:
    home = tmp_path / "crash"
    args = ["record", "--scenario", "urban", "--driver", "idm", "--episodes", "3", "--seed", "7", "--home",
            str(home), "--run-id", "crash", "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "drivelog", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    path = home / "runs" / "crash.mcap"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 3_000_000):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert path.stat().st_size >= 3_000_000, "recorder wrote too little before the kill"
    check = run_cli("doctor", str(path))
    assert check.returncode == 1 and "truncated" in check.stdout
    fixed = run_cli("doctor", "--recover", str(path))
    assert fixed.returncode == 0, fixed.stderr
    assert (home / "runs" / "crash.mcap.crashed").exists()
    recovered = _payloads(path)
    full = make_run(episodes=3, seed=7, max_steps=2000, root=tmp_path / "full")
    complete = _payloads(full.path)
    assert 0 < len(recovered) < len(complete)
    assert recovered == complete[:len(recovered)]  # an exact prefix: nothing reordered or corrupted
    crashed_size = (home / "runs" / "crash.mcap.crashed").stat().st_size
    recovered_bytes = sum(len(p) for _t, _l, p in recovered)
    assert recovered_bytes > 0.5 * crashed_size  # what reached the disk was salvaged, not just a header
    assert run_cli("doctor", str(path)).returncode == 1  # recovered, but the run_end event is honestly missing


def test_run_metadata_has_provenance(make_run) -> None:
    run = make_run(episodes=1, max_steps=50)
    with RunFile(run.path) as rf:
        info = rf.metadata()[RUN_METADATA]
    for key in ("run_id", "scenario", "seed", "driver", "sumo_version", "drivelog_version", "network", "host"):
        assert key in info
    assert json.loads(info["network"])["build_command"][0] == "netgenerate"


def test_metadata_strings_stay_strings_and_old_files_still_decode() -> None:
    from drivelog.store.mcap_io import decode_metadata, encode_metadata

    values = {"run_id": "r1", "format_version": "1.10", "seed": 7, "network": {"sha256": "ab"}}
    assert decode_metadata(encode_metadata(values)) == values
    legacy = {"run_id": "r1", "seed": "7", "network": '{"sha256": "ab"}'}  # written before "_json" existed
    assert decode_metadata(legacy) == {"run_id": "r1", "seed": 7, "network": {"sha256": "ab"}}


def test_step_releases_the_gil(tmp_path: Path) -> None:
    """The install builds ingest/_sumostep.cpp; with it another Python thread runs while SUMO computes a tick.

    Checked by mechanism, not by a share of time: with a switch interval of minutes, a thread that wants the
    GIL gets it only when the holder lets go. The helper wakes from a short sleep and then needs the GIL to
    set ``ran``; the main thread clears ``ran``, steps, and looks. Pure Python of the same length never lets
    the helper in (the control); a GIL-free step does, and on a loaded machine it may take more steps to see
    it, so the loop runs until it has, with a generous cap. It steps the simulation itself (``SumoSim.step``,
    what the extension replaces): the libsumo getters a whole ``Session.step`` also calls let go of the GIL
    even without the extension, so stepping the session would pass either way.
    """
    import threading

    from drivelog.ingest.sim.scenarios import get_scenario
    from drivelog.ingest.sim.session import Session
    from drivelog.store.home import Home

    home = Home(tmp_path).ensure_writable()
    scenario = get_scenario("urban")
    ran, stop = threading.Event(), threading.Event()

    def helper() -> None:
        while not stop.is_set():
            time.sleep(0.0001)  # lets go of the GIL; waking up needs it back
            ran.set()

    with Session(scenario, scenario.network(home.networks)) as session:
        assert session.releases_gil, "drivelog.ingest._sumostep was not built (needs a C++ compiler at install)"
        session.begin_episode(0, 7, controlled=False)
        thread = threading.Thread(target=helper, daemon=True)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(300.0)  # the main thread keeps the GIL unless it releases it itself
        inside = control = steps = 0
        try:
            thread.start()
            deadline = time.monotonic() + 120
            while inside < 3 and steps < 5000 and time.monotonic() < deadline:
                ran.clear()
                spin_until = time.perf_counter() + 0.0005
                while time.perf_counter() < spin_until:  # Python only: the helper must not get in here
                    pass
                control += ran.is_set()
                ran.clear()
                session._sim.step()  # one SUMO tick of the loaded episode (its traffic keeps it busy)
                inside += ran.is_set()
                steps += 1
        finally:
            sys.setswitchinterval(switch)
            stop.set()
            thread.join()
    assert control == 0, "the helper ran while the main thread held the GIL: the check itself is broken"
    assert inside >= 3, f"the helper never ran inside a step ({inside} of {steps} steps)"


def test_writer_thread_and_inline_paths_record_the_same_bytes(make_run, monkeypatch) -> None:
    from drivelog.ingest import writer_thread
    from drivelog.ingest.sim import sumo

    def runs(off: str | None) -> list[list[tuple[str, int, bytes]]]:
        summaries = [make_run(driver=d, episodes=2, max_steps=120) for d in ("idm", "random")]
        for summary in summaries:  # the summary says whether the writer thread ran, and if not, why
            assert summary.writer_thread_off is None if off is None else off in (summary.writer_thread_off or "")
        return [_payloads(summary.path) for summary in summaries]

    monkeypatch.setattr(writer_thread, "_cpus", lambda: 2)  # the threaded path even where only one CPU is given
    threaded = runs(None)
    monkeypatch.setattr(writer_thread, "_cpus", lambda: 1)  # one CPU: everything on the simulation thread
    inline = runs("one CPU")
    monkeypatch.setattr(sumo, "_nogil_step", lambda libsumo: None)  # no extension: libsumo's own step
    plain = runs("_sumostep is not built")
    assert threaded == inline == plain


def test_an_error_on_the_writer_thread_ends_the_recording(tmp_path: Path) -> None:
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.session import SessionConfig
    from drivelog.store.home import Home

    class Failing:
        sent = 0

        def start_run(self, run_id: str, info: dict) -> None: ...

        def end_run(self, run_id: str) -> None: ...

        def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None: ...

        def delivery_report(self) -> dict[str, object]:
            return {}

        def send(self, channel: Channel, record: codec.Record, payload: bytes) -> None:
            self.sent += 1
            if self.sent == 200:
                raise OSError("disk on fire")

    config = RunConfig(scenario="urban", driver="idm", seed=7, episodes=2, run_id="fails",
                       session=SessionConfig(max_steps=400))
    sink = Failing()
    try:
        Recorder(Home(tmp_path), config, make_driver("idm"), sinks=[sink]).record()
    except OSError as exc:
        assert str(exc) == "disk on fire"
    else:
        raise AssertionError("the writer's error was not raised")
    assert sink.sent == 200  # nothing sent after the failure
    written = _payloads(tmp_path / "runs" / "fails.mcap")  # closed properly: summary, CRCs
    assert 199 <= len(written) < 4 * 400


def test_a_session_handed_over_is_closed_when_the_run_refuses_it(tmp_path: Path) -> None:
    import pytest

    from drivelog.errors import ConfigError
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.scenarios import get_scenario
    from drivelog.ingest.sim.session import Session, SessionConfig
    from drivelog.store.home import Home

    home = Home(tmp_path)
    home.ensure_writable()
    scenario = get_scenario("urban")
    given = Session(scenario, scenario.network(home.networks), SessionConfig(max_steps=30)).__enter__()
    config = RunConfig(scenario="urban", driver="idm", seed=1, episodes=1, session=SessionConfig(max_steps=40))
    with pytest.raises(ConfigError, match="not of the run's scenario and settings"):
        Recorder(home, config, make_driver("idm"), session=given).record()
    summary = Recorder(home, config, make_driver("idm")).record()  # the slot is free again: a session opens
    assert summary.episodes and summary.ticks > 0


def test_a_run_sumo_refuses_leaves_no_file_and_index_still_works(tmp_path: Path) -> None:
    """Issue 33: a recorder that fails at SUMO start (an episode seed past 2**31) removed nothing, leaving a 0-tick
    file without an end record that made every later ``drivelog index`` exit 1. Now it leaves no file; and the
    config refuses such a seed up front, naming --seed and its range."""
    import pytest

    from drivelog.cli import main
    from drivelog.errors import ConfigError, SimulationError
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.scenarios import MAX_RUN_SEED
    from drivelog.ingest.sim.session import SessionConfig
    from drivelog.store.home import Home
    from drivelog.train.base.seeds import MAX_RUN_SEED as TRAIN_MAX_RUN_SEED

    assert MAX_RUN_SEED == TRAIN_MAX_RUN_SEED
    with pytest.raises(ConfigError, match=r"\[0, 2147482\].*check --seed"):
        RunConfig(scenario="urban", driver="idm", seed=MAX_RUN_SEED + 1)
    config = RunConfig(scenario="urban", driver="idm", seed=1, run_id="refused", session=SessionConfig(max_steps=20))
    object.__setattr__(config, "seed", MAX_RUN_SEED + 2)  # past the check: SUMO itself refuses the episode seed
    with pytest.raises(SimulationError):
        Recorder(Home(tmp_path), config, make_driver("idm")).record()
    assert not (tmp_path / "runs" / "refused.mcap").exists()
    assert main(["index", "--home", str(tmp_path), "--quiet"]) == 0
