"""Metric definitions on hand-made ticks with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pytest

from drivelog.store import metrics


def test_ttc_closing_and_not_closing() -> None:
    assert metrics.ttc_s(20.0, 15.0, 5.0) == pytest.approx(2.0)
    assert metrics.ttc_s(20.0, 5.0, 5.0) == math.inf
    assert metrics.ttc_s(20.0, 4.0, 6.0) == math.inf
    assert metrics.ttc_s(math.inf, 10.0, 0.0) == math.inf
    out = metrics.ttc_array(np.array([20.0, 20.0, 10.0]), np.array([15.0, 5.0, 12.0]), np.array([5.0, 6.0, 2.0]))
    assert out.tolist() == [2.0, math.inf, 1.0]


def test_no_ttc_beyond_the_leader_lookahead() -> None:
    """A car farther ahead than the lookahead is no leader: no TTC, however fast the ego closes in."""
    edge = metrics.LEADER_LOOKAHEAD_M
    assert metrics.ttc_s(edge, 30.0, 5.0) == pytest.approx(4.0)
    assert metrics.ttc_s(150.0, 30.0, 5.0) == math.inf
    out = metrics.ttc_array(np.array([edge, 150.0, 393.0]), np.full(3, 30.0), np.array([5.0, 5.0, 22.3]))
    assert out.tolist() == [pytest.approx(4.0), math.inf, math.inf]


def test_the_observation_sees_no_leader_beyond_the_lookahead() -> None:
    from drivelog.ingest.sim.shaping import OBS_DIM, OBS_FIELDS, observe
    from drivelog.store.codec import Ego

    def leader_fields(gap_m: float) -> list[float]:
        ego = Ego(episode=0, step=1, sim_time_ns=0, speed_mps=12.0, leader_id="bg1", leader_gap_m=gap_m,
                  leader_speed_mps=2.0, ttc_s=gap_m / 10.0, speed_limit_mps=13.89)
        none = np.zeros(0, dtype=np.float32)
        obs = observe(ego, 2, (0.0, 0.0, 500.0, 500.0), none, none, none, none)
        assert len(obs) == OBS_DIM
        return [obs[OBS_FIELDS.index(k)] for k in ("has_leader", "leader_gap", "leader_rel_speed", "ttc")]

    assert leader_fields(50.0) == [1.0, 0.5, 0.5, 0.5]
    assert leader_fields(metrics.LEADER_LOOKAHEAD_M) == [1.0, 1.0, 0.5, 1.0]
    assert leader_fields(150.0) == [0.0, 1.0, 0.0, 1.0]  # as with no leader at all
    assert leader_fields(math.inf) == [0.0, 1.0, 0.0, 1.0]


def test_jerk_is_delta_accel_over_tick() -> None:
    assert metrics.jerk_mps3(1.0, None) == 0.0
    assert metrics.jerk_mps3(1.0, 0.5) == pytest.approx(10.0)
    assert metrics.jerk_array(np.array([0.0, 0.5, 0.5, -1.0])).tolist() == pytest.approx([0.0, 10.0, 0.0, -30.0])


def test_emergency_brake_counts_rising_edges() -> None:
    accel = np.array([0.0, -4.5, -5.0, -3.0, -4.1, -4.0, -6.0])
    # edges at index 1 (−4.5) and 4 (−4.1) and 6 (−6.0); −4.0 itself is not below the threshold
    assert metrics.emergency_brake_count(accel) == 3
    flags = [metrics.emergency_brake_edge(a, p) for p, a in zip([None, *accel[:-1]], accel)]
    assert sum(flags) == 3
    assert metrics.emergency_brake_count(np.array([-5.0, -5.0])) == 1


@pytest.mark.parametrize(("min_ttc", "collided", "expected"), [
    (0.0, True, "collision"), (3.0, True, "collision"), (0.2, False, "critical"), (0.5, False, "near_miss"),
    (5.0, False, "near_miss"), (7.0, False, "moderate"), (10.5, False, "safe"), (math.inf, False, "safe"),
])
def test_ttc_classes(min_ttc: float, collided: bool, expected: str) -> None:
    assert metrics.ttc_class(min_ttc, collided) == expected


def test_summarize_episode_known_answer() -> None:
    n = 4
    m = metrics.summarize_episode(
        outcome="collision", accel_mps2=np.array([0.0, -5.0, -5.0, 0.0]), ttc=np.array([9.0, 3.0, 1.0, 0.5]),
        speed_mps=np.array([10.0, 9.0, 8.0, 7.0]), distance_m=np.array([0.0, 0.5, 1.0, 1.4]),
        route_progress=np.array([0.0, 0.1, 0.2, 0.25]), reward=np.ones(n),
        collision=np.array([False, False, False, True]), red_light=np.zeros(n, dtype=bool))
    assert m.steps == 4 and not m.success and m.collisions == 1
    assert m.min_ttc_s == 0.0 and m.ttc_class == "collision"
    assert m.emergency_brakes == 1
    assert m.mean_abs_jerk_mps3 == pytest.approx((0 + 100 + 0 + 100) / 4)
    assert m.max_abs_jerk_mps3 == pytest.approx(100.0) and m.min_abs_jerk_mps3 == 0.0
    assert m.distance_m == pytest.approx(1.4) and m.route_completion == pytest.approx(0.25)
    assert m.mean_speed_mps == pytest.approx(8.5) and m.reward_sum == pytest.approx(4.0)
    again = metrics.EpisodeMetrics.from_dict(m.to_dict())
    assert again == m


def test_success_requires_success_outcome() -> None:
    m = metrics.summarize_episode(
        outcome="success", accel_mps2=np.zeros(3), ttc=np.full(3, np.inf), speed_mps=np.ones(3),
        distance_m=np.arange(3.0), route_progress=np.array([0, 0.5, 1.0]), reward=np.zeros(3),
        collision=np.zeros(3, bool), red_light=np.zeros(3, bool))
    assert m.success and m.ttc_class == "safe" and m.to_dict()["min_ttc_s"] is None


def test_outcomes_and_ttc_classes_are_enums_that_store_as_their_names() -> None:
    """Producers return the enum members; the columns, JSON and Parquet hold the plain names, as before."""
    assert metrics.OUTCOMES == ("success", "collision", "timeout", "red_light", "stalled")
    assert metrics.TTC_CLASSES == ("collision", "critical", "near_miss", "moderate", "safe")
    assert metrics.ttc_class(0.3, False) is metrics.TtcClass.CRITICAL and metrics.ttc_class(7.0, False) == "moderate"
    assert metrics.is_success(metrics.Outcome.SUCCESS) and metrics.is_success("success")
    assert json.dumps([metrics.Outcome.RED_LIGHT]) == '["red_light"]'
    assert pa.array([metrics.Outcome.TIMEOUT]).to_pylist() == ["timeout"]
