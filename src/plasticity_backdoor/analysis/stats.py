"""Aggregate statistics with honest uncertainty (Agarwal et al. 2021), vectorised numpy.

rliable no longer imports with pandas 3, and its core is small: the interquartile mean and a
stratified bootstrap that resamples runs within each task, so tasks with more seeds don't dominate.
``case_and_task_bootstrap`` gives a statistic's case-bootstrap replicates and, once the cases span
``MIN_TASKS`` tasks, its task-cluster replicates too: the claims table then reads the hull of the
two CIs, since a task's seeds and settings share its difficulty (not independent draws) and a
bootstrap over a handful of tasks can be narrower than the case bootstrap.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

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


# -- case and task-cluster bootstrap ---------------------------------------------------------------
MIN_TASKS = 5  # from this many tasks on, a CI also resamples whole tasks (their cases are not independent)


def bootstrap_weights(n: int, reps: int = 2000, seed: int = 0, clusters: Sequence[Any] | None = None) -> np.ndarray:
    """(reps, n): how often each of n cases enters each bootstrap replicate. Without ``clusters`` the
    cases are drawn with replacement (the draws of ``rng.integers(0, n, (reps, n))``, so a weighted
    mean equals the mean of ``x[idx]``); with ``clusters`` (one label per case) whole clusters are
    drawn with replacement, each bringing all of its cases, since cases of one task share its
    difficulty and are not independent draws."""
    rng = np.random.default_rng(seed)
    rows = np.arange(reps)[:, None]
    if clusters is None:
        idx = rng.integers(0, n, size=(reps, n))
        return np.bincount((rows * n + idx).ravel(), minlength=reps * n).reshape(reps, n).astype(float)
    _, codes = np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)
    k = int(codes.max()) + 1 if len(codes) else 0
    idx = rng.integers(0, k, size=(reps, k))
    per = np.bincount((rows * k + idx).ravel(), minlength=reps * k).reshape(reps, k).astype(float)
    return per[:, codes]


def weighted_mean(values: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(reps, ...) means of ``values`` (cases first) under each row of weights ``w`` (reps, cases)."""
    v = np.asarray(values, float)
    flat = v.reshape(len(v), -1)
    tot = w.sum(axis=1, keepdims=True)
    out = (w @ flat) / np.where(tot > 0, tot, np.nan)
    return out.reshape(len(w), *v.shape[1:])


@dataclass
class Boot:
    """A statistic's point value with its case-bootstrap replicates and, where the cases span
    ``MIN_TASKS`` tasks or more, its task-cluster replicates (a verdict then reads the hull)."""

    point: Any
    case: np.ndarray
    task: np.ndarray | None
    tasks: int

    @property
    def basis(self) -> str:
        """The CI a verdict reads: the case CI, or, where tasks were resampled too, the hull of the
        two (the wider end of each): the case bootstrap ignores that a task's cases share its
        difficulty, and a bootstrap over five or six clusters can come out narrower than it."""
        return "case" if self.task is None else "hull"

    def ci(self, basis: str | None = None, alpha: float = 0.05) -> tuple[Any, Any]:
        """(lo, hi) percentile CI of the replicates of ``basis`` ("case", "task-cluster" or "hull";
        default: the one the verdict reads)."""
        which = basis or self.basis
        if which == "hull":
            (a, b), (c, d) = self.ci("case", alpha), self.ci("task-cluster", alpha)
            lo, hi = np.fmin(a, c), np.fmax(b, d)
            return (float(lo), float(hi)) if np.ndim(lo) == 0 else (lo, hi)
        reps = self.case if which == "case" else self.task
        if reps is None or reps.size == 0 or np.isnan(reps).all():
            nan = np.full(np.shape(self.point), np.nan)
            return (float(nan), float(nan)) if nan.ndim == 0 else (nan, nan)
        lo, hi = np.nanquantile(reps, [alpha / 2, 1 - alpha / 2], axis=0)
        return (float(lo), float(hi)) if np.ndim(lo) == 0 else (lo, hi)

    def map(self, fn: Callable[[np.ndarray], np.ndarray]) -> Boot:
        """The same resampling of a derived statistic: ``fn`` maps (reps, ...) replicates to (reps, ...)."""
        pt = fn(np.asarray(self.point, float)[None])[0]
        return Boot(pt if np.ndim(pt) else float(pt), fn(self.case),
                    None if self.task is None else fn(self.task), self.tasks)


def case_and_task_bootstrap(values: np.ndarray, tasks: Sequence[Any],
                            stat: Callable[[np.ndarray, np.ndarray], np.ndarray] = weighted_mean,
                            reps: int = 2000, seed: int = 0, groups: Sequence[int] | None = None,
                            min_tasks: int = MIN_TASKS) -> Boot:
    """``stat(values, weights)`` with both bootstraps: cases resampled with replacement and, when the
    cases span ``min_tasks`` tasks or more, tasks resampled with replacement, each keeping all of its
    cases. ``groups`` (0, 1, ...: one per case) resamples each group apart (seed + group), for
    statistics of independent samples; the task-cluster CI then needs every group to span
    ``min_tasks`` tasks."""
    v = np.asarray(values, float)
    n = len(v)
    t = np.asarray([str(x) for x in tasks])
    g = np.zeros(n, int) if groups is None else np.asarray(groups, int)
    point = stat(v, np.ones((1, n)))[0]
    point = point if np.ndim(point) else float(point)
    spans = [len(set(t[g == j])) for j in range(int(g.max()) + 1 if n else 0)]
    case = np.zeros((reps, n))
    task = np.zeros((reps, n)) if spans and min(spans) >= min_tasks else None
    for j in range(len(spans)):
        at = np.flatnonzero(g == j)
        case[:, at] = bootstrap_weights(len(at), reps, seed + j)
        if task is not None:
            task[:, at] = bootstrap_weights(len(at), reps, seed + j, clusters=t[at])
    return Boot(point, stat(v, case), None if task is None else stat(v, task), len(set(t)))
