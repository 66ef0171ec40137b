"""The comparison report's PNG figures (matplotlib, Agg backend): plain data in, one small PNG per figure out.

Every function takes series already queried from the store (see :mod:`drivelog.train.research.report`) and
writes one file; none queries anything itself. Figures are 80 dpi so the committed report stays small.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: reports are written by batch jobs and CI
import matplotlib.pyplot as plt
import numpy as np

DPI = 80
TTC_CLIP_S = 20.0
"""TTC above this (or +inf: never closing) is drawn at this value (s)."""
COLORS = {"ppo": "#1f77b4", "lfppo": "#d62728", "ppo_gauss": "#2ca02c", "idm": "#000000"}
"""Arm colours; ``idm`` is SUMO's driver, the reference of ``compare --protocol paper``."""
Curves = Mapping[str, Mapping[int, Sequence[float]]]
"""algo -> iteration -> one value per training seed."""


def _color(algo: str) -> str:
    return COLORS.get(algo, "#7f7f7f")


def _legend(ax: plt.Axes) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def training_curves(curves: Mapping[str, Curves], path: Path, title: str) -> Path:
    """A 2x2 grid (one panel per metric name in ``curves``): mean over seeds, min-max band, per algo."""
    fig, axes = plt.subplots(2, 2, figsize=(9, 6))
    for ax, (metric, by_algo) in zip(axes.flat, curves.items(), strict=False):
        for algo, per_iter in by_algo.items():
            its = sorted(per_iter)
            values = [np.asarray(per_iter[i], dtype=float) for i in its]
            mean = [float(np.nanmean(v)) for v in values]
            ax.plot(its, mean, color=_color(algo), label=algo, marker="o", markersize=3)
            ax.fill_between(its, [float(np.nanmin(v)) for v in values], [float(np.nanmax(v)) for v in values],
                            color=_color(algo), alpha=0.15)
        ax.set_title(metric)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    _legend(axes.flat[0])
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def ttc_distribution(min_ttc: Mapping[str, Sequence[float]], path: Path, title: str) -> Path:
    """Histogram of the episodes' minimum TTC per algo (clipped at :data:`TTC_CLIP_S`; 0 = collision)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = [float(b) for b in np.linspace(0, TTC_CLIP_S, 21)]
    for algo, values in min_ttc.items():
        v = np.minimum(np.nan_to_num(np.asarray(values, dtype=float), posinf=TTC_CLIP_S), TTC_CLIP_S)
        ax.hist(v, bins=bins, histtype="step", linewidth=1.8, color=_color(algo), label=f"{algo} (n={len(v)})")
    for edge in (0.5, 5.0, 10.0):
        ax.axvline(edge, color="#999999", linestyle=":", linewidth=1)
    ax.set_xlabel(f"episode minimum TTC (s, clipped at {TTC_CLIP_S:g}; class edges 0.5, 5, 10 s)")
    ax.set_ylabel("episodes")
    ax.set_title(title, fontsize=10)
    _legend(ax)
    return _save(fig, path)


def ttc_over_steps(series: Mapping[str, tuple[Sequence[int], Sequence[float]]], path: Path, title: str) -> Path:
    """Per-tick TTC of one episode, one line per algo (clipped at :data:`TTC_CLIP_S`)."""
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for algo, (steps, ttc) in series.items():
        v = np.minimum(np.nan_to_num(np.asarray(ttc, dtype=float), posinf=TTC_CLIP_S), TTC_CLIP_S)
        ax.plot(np.asarray(steps) * 0.05, v, color=_color(algo), label=algo, linewidth=1.2)
    ax.set_xlabel("time in episode (s)")
    ax.set_ylabel(f"TTC (s, clipped at {TTC_CLIP_S:g})")
    ax.set_ylim(-0.5, TTC_CLIP_S + 1)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path)


def jerk_over_training(curves: Curves, path: Path, title: str) -> Path:
    """Mean |jerk| of the rollout episodes per iteration (mean over seeds, min-max band)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for algo, per_iter in curves.items():
        its = sorted(per_iter)
        values = [np.asarray(per_iter[i], dtype=float) for i in its]
        ax.plot(its, [float(np.nanmean(v)) for v in values], color=_color(algo), label=algo, marker="o",
                markersize=3)
        ax.fill_between(its, [float(np.nanmin(v)) for v in values], [float(np.nanmax(v)) for v in values],
                        color=_color(algo), alpha=0.15)
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean |jerk| of rollout episodes (m/s³)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path)


def success_vs_threshold(curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], path: Path,
                         title: str) -> Path:
    """Share of episodes that succeeded with minimum TTC >= threshold, against the threshold (s)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for algo, (tau, share) in curves.items():
        ax.plot(tau, share, color=_color(algo), label=algo, linewidth=1.6)
    ax.set_xlabel("minimum-TTC threshold (s)")
    ax.set_ylabel("success with min TTC >= threshold")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path)


def finite_or_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)
