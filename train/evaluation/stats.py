"""Confidence intervals and comparisons for evaluation reports, computed by ``scipy.stats``.

- Rates: Wilson score intervals (:func:`wilson`, ``scipy.stats.binomtest(...).proportion_ci(method="wilson")``).
- Means over episodes (TTC, jerk, brakes, steps, reward, times): the BCa bootstrap of the mean (:func:`mean_ci`,
  ``scipy.stats.bootstrap``, seeded). Every bound is the mean of a resample, so it lies within the values' own
  [min, max] and hence within the quantity's range: a time, a count or a TTC never gets a negative bound, as a
  Student-t interval on skewed, non-negative values does (issue 33: "steps 237 [-32, 507]").
- Across training runs, the estimators of Agarwal et al. (NeurIPS 2021, "Deep RL at the Edge of the
  Statistical Precipice", the ``rliable`` library): the interquartile mean with a stratified percentile
  bootstrap (:func:`iqm_ci`) and the probability of improvement with its bootstrap interval
  (:func:`improvement_ci`). Both resample with ``scipy.stats.bootstrap``, which resamples each sample it is
  given independently: one sample per task (stratum) and per arm is exactly rliable's stratified bootstrap.
- A difference of two success rates: Newcombe's hybrid score interval (his method 10, built from the two Wilson
  intervals) and Fisher's exact test (:func:`success_difference`, ``scipy.stats.fisher_exact``).

All intervals are two-sided 95% unless ``level`` says otherwise; functions are pure and seeded.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats as sps

Scores = Sequence[float] | np.ndarray
"""One score per training run (e.g. each run's held-out success rate)."""
RESAMPLES = 5000
MEAN_CI = "mean, 95% BCa bootstrap"
"""What a :func:`mean_ci` interval is, for the lines and tables that print one."""
RATE_CI = "Wilson 95%"
"""What a :func:`wilson` interval is."""
_BATCH = 1000  # resamples per batch: memory stays ~1000 x n floats for thousands of iteration rows


@dataclass(frozen=True, slots=True)
class Interval:
    """A point estimate with a confidence interval [low, high] over ``n`` observations."""

    value: float
    low: float
    high: float
    n: int

    def fmt(self, digits: int = 2, pct: bool = False) -> str:
        if pct:
            return f"{100 * self.value:.{max(digits - 2, 0)}f}% [{100 * self.low:.{max(digits - 2, 0)}f}, " \
                   f"{100 * self.high:.{max(digits - 2, 0)}f}]"
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def excludes(self, x: float) -> bool:
        """True when ``x`` lies outside [low, high] (False when the interval is undefined)."""
        return bool(self.low > x or self.high < x)


NAN = Interval(math.nan, math.nan, math.nan, 0)


def _finite(values: Scores) -> np.ndarray:
    x = np.asarray(values, dtype=float).ravel()
    return x[np.isfinite(x)]


def wilson(successes: int, n: int, level: float = 0.95) -> Interval:
    """Wilson score interval for ``successes`` of ``n`` (well-behaved at 0 and n)."""
    if n <= 0:
        return NAN
    ci = sps.binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="wilson")
    low = 0.0 if successes == 0 else float(ci.low)  # exact ends, free of rounding noise
    high = 1.0 if successes == n else float(ci.high)
    return Interval(successes / n, low, high, n)


def mean_ci(values: Scores, *, level: float = 0.95, resamples: int = RESAMPLES, seed: int = 0) -> Interval:
    """Mean with a bias-corrected and accelerated (BCa) bootstrap interval, seeded; NaNs and infinities are
    dropped (one value: no interval). The bounds are quantiles of resampled means, so they lie within
    [min, max] of the values: inside the quantity's range whatever its skew. Should BCa be undefined (scipy
    returns NaN when its bias correction or acceleration degenerates) the percentile bootstrap is used."""
    x = _finite(values)
    if len(x) == 0:
        return NAN
    value = float(x.mean())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=sps.DegenerateDataWarning)
        iv = _bootstrap([x], _mean, value, len(x), level=level, resamples=resamples, seed=seed, method="BCa")
    if math.isnan(iv.low) and len(x) > 1:
        iv = _bootstrap([x], _mean, value, len(x), level=level, resamples=resamples, seed=seed)
    return iv


def _mean(s: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.asarray(np.mean(s, axis=axis))


def _bootstrap(samples: Sequence[np.ndarray], statistic: Any, value: float, n: int, *, level: float,
               resamples: int, seed: int, method: str = "percentile") -> Interval:
    """Bootstrap interval (``method``: percentile or BCa) of ``statistic`` over independently resampled
    ``samples`` (scipy.stats.bootstrap)."""
    if any(len(s) < 2 for s in samples):  # scipy needs two observations per sample: no interval
        return Interval(value, math.nan, math.nan, n)
    if all(np.all(s == s[0]) for s in samples):  # every resample is the data itself
        return Interval(value, value, value, n)
    batch = _BATCH if method == "BCa" else None  # the percentile draws stay those of one unbatched call
    res = sps.bootstrap(tuple(samples), statistic, n_resamples=resamples, confidence_level=level, batch=batch,
                        method=method, vectorized=True, paired=False, rng=np.random.default_rng(seed))
    ci = res.confidence_interval
    return Interval(value, float(ci.low), float(ci.high), n)


def bootstrap_ci(values: Scores, *, level: float = 0.95, resamples: int = RESAMPLES, seed: int = 0) -> Interval:
    """Percentile bootstrap interval of the mean (for spreads across training runs); NaNs are dropped."""
    x = _finite(values)
    if len(x) == 0:
        return NAN
    return _bootstrap([x], _mean, float(x.mean()), len(x), level=level, resamples=resamples, seed=seed)


def iqm(scores: Scores) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores (``scipy.stats.trim_mean`` at 0.25, as
    rliable's ``aggregate_iqm``); NaN for no scores."""
    x = _finite(scores)
    return float(sps.trim_mean(x, 0.25)) if len(x) else math.nan


def _tasks(tasks: Sequence[Scores]) -> list[np.ndarray]:
    return [t for t in (_finite(s) for s in tasks) if len(t)]


def iqm_ci(tasks: Sequence[Scores], *, level: float = 0.95, resamples: int = RESAMPLES, seed: int = 0
           ) -> Interval:
    """IQM of the run scores of every task pooled, with a stratified bootstrap interval: each task's runs
    are resampled within that task (``tasks``: one sequence of run scores per task, e.g. per scenario)."""
    samples = _tasks(tasks)
    if not samples:
        return NAN
    pooled = np.concatenate(samples)

    def statistic(*s: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.asarray(sps.trim_mean(np.concatenate(s, axis=-1), 0.25, axis=-1))

    return _bootstrap(samples, statistic, iqm(pooled), len(pooled), level=level, resamples=resamples, seed=seed)


def improvement(x: Scores, y: Scores) -> float:
    """P(X > Y) for a run X of one arm and a run Y of the other, ties counting 1/2: the Mann-Whitney U of
    ``x`` over ``n_x * n_y`` (rliable's ``probability_of_improvement`` for one task); NaN when either is empty."""
    a, b = _finite(x), _finite(y)
    if not len(a) or not len(b):
        return math.nan
    return float(_improvement(a, b))


def _improvement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vectorised over leading axes: a (..., n), b (..., m) -> P(a > b) + P(a = b) / 2 per leading index."""
    gt = (a[..., :, None] > b[..., None, :]).mean(axis=(-2, -1))
    eq = (a[..., :, None] == b[..., None, :]).mean(axis=(-2, -1))
    return np.asarray(gt + 0.5 * eq)


def improvement_ci(x_tasks: Sequence[Scores], y_tasks: Sequence[Scores], *, level: float = 0.95,
                   resamples: int = RESAMPLES, seed: int = 0) -> Interval:
    """Probability of improvement of arm X over arm Y, averaged over tasks, with a stratified bootstrap
    interval (each arm's runs resampled independently within each task). ``x_tasks[k]`` and ``y_tasks[k]``
    are the two arms' run scores on task k; tasks where either arm has no runs are left out."""
    pairs = [(a, b) for a, b in zip((_finite(s) for s in x_tasks), (_finite(s) for s in y_tasks), strict=True)
             if len(a) and len(b)]
    if not pairs:
        return NAN
    k = len(pairs)
    value = float(np.mean([_improvement(a, b) for a, b in pairs]))

    def statistic(*s: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.asarray(np.mean([_improvement(s[i], s[k + i]) for i in range(k)], axis=0))

    samples = [a for a, _ in pairs] + [b for _, b in pairs]
    n = sum(len(a) for a in samples)
    return _bootstrap(samples, statistic, value, n, level=level, resamples=resamples, seed=seed)


@dataclass(frozen=True, slots=True)
class Difference:
    """Success rate of arm A minus that of arm B over pooled episodes: Newcombe's interval, Fisher's p."""

    a: Interval
    b: Interval
    diff: Interval
    p_value: float
    """Two-sided Fisher exact test of the 2x2 table (successes, failures) x (A, B)."""
    level: float = 0.95

    @property
    def detected(self) -> bool:
        """A difference is claimed only when the interval excludes 0 **and** Fisher's test rejects at the
        interval's level (they can disagree on small samples: 3/3 vs 0/3 excludes 0 at p = 0.1)."""
        return self.diff.excludes(0.0) and self.p_value < 1 - self.level

    @property
    def borderline(self) -> bool:
        """The interval excludes 0 but the exact test does not reject."""
        return self.diff.excludes(0.0) and not self.detected


def success_difference(successes_a: int, n_a: int, successes_b: int, n_b: int, level: float = 0.95
                       ) -> Difference:
    """Difference of two success rates: Newcombe's hybrid score interval (1998, method 10) from the two Wilson
    intervals, and the two-sided Fisher exact test (``scipy.stats.fisher_exact``)."""
    a, b = wilson(successes_a, n_a, level), wilson(successes_b, n_b, level)
    if not (n_a and n_b):
        return Difference(a, b, NAN, math.nan, level)
    d = a.value - b.value
    low = d - math.hypot(a.value - a.low, b.high - b.value)
    high = d + math.hypot(a.high - a.value, b.value - b.low)
    table = [[successes_a, n_a - successes_a], [successes_b, n_b - successes_b]]
    p = float(sps.fisher_exact(table, alternative="two-sided").pvalue)
    return Difference(a, b, Interval(d, max(-1.0, low), min(1.0, high), n_a + n_b), p, level)
