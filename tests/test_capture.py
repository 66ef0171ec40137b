"""The compiled tick capture (ingest/_capture.cpp) against its pure-Python twin, on real SUMO episodes.

Every field of every tick must be equal bit for bit (floats by their IEEE bits, arrays by dtype, shape and
bytes), and both must match what the session recorded for the tick.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim import capture
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.scenarios import EGO_ID, get_scenario
from drivelog.ingest.sim.session import FOE_LOOKAHEAD_M, Session, SessionConfig
from drivelog.ingest.sim.shaping import NEAREST_ACTORS, OBS_FIELDS, nearest_indices
from drivelog.ingest.sim.sumo import SumoSim
from drivelog.store.home import Home
from drivelog.store.metrics import LEADER_LOOKAHEAD_M

from .support import SHARED_NETWORKS

MOVING = (1, 1, 1, 2)
"""Skills actions (line, line, line, follow): the ego moves, stops at lights and queues behind leaders, so it
meets leaders, lights and junction foes."""


def spec_of(session: Session) -> capture.CaptureSpec:
    """The capture spec of the session's running episode."""
    to = session.roadnet.edges[session.plan.ego_to]
    ep = session._ep
    assert ep is not None
    return capture.CaptureSpec(ego_id=EGO_ID, to_edge=to.id, to_pos_m=to.length_m,
                               leader_lookahead_m=LEADER_LOOKAHEAD_M, foe_lookahead_m=FOE_LOOKAHEAD_M,
                               radius_m=session.config.actor_radius_m, tls_ids=tuple(ep.tls_ids))


def same(a: Any, b: Any, where: str) -> None:
    """``a`` and ``b`` equal bit for bit (NaN equal to the same NaN, -0.0 not equal to 0.0)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert (a.dtype, a.shape, a.flags.c_contiguous) == (b.dtype, b.shape, True), where
        assert a.tobytes() == b.tobytes(), where
    elif isinstance(a, float) or isinstance(b, float):
        assert type(a) is type(b) is float, f"{where}: {a!r} vs {b!r}"
        assert struct.pack("<d", a) == struct.pack("<d", b), f"{where}: {a!r} vs {b!r}"
    elif isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b), f"{where}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} vs {b!r}"


def same_state(a: capture.TickState, b: capture.TickState, where: str) -> None:
    for name in capture.TickState.__slots__:  # type: ignore[attr-defined]
        same(getattr(a, name), getattr(b, name), f"{where}.{name}")


def _compiled(session: Session, spec: capture.CaptureSpec) -> capture.CompiledCapture:
    module = capture.compiled_module(session._sim.t)
    assert module is not None, "drivelog.ingest._capture was not built (needs a C++ compiler at install)"
    return capture.CompiledCapture(module, spec)


@pytest.mark.parametrize(("scenario", "radius", "controlled", "seed"), [
    ("urban", None, True, 3), ("urban", None, False, 8), ("urban", 40.0, True, 9), ("suburban", 60.0, False, 2)])
def test_compiled_and_python_capture_agree_on_every_tick(scenario: str, radius: float | None, controlled: bool,
                                                         seed: int) -> None:
    sc = get_scenario(scenario)
    config = SessionConfig(max_steps=400, actor_radius_m=radius)
    rng = np.random.default_rng(seed)
    seen_leader = seen_tls = seen_foe = 0
    with Session(sc, sc.network(SHARED_NETWORKS), config) as session:
        tick = session.begin_episode(0, seed, controlled=controlled)
        spec = spec_of(session)
        compiled = _compiled(session, spec)
        t = session._sim.t
        ticks = 0
        while True:
            a, b = compiled(), capture.capture_python(t, spec)
            same_state(a, b, f"tick {tick.ego.step}")
            if b.ego is not None:  # and both are what the session recorded
                ego = tick.ego
                assert (ego.x_m, ego.y_m, ego.z_m, ego.speed_mps, ego.accel_mps2, ego.heading_deg) == b.ego
                assert tick.actors.id == b.actor_ids
                for row, name in enumerate(capture.ACTOR_ROWS):
                    assert getattr(tick.actors, name).tobytes() == b.actors[row].tobytes(), name
                assert tick.tls.state == b.tls_states
                assert b.near is not None and tick.ego.obs[-len(b.near):] == b.near  # the nearest-actor part
                seen_leader += b.leader is not None
                seen_tls += b.next_tls is not None
                seen_foe += b.foe is not None
            if tick.done:
                break
            tick = session.step(int(rng.choice(MOVING)) if controlled else None)
            ticks += 1
    assert ticks > 50
    assert seen_leader and seen_tls  # the ego's extras were exercised, not only None


def test_a_leader_beyond_the_lookahead_is_no_leader() -> None:
    """SUMO's getLeader returns the next car on the ego's lane however far (here 200 m and more, in suburban's
    400 m blocks); neither capture path, nor the ego record, its TTC or the observation may see it."""
    sc = get_scenario("suburban")
    obs = {name: i for i, name in enumerate(OBS_FIELDS)}
    far = near = 0
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=120)) as session:
        tick = session.begin_episode(0, 2, controlled=False)
        spec = spec_of(session)
        compiled = _compiled(session, spec)
        v = session._sim.t.vehicle
        while not tick.done:
            found = v.getLeader(EGO_ID, LEADER_LOOKAHEAD_M)
            a, b = compiled(), capture.capture_python(session._sim.t, spec)
            same_state(a, b, f"tick {tick.ego.step}")
            ego = tick.ego
            if found and found[0] and found[1] + v.getMinGap(EGO_ID) > LEADER_LOOKAHEAD_M:
                far += 1
                assert a.leader is None
                assert (ego.leader_id, ego.leader_gap_m, ego.leader_speed_mps, ego.ttc_s) == ("", math.inf, 0.0,
                                                                                              math.inf)
                assert [ego.obs[obs[k]] for k in ("has_leader", "leader_gap", "leader_rel_speed", "ttc")] == \
                    [0.0, 1.0, 0.0, 1.0]
            elif found and found[0]:
                near += 1
                assert a.leader is not None and a.leader[0] == ego.leader_id == found[0]
                assert ego.leader_gap_m <= LEADER_LOOKAHEAD_M and ego.obs[obs["has_leader"]] == 1.0
            tick = session.step(None)
    assert far > 20 and near > 0  # both cases were met


def test_nearest_matches_the_observation_selection() -> None:
    rng = np.random.default_rng(0)
    for n in (0, 1, 5, 6, 7, 40):
        d = rng.integers(0, 8, size=n).astype(np.float32)  # many ties
        order = sorted(range(n), key=lambda i: (float(d[i]), i))[:NEAREST_ACTORS]
        assert nearest_indices(d, NEAREST_ACTORS) == tuple(order)


def test_hypot_rounding_matches_numpy() -> None:
    """The extension's distance column is the C library's hypot of double differences, rounded once to float32;
    the Python path's is numpy's float64 hypot stored into float32. Both are libm's hypot."""
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    libm.hypot.restype, libm.hypot.argtypes = ctypes.c_double, (ctypes.c_double, ctypes.c_double)
    rng = np.random.default_rng(1)
    x, y = rng.normal(0, 300, 20_000), rng.normal(0, 300, 20_000)
    ref = np.hypot(x, y).astype(np.float32)
    libc = np.array([libm.hypot(a, b) for a, b in zip(x.tolist(), y.tolist())]).astype(np.float32)
    assert ref.tobytes() == libc.tobytes()


def test_capture_after_the_ego_left() -> None:
    """With the ego gone both paths report no ego and no actors, the same lights and no hits."""
    sc = get_scenario("urban")
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=50)) as session:
        session.begin_episode(0, 7, controlled=False)
        spec = capture.CaptureSpec(**{**spec_of(session).__dict__, "ego_id": "no-such-vehicle"})
        a, b = _compiled(session, spec)(), capture.capture_python(session._sim.t, spec)
        same_state(a, b, "gone")
        assert a.ego is None and a.actor_ids == [] and a.actors.shape == (7, 0)


def _payloads(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return [(ch.topic, m.log_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]


def test_compiled_and_python_capture_record_the_same_bytes(make_run, monkeypatch, tmp_path: Path) -> None:
    """Whole recordings (SUMO's driver, random actions, an actor radius) are byte-identical either way."""
    from drivelog.ingest.sim import sumo
    def runs() -> list[list[tuple[str, int, bytes]]]:
        return [_payloads(make_run(driver=d, episodes=2, max_steps=150, run_id=f"r-{d}").path)
                for d in ("idm", "random")]

    def radius_run() -> list[tuple[str, int, bytes]]:
        config = RunConfig(scenario="urban", driver="random", seed=3, episodes=1, run_id="r-radius",
                           session=SessionConfig(max_steps=150, actor_radius_m=45.0))
        home = Home(Path(tempfile.mkdtemp(prefix="radius-", dir=tmp_path)))
        return _payloads(Recorder(home, config, make_driver("random")).record().path)

    assert SumoSim().captures_compiled, "drivelog.ingest._capture was not built (needs a C++ compiler)"
    compiled, compiled_radius = runs(), radius_run()
    monkeypatch.setattr(sumo, "_capture_module", lambda libsumo: None)  # libsumo's Python getters
    assert not SumoSim().captures_compiled
    python, python_radius = runs(), radius_run()
    assert all(len(p) > 4 * 150 for p in compiled)
    assert compiled == python
    assert compiled_radius == python_radius


@pytest.mark.parametrize("action_set", ["skills", "accel", "speed", "gentle"])
def test_compiled_and_python_capture_give_the_env_the_same_transitions(monkeypatch, action_set: str) -> None:
    """DriveEnv's transitions either way: the compiled actions (ingest/_capture_rules.h) are
    ``tickrules.drive_accel`` and ``change_lane`` bit for bit, for each action set."""
    from drivelog.ingest.sim import sumo
    from drivelog.ingest.sim.shaping import OBS_FIELDS
    from drivelog.train.env import DriveEnv, EnvConfig

    def transitions() -> list[tuple[bytes, float, bool, bool, str]]:
        rng = np.random.default_rng(5)
        out = []
        with DriveEnv(EnvConfig.of("urban", max_steps=300, action_set=action_set),
                      networks_dir=SHARED_NETWORKS) as env:
            for seed in (4, 12):
                obs, _info = env.reset(seed=seed)
                out.append((obs.tobytes(), 0.0, False, False, ""))
                done = False
                while not done:
                    obs, reward, terminated, truncated, info = env.step(int(rng.integers(8)))
                    out.append((obs.tobytes(), reward, terminated, truncated, info["outcome"]))
                    done = terminated or truncated
        return out

    compiled = transitions()
    monkeypatch.setattr(sumo, "_capture_module", lambda libsumo: None)
    assert compiled == transitions()
    assert len(compiled) > 20
    if action_set == "accel":  # its lane changes happened
        lane = OBS_FIELDS.index("lane_index")
        assert len({np.frombuffer(o, np.float32)[lane] for o, *_ in compiled}) > 1


def test_the_extension_source_is_in_the_build() -> None:
    setup = (Path(__file__).resolve().parents[1] / "setup.py").read_text()
    assert "ingest/_capture.cpp" in setup
