"""Confidence intervals for evaluation reports: Wilson for rates, Student t for means, bootstrap for spreads.

All intervals are two-sided 95% unless ``level`` says otherwise; functions are pure and seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

# Two-sided 97.5% quantiles of Student's t for df 1..30 (beyond: the normal quantile is within 1%).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


@dataclass(frozen=True, slots=True)
class Interval:
    """A point estimate with a confidence interval [low, high]."""

    value: float
    low: float
    high: float
    n: int

    def fmt(self, digits: int = 2, pct: bool = False) -> str:
        if pct:
            return f"{100 * self.value:.{max(digits - 2, 0)}f}% [{100 * self.low:.{max(digits - 2, 0)}f}, " \
                   f"{100 * self.high:.{max(digits - 2, 0)}f}]"
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _z(level: float) -> float:
    return NormalDist().inv_cdf(0.5 + level / 2)


def wilson(successes: int, n: int, level: float = 0.95) -> Interval:
    """Wilson score interval for a proportion (well-behaved at 0 and n)."""
    if n <= 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    z = _z(level)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends, free of rounding noise
    high = 1.0 if successes == n else min(1.0, centre + half)
    return Interval(p, low, high, n)


def mean_ci(values: np.ndarray | list[float], level: float = 0.95) -> Interval:
    """Mean with a Student-t interval (normal quantile beyond 30 degrees of freedom); NaNs are dropped."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    if n == 1:
        return Interval(mean, math.nan, math.nan, 1)
    q = _T975[n - 2] if level == 0.95 and n - 1 <= len(_T975) else _z(level)
    half = q * float(x.std(ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


def bootstrap_ci(values: np.ndarray | list[float], *, level: float = 0.95, resamples: int = 5000,
                 seed: int = 0) -> Interval:
    """Percentile bootstrap interval of the mean (for spreads across training seeds)."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(x.mean()), float(lo), float(hi), n)
