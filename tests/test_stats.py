"""Confidence intervals and comparisons against hand-computed values, and against scipy.stats / rliable on fixed data."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy import stats as sps

from drivelog.store.metrics import ttc_class
from drivelog.train.evaluation.evaluate import summarize, summary_lines
from drivelog.train.evaluation.stats import (
    MEAN_CI,
    bootstrap_ci,
    improvement,
    improvement_ci,
    iqm,
    iqm_ci,
    mean_ci,
    success_difference,
    wilson,
)


def test_wilson_known_values() -> None:
    iv = wilson(81, 100)
    assert iv.value == pytest.approx(0.81)
    assert iv.low == pytest.approx(0.7222, abs=1e-3) and iv.high == pytest.approx(0.8749, abs=1e-3)
    zero = wilson(0, 20)
    assert zero.low == 0.0 and zero.high == pytest.approx(0.1611, abs=1e-3)
    assert wilson(20, 20).high == 1.0 and wilson(20, 20).low == pytest.approx(0.8389, abs=1e-3)
    assert math.isnan(wilson(0, 0).value)
    # the closed form: (p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)
    z, p, n = sps.norm.ppf(0.975), 7 / 25, 25
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (
        1 + z * z / n)
    assert wilson(7, 25).low == pytest.approx(centre - half) and wilson(7, 25).high == pytest.approx(centre + half)


def test_mean_ci_is_a_seeded_bca_bootstrap_inside_the_values_range() -> None:
    """Mostly small values and two huge ones (steps, brakes, a TTC): Student t gives 105.9 [-59.9, 271.7],
    a negative bound for a non-negative quantity; the bootstrap's bounds are resampled means, inside [1, 1500]."""
    skewed = [1.0] * 18 + [600.0, 1500.0]
    t_low = sps.t.interval(0.95, 19, loc=np.mean(skewed), scale=sps.sem(skewed))[0]
    assert t_low < 0  # the defect: what the Student-t interval said
    iv = mean_ci(skewed)
    assert iv.value == pytest.approx(105.9) and iv.n == 20
    assert 1.0 <= iv.low < iv.value < iv.high <= 1500.0
    assert mean_ci(skewed) == iv and mean_ci(skewed, seed=1) != iv  # seeded
    x = np.random.default_rng(4).exponential(2.0, size=60)
    ref = sps.bootstrap((x,), np.mean, n_resamples=5000, method="BCa", batch=1000, rng=np.random.default_rng(0))
    assert (mean_ci(x).low, mean_ci(x).high) == pytest.approx((ref.confidence_interval.low,
                                                               ref.confidence_interval.high))
    assert mean_ci([5.0, float("inf"), float("nan")]).n == 1 and math.isnan(mean_ci([5.0]).low)
    assert mean_ci([2.0, 2.0, 2.0]).low == 2.0  # no spread, no interval width
    # one non-zero count in ten (emergency brakes): the bounds stay in [0, 5]
    sparse = mean_ci([0.0] * 9 + [5.0])
    assert 0.0 <= sparse.low <= sparse.value <= sparse.high <= 5.0 and sparse.high > sparse.low


def _episode(i: int, steps: float, ttc_s: float, brakes: float) -> dict[str, Any]:
    collided = ttc_s == 0.0
    return {"success": not collided and i % 3 == 0, "collisions": int(collided),
            "outcome": "collision" if collided else "timeout", "ttc_class": ttc_class(ttc_s, collided),
            "min_ttc_s": ttc_s, "mean_abs_jerk_mps3": 0.1 if i < 27 else 40.0, "min_abs_jerk_mps3": 0.0,
            "max_abs_jerk_mps3": 80.0, "emergency_brakes": brakes, "reward_sum": steps / 10.0 - 5.0, "steps": steps}


def test_summarize_keeps_every_interval_inside_its_quantitys_range() -> None:
    """Issue 33's skew: mostly short episodes and a few very long ones, TTCs mostly small with a few huge, brakes
    mostly 0: every interval of the eval summary lies in its quantity's range (rates in [0, 1], the rest >= 0)."""
    rows = [_episode(i, steps=3.0 if i < 27 else 2000.0, ttc_s=0.0 if i < 4 else 0.3 if i < 27 else 900.0,
                     brakes=0.0 if i < 28 else 30.0) for i in range(30)]
    s = summarize(rows)
    rates = [s.success, s.collision, *(share for _, share, _ in s.ttc_classes.values())]
    assert all(0.0 <= r.low <= r.value <= r.high <= 1.0 for r in rates)
    means = [s.min_ttc_s, s.mean_abs_jerk_mps3, s.emergency_brakes, s.steps,
             *(ttc for count, _, ttc in s.ttc_classes.values() if count > 1)]
    assert all(0.0 <= m.low <= m.value <= m.high for m in means), means
    for m, col in ((s.steps, "steps"), (s.min_ttc_s, "min_ttc_s"), (s.emergency_brakes, "emergency_brakes")):
        assert min(r[col] for r in rows) <= m.low and m.high <= max(r[col] for r in rows)
    assert s.reward.low >= min(r["reward_sum"] for r in rows)  # reward may be negative: its range is the data's
    assert summarize(rows) == s  # seeded
    text = "\n".join(summary_lines(s))
    assert "Wilson 95%" in text and text.count(MEAN_CI) >= 6 and "-" not in text.split("steps")[1]


def test_bootstrap_is_seeded_and_covers_the_mean() -> None:
    x = np.random.default_rng(3).normal(10.0, 2.0, size=40)
    a, b = bootstrap_ci(x, seed=1), bootstrap_ci(x, seed=1)
    assert a == b and a.low < x.mean() < a.high
    assert 0.8 < (a.high - a.low) < 1.6  # about 2 * 1.96 * 2 / sqrt(40) = 1.24
    ref = sps.bootstrap((x,), np.mean, n_resamples=5000, method="percentile", rng=np.random.default_rng(1))
    assert (a.low, a.high) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high))


def test_iqm_by_hand_and_against_trim_mean() -> None:
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # the middle half: 3, 4, 5, 6
    assert iqm([0.0, 0.0, 1.0, 100.0]) == 0.5  # robust to the outlier
    x = np.random.default_rng(0).random(13)
    assert iqm(x) == pytest.approx(sps.trim_mean(x, 0.25))
    assert math.isnan(iqm([]))


def test_iqm_ci_is_stratified() -> None:
    """Two tasks: every resample keeps each task's number of runs, so a task whose runs all agree adds no
    spread, and the interval equals scipy's bootstrap of the two samples resampled independently."""
    urban, suburban = [0.1, 0.5, 0.3, 0.8, 0.6], [0.9, 0.9, 0.9, 0.9]
    iv = iqm_ci([urban, suburban], seed=2)
    assert iv.value == pytest.approx(sps.trim_mean(urban + suburban, 0.25)) and iv.n == 9
    assert iv.low <= iv.value <= iv.high

    def statistic(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.asarray(sps.trim_mean(np.concatenate([a, b], axis=-1), 0.25, axis=-1))

    ref = sps.bootstrap((np.array(urban), np.array(suburban)), statistic, n_resamples=5000, method="percentile",
                        paired=False, vectorized=True, rng=np.random.default_rng(2))
    assert (iv.low, iv.high) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high))
    one = iqm_ci([[0.4]])
    assert one.value == 0.4 and math.isnan(one.low)  # one run: an estimate, no interval


def test_probability_of_improvement_by_hand_and_against_mann_whitney() -> None:
    # pairs (3,1) win, (3,3) tie, (4,1) win, (4,3) win -> (3 + 0.5) / 4
    assert improvement([3, 4], [1, 3]) == 0.875
    assert improvement([1, 2], [1, 2]) == 0.5 and improvement([0, 0], [1, 1]) == 0.0
    x, y = np.random.default_rng(5).integers(0, 5, 10), np.random.default_rng(6).integers(0, 5, 8)
    u = sps.mannwhitneyu(x, y, alternative="greater").statistic
    assert improvement(x, y) == pytest.approx(u / (len(x) * len(y)))
    iv = improvement_ci([x], [y], seed=0)
    assert iv.low <= iv.value <= iv.high and 0.0 <= iv.low and iv.high <= 1.0
    assert improvement_ci([x], [y], seed=0) == iv  # seeded
    same = improvement_ci([[0.2, 0.2]], [[0.2, 0.2]])
    assert (same.value, same.low, same.high) == (0.5, 0.5, 0.5)


def test_success_difference_newcombe_and_fisher() -> None:
    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 - 48/80, method 10: +0.0524 to +0.3339
    d = success_difference(56, 70, 48, 80)
    assert d.diff.value == pytest.approx(0.2)
    assert d.diff.low == pytest.approx(0.0524, abs=5e-4) and d.diff.high == pytest.approx(0.3339, abs=5e-4)
    assert d.detected and d.p_value == pytest.approx(sps.fisher_exact([[56, 14], [48, 32]]).pvalue)
    # 3/3 vs 0/3: two-sided Fisher p = 2 / C(6, 3) = 0.1 while Newcombe's interval excludes 0
    # (1 - hypot(1 - 0.4385, 0.5615) = 0.206): the two disagree, and no difference is claimed
    tiny = success_difference(3, 3, 0, 3)
    assert tiny.p_value == pytest.approx(0.1) and tiny.diff.low == pytest.approx(0.206, abs=1e-3)
    assert tiny.diff.excludes(0.0) and not tiny.detected
    same = success_difference(0, 20, 0, 20)
    assert same.diff.value == 0.0 and not same.detected and same.p_value == 1.0


def test_against_rliable() -> None:
    """Our IQM and probability of improvement against rliable's (the ``dev`` extra installs it: a missing rliable
    fails here rather than skipping the cross-check). Only ``rliable.metrics``: ``rliable.library`` (its
    bootstrap) imports ``arch``, and rliable 1.2 pins arch < 8, which does not import under pandas 3."""
    from rliable import metrics

    scores_x = np.array([[0.1, 0.9], [0.5, 0.7], [0.3, 0.8], [0.6, 0.95]])  # runs x tasks
    scores_y = np.array([[0.2, 0.6], [0.4, 0.5], [0.0, 0.9]])
    assert iqm(scores_x) == pytest.approx(metrics.aggregate_iqm(scores_x))
    assert iqm_ci(list(scores_x.T)).value == pytest.approx(metrics.aggregate_iqm(scores_x))
    assert improvement_ci(list(scores_x.T), list(scores_y.T)).value == pytest.approx(
        metrics.probability_of_improvement(scores_x, scores_y))
    rng = np.random.default_rng(7)  # ties (success rates of 20 episodes), three tasks, unequal arms
    x, y = rng.integers(0, 21, (5, 3)) / 20, rng.integers(0, 21, (4, 3)) / 20
    assert iqm(x) == pytest.approx(metrics.aggregate_iqm(x))
    assert improvement_ci(list(x.T), list(y.T)).value == pytest.approx(metrics.probability_of_improvement(x, y))
    for k in range(3):
        assert improvement(x[:, k], y[:, k]) == pytest.approx(
            metrics.probability_of_improvement(x[:, k:k + 1], y[:, k:k + 1]))
