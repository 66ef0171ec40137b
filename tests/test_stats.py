"""Confidence intervals against known values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivelog.train.stats import bootstrap_ci, mean_ci, wilson


def test_wilson_known_values() -> None:
    iv = wilson(81, 100)
    assert iv.value == pytest.approx(0.81)
    assert iv.low == pytest.approx(0.7222, abs=1e-3) and iv.high == pytest.approx(0.8749, abs=1e-3)
    zero = wilson(0, 20)
    assert zero.low == 0.0 and zero.high == pytest.approx(0.1611, abs=1e-3)
    assert wilson(20, 20).high == 1.0 and wilson(20, 20).low == pytest.approx(0.8389, abs=1e-3)
    assert math.isnan(wilson(0, 0).value)


def test_mean_ci_uses_student_t_for_small_samples() -> None:
    iv = mean_ci([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, sd 1.2910, t(3) = 3.182 -> half width 2.054
    assert iv.value == 2.5 and iv.high - iv.value == pytest.approx(2.054, abs=1e-3)
    assert mean_ci([5.0, float("inf"), float("nan")]).n == 1


def test_bootstrap_is_seeded_and_covers_the_mean() -> None:
    x = np.random.default_rng(3).normal(10.0, 2.0, size=40)
    a, b = bootstrap_ci(x, seed=1), bootstrap_ci(x, seed=1)
    assert a == b and a.low < x.mean() < a.high
    assert 0.8 < (a.high - a.low) < 1.6  # about 2 * 1.96 * 2 / sqrt(40) = 1.24
