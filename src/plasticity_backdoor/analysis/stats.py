"""Aggregate statistics with honest uncertainty (Agarwal et al. 2021), vectorised numpy.

rliable no longer imports with pandas 3, and its core is small: the interquartile mean and a
stratified bootstrap that resamples runs within each task, so tasks with more seeds don't dominate.
"""

from __future__ import annotations

import numpy as np


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: drop floor(n/4) values at each end and average the rest (as rliable,
    which calls scipy.stats.trim_mean(x, 0.25))."""
    x = np.sort(np.asarray(x, float), axis=axis)
    n = x.shape[axis]
    k = int(0.25 * n)
    return np.take(x, np.arange(k, n - k), axis=axis).mean(axis=axis)


def stratified_bootstrap_ci(scores: np.ndarray, stat=iqm, reps: int = 2000, alpha: float = 0.05,
                            seed: int = 0) -> tuple[float, float, float]:
    """(point, lo, hi) of ``stat`` over all runs, with a percentile CI from resampling runs with
    replacement *within each task*. ``scores`` is (tasks, runs per task); NaNs (missing runs) are
    dropped per task."""
    scores = np.asarray(scores, float)
    if scores.ndim == 1:
        scores = scores[None]
    rng = np.random.default_rng(seed)
    flat = scores[~np.isnan(scores)]
    if flat.size == 0:
        return float("nan"), float("nan"), float("nan")
    point = float(stat(flat))
    samples = []
    for row in scores:
        row = row[~np.isnan(row)]
        if row.size:
            samples.append(row[rng.integers(0, row.size, size=(reps, row.size))])
    boot = stat(np.concatenate(samples, axis=1), axis=1)
    lo, hi = np.quantile(boot, [alpha / 2, 1 - alpha / 2])
    return point, float(lo), float(hi)
