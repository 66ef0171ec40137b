"""The compiled record encoder (store/_encode.cpp) against the Python encoder it replaces, byte for byte."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mcap.reader import make_reader

from drivelog.store import codec
from drivelog.store.channels import Channel


def _compiled() -> object:
    assert codec._ENCODER is not None, "drivelog.store._encode was not built (needs a C++ compiler at install)"
    return codec._ENCODER


def _both(record: codec.Record) -> bytes:
    """The compiled encoder's bytes, asserted equal to the Python encoder's."""
    fast = _compiled().encode(record, codec._SPECS[codec.channel_of(record)])  # type: ignore[attr-defined]
    assert fast == codec.encode_python(record)
    assert codec.encode(record) == fast
    return fast  # type: ignore[no-any-return]


def test_every_message_of_a_recording_encodes_to_its_bytes(make_run) -> None:
    """A random driver's run (actions, log-probs, values, held actions, events): each payload, decoded and
    encoded again by either encoder, is the recorded payload."""
    summary = make_run(driver="random", episodes=2, max_steps=120)
    channels = {ch.topic: ch for ch in Channel}
    counts = dict.fromkeys(Channel, 0)
    with open(summary.path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            ch = channels[channel.topic]
            assert _both(codec.decode(ch, message.data)) == message.data
            counts[ch] += 1
    assert counts[Channel.EGO] == counts[Channel.ACTORS] == counts[Channel.TLS] > 200
    assert counts[Channel.EVENTS] >= 4


def test_edge_values_match_protobuf() -> None:
    big = (1 << 40) + 7
    for value in (0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, 1e300):
        _both(codec.Ego(episode=0, step=0, sim_time_ns=0, x_m=value, obs=[value, 0.0, -0.0, 1e39]))
    _both(codec.Ego(episode=4_294_967_295, step=3, sim_time_ns=big, action=-1, policy_version=-1,
                    lane_index=-2, lane_id="Ä→b", terminated=True, action_held=True, obs=[]))
    _both(codec.Ego(episode=1, step=1, sim_time_ns=1, obs=(0.5, 1.5), policy_version=(1 << 62)))
    _both(codec.Event(7, 9, big, "collision", outcome="collision", other_id="bg3", detail_json='{"é": 1}'))
    n = 37
    rng = np.random.default_rng(2)
    cols = [rng.normal(size=n).astype(np.float32) for _ in range(7)]
    cols[2] = rng.normal(size=n)  # float64: cast to float32 on the wire
    cols[3] = np.full(n, np.nan, dtype=np.float32)
    _both(codec.Actors(0, 20_000, big, [f"v{i}" if i % 5 else "" for i in range(n)], *cols))
    _both(codec.Actors(0, 0, 0, [], *[np.zeros(0, dtype=np.float32)] * 7))
    _both(codec.Tls(1, 2, 3, ["J1", "J2"], ["GrGr", "yyrr"], [0.5, -1.25], np.array([2.0, 3.0], np.float32)))


def test_values_the_compiled_encoder_does_not_take_fall_back_to_python() -> None:
    """numpy integers, an int column, a non-contiguous column or an int in a float list: codec.encode gives
    exactly the Python encoder's bytes (or its error)."""
    encoder = _compiled()
    n = 6
    cols = [np.arange(n, dtype=np.float32) for _ in range(7)]
    cols[0] = np.arange(n)  # int64
    cols[1] = np.arange(2 * n, dtype=np.float32)[::2]  # strided
    odd = [
        codec.Actors(np.int64(2), np.uint32(5), np.int64(10), [f"a{i}" for i in range(n)], *cols),
        codec.Ego(episode=1, step=2, sim_time_ns=3, obs=[1, 2.5]),
        codec.Ego(episode=1, step=2, sim_time_ns=3, speed_mps=np.float32(1.5)),
        codec.Tls(1, 2, 3, ["J"], ["G"], [1], [2.0]),
    ]
    for record in odd:
        with pytest.raises((TypeError, ValueError, OverflowError)):
            encoder.encode(record, codec._SPECS[codec.channel_of(record)])  # type: ignore[attr-defined]
        assert codec.encode(record) == codec.encode_python(record)
    with pytest.raises((TypeError, ValueError)):
        codec.encode(codec.Ego(episode=1, step=2, sim_time_ns=3, lane_id=5))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        codec.encode(codec.Ego(episode=-1, step=2, sim_time_ns=3))
