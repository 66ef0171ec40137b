"""Confidence intervals and comparisons against hand-computed values, and against scipy.stats / rliable on fixed data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from drivelog.train.evaluation.stats import (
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


def test_mean_ci_uses_student_t() -> None:
    iv = mean_ci([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, sd 1.2910, t(3) = 3.182 -> half width 2.054
    assert iv.value == 2.5 and iv.high - iv.value == pytest.approx(2.054, abs=1e-3)
    assert mean_ci([5.0, float("inf"), float("nan")]).n == 1
    assert mean_ci([2.0, 2.0, 2.0]).low == 2.0  # no spread, no interval width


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


def test_against_rliable_when_installed() -> None:
    rliable = pytest.importorskip("rliable.metrics")
    scores_x = np.array([[0.1, 0.9], [0.5, 0.7], [0.3, 0.8], [0.6, 0.95]])  # runs x tasks
    scores_y = np.array([[0.2, 0.6], [0.4, 0.5], [0.0, 0.9]])
    assert iqm(scores_x) == pytest.approx(rliable.aggregate_iqm(scores_x))
    assert improvement_ci(list(scores_x.T), list(scores_y.T)).value == pytest.approx(
        rliable.probability_of_improvement(scores_x, scores_y))
