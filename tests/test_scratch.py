"""Sessions' scratch files: one route file at a time, nothing after close, nothing left by killed processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.scratch import PREFIX, ScratchDir, sweep
from drivelog.ingest.sim.session import Session, SessionConfig
from drivelog.store.home import Home

from .support import SHARED_NETWORKS


def _route_files(root: Path) -> list[Path]:
    return sorted(root.glob(f"{PREFIX}*/*.rou.xml"))


def test_a_session_keeps_one_route_file_at_a_time_and_nothing_after_close(tmp_path: Path) -> None:
    sc = get_scenario("urban")
    seen = []
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=5), scratch_root=tmp_path) as session:
        folders = list(tmp_path.glob(f"{PREFIX}*"))
        for k in range(3):
            session.begin_episode(k, 11 + k, controlled=False)
            seen.append([p.name for p in _route_files(tmp_path)])
            tick = session.step(None)
            while not (tick.ego.terminated or tick.ego.truncated):
                tick = session.step(None)
            assert _route_files(tmp_path) == [], f"episode {k} ended, its route file is still there"
        session.begin_episode(3, 20, controlled=False)  # left before its end: removed by the next or by close
    assert seen == [[f"episode-{k:04d}.rou.xml"] for k in range(3)]
    assert len(folders) == 1 and not folders[0].exists() and list(tmp_path.iterdir()) == []


def test_a_recording_of_several_episodes_leaves_nothing_in_the_home(tmp_path: Path) -> None:
    home = Home(tmp_path / "home")
    during = []
    config = RunConfig(scenario="urban", driver="idm", seed=3, episodes=3, session=SessionConfig(max_steps=20))
    recorder = Recorder(home, config, make_driver("idm"),
                        on_episode=lambda _summary: during.append(len(_route_files(home.session_tmp))))
    summary = recorder.record()
    assert len(summary.episodes) == 3 and during == [0, 0, 0]
    assert list(home.session_tmp.iterdir()) == []


def test_the_folder_of_a_killed_process_is_swept_by_the_next_session(tmp_path: Path) -> None:
    code = ("import os, signal, sys; from pathlib import Path; from drivelog.ingest.sim.scratch import ScratchDir; "
            "d = ScratchDir(Path(sys.argv[1])); (d.path / 'episode-0000.rou.xml').write_text('<routes/>'); "
            "print(d.path, flush=True); os.kill(os.getpid(), signal.SIGKILL)")
    killed = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    orphan = Path(killed.stdout.strip())
    assert orphan.is_dir() and orphan.name.startswith(PREFIX) and (orphan / "episode-0000.rou.xml").exists()
    other_code = code.replace("os.kill(os.getpid(), signal.SIGKILL)", "sys.stdin.readline()")
    with subprocess.Popen([sys.executable, "-c", other_code, str(tmp_path)], stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True) as running:
        assert running.stdout is not None and running.stdin is not None
        held = Path(running.stdout.readline().strip())
        assert not orphan.exists()  # swept as that process made its own
        assert sweep(tmp_path) == [] and held.is_dir()  # another live process's folder is kept
        running.stdin.close()
    orphan = held  # now its owner has exited without closing it
    with ScratchDir(tmp_path) as live:
        assert not orphan.exists()  # swept as the next folder was made
        assert sweep(tmp_path) == [] and live.path.is_dir()  # a live folder (its lock held) is never swept
        other = tmp_path / "unrelated"
        other.mkdir()
        assert sweep(tmp_path) == [] and other.is_dir()
    assert not live.path.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["unrelated"]
    assert str(os.getpid()) in live.path.name
