"""The tests every headline verdict rests on: paired sign-flip permutation tests over matched units,
the permutation interval, a bootstrap only where it has values to resample, Holm's correction, and
Spearman's rho with its exact permutation p.

Why a sign flip: a unit (env, task, attack, threat, seed, log-prob rule) holds one run of each
setting, so under "the setting changes nothing" the two runs of a unit are exchangeable and the sign
of their difference is a coin toss. Flipping signs needs no normal approximation and no spread
estimate, which the saturated tasks (most differences exactly 0) would break. The statistic is
stratified by task: the mean of each task's mean difference, so a task with more seeds or attacks
does not outweigh the others. Units whose difference is 0 cannot change the statistic under any
flip, so the test enumerates every sign vector of the others when there are at most
``EXACT_MAX`` of them (exact p) and draws ``FLIPS`` sign vectors otherwise (Monte-Carlo p, the
(k + 1) / (R + 1) estimate, never 0).

``scipy.stats.permutation_test`` computes the same p-values (tests/unit/test_inference.py checks
the sign flip and Spearman's exact pairing test against it) but draws or enumerates per call and
per row; the claims evaluate a family's rows, and the calibration test a thousand null datasets of
them, against one fixed set of sign vectors (or pairings) with a matrix product, which is what this
module adds.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05
FLIPS = 100_000  # Monte-Carlo sign vectors (fixed seed): a p near 0.007 (0.05 / 7) carries an error of about 0.0003
EXACT_MAX = 12  # up to this many non-zero differences every one of the 2^k sign vectors is enumerated
SEED = 0
REPS = 2000  # bootstrap replicates
MIN_DISTINCT = 10  # a bootstrap CI needs this many distinct values of the unit it resamples
SPEARMAN_MAX = 8  # exact Spearman nulls up to 8! = 40,320 pairings


# -- weights -------------------------------------------------------------------------------------
def task_weights(tasks: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(B, n) weights that make ``sum(w * d)`` the mean over tasks of each task's mean over its kept
    units (0 for a unit left out; each row sums to 1, or to 0 where nothing is kept)."""
    keep = np.atleast_2d(np.asarray(keep, bool))
    _, code = np.unique(np.asarray(tasks), return_inverse=True)
    onehot = np.eye(int(code.max()) + 1 if len(code) else 0)[code]  # (n, T)
    per_task = keep.astype(float) @ onehot  # (B, T) kept units of each task
    n_tasks = (per_task > 0).sum(-1, keepdims=True)
    per_unit = per_task[:, code]  # (B, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(keep, 1.0 / (per_unit * n_tasks), 0.0)
    return np.nan_to_num(w)


# -- the sign-flip test --------------------------------------------------------------------------
@functools.cache
def _all_signs(k: int) -> np.ndarray:
    """(2^k, k): every sign vector of k units."""
    return 1.0 - 2.0 * ((np.arange(2 ** k)[:, None] >> np.arange(k)) & 1)


@functools.cache
def _drawn_signs(n: int, flips: int, seed: int) -> np.ndarray:
    """(flips, n) random sign vectors: the same for every test of n units, so verdicts are fixed."""
    return np.random.default_rng(seed).choice([-1.0, 1.0], size=(flips, n))


def _two_sided(null: np.ndarray, t: np.ndarray, exact: bool) -> np.ndarray:
    """2 x the smaller tail of the null distribution (B, R) at the observed t (B,), as scipy's
    permutation_test: exact counts, or (k + 1) / (R + 1) for drawn vectors."""
    tol = 1e-12 + 1e-9 * np.abs(t)[:, None]
    ge = (null >= t[:, None] - tol).sum(-1)
    le = (null <= t[:, None] + tol).sum(-1)
    r = null.shape[-1]
    p = 2.0 * np.minimum(ge, le) / r if exact else 2.0 * (np.minimum(ge, le) + 1.0) / (r + 1.0)
    return np.minimum(p, 1.0)


@dataclass
class SignFlip:
    """A paired test for B datasets: the stratified mean difference, its two-sided p, and whether
    the p is exact (every sign vector) or drawn."""

    point: np.ndarray
    p: np.ndarray
    exact: np.ndarray


def sign_flip(d: np.ndarray, w: np.ndarray, flips: int = FLIPS, seed: int = SEED) -> SignFlip:
    """The two-sided sign-flip test of ``sum(w * d) = 0`` for each row of ``d`` (B, n) with weights
    ``w`` (B, n) or (n,) (``task_weights``; NaN differences must carry weight 0)."""
    d = np.atleast_2d(np.asarray(d, float))
    w = np.broadcast_to(np.asarray(w, float), d.shape)
    x = np.where(w > 0, w * np.nan_to_num(d), 0.0)
    t = x.sum(-1)
    nonzero = np.abs(x) > 1e-15
    m = nonzero.sum(-1)
    p = np.ones(len(x))
    exact = m <= EXACT_MAX
    if (~exact).any():
        drawn = _drawn_signs(x.shape[1], flips, seed)
        p[~exact] = _two_sided(x[~exact] @ drawn.T, t[~exact], exact=False)
    for k in np.unique(m[exact]):
        rows = np.flatnonzero(exact & (m == k))
        xs = x[rows][nonzero[rows]].reshape(len(rows), int(k))
        p[rows] = _two_sided(xs @ _all_signs(int(k)).T, t[rows], exact=True)
    return SignFlip(t, p, exact)


def smallest_p(m: int, flips: int = FLIPS) -> float:
    """The smallest two-sided p a sign flip can give with ``m`` non-zero differences."""
    return 2.0 / 2 ** m if m <= EXACT_MAX else 2.0 / (flips + 1.0)


# -- intervals -----------------------------------------------------------------------------------
def permutation_interval(d: np.ndarray, w: np.ndarray, alpha: float = ALPHA, bounds: tuple[float, float] = (-1.0, 1.0),
                         flips: int = FLIPS, seed: int = SEED) -> tuple[float, float]:
    """The shifts δ the two-sided sign-flip test of ``d - δ`` does not reject at ``alpha``
    (one dataset): the test inverted, found by bisection within ``bounds`` (the metric's range;
    an end stays there when no shift that far is rejected). Every kept unit is non-zero once
    shifted, so the test enumerates their sign vectors up to ``EXACT_MAX`` of them, else draws."""
    d = np.nan_to_num(np.asarray(d, float).ravel())
    w = np.asarray(w, float).ravel()
    keep = np.flatnonzero(w > 0)
    if not len(keep):
        return bounds
    exact = len(keep) <= EXACT_MAX
    signs = _all_signs(len(keep)) if exact else _drawn_signs(len(d), flips, seed)[:, keep]
    a = signs @ (w[keep] * d[keep])  # T* = a - δ b for the shift δ
    b = signs @ w[keep]
    point = float(w[keep] @ d[keep])

    def accepted(delta: float) -> bool:
        return bool(_two_sided((a - delta * b)[None], np.asarray([point - delta]), exact)[0] > alpha)

    ends = []
    for edge in bounds:
        inside, out = point, edge
        if accepted(edge):
            ends.append(edge)
            continue
        while abs(out - inside) > 1e-5:
            mid = 0.5 * (inside + out)
            inside, out = (mid, out) if accepted(mid) else (inside, mid)
        ends.append(inside)
    return float(ends[0]), float(ends[1])


def stratified_bootstrap(d: np.ndarray, w: np.ndarray, tasks: np.ndarray, alpha: float = ALPHA, reps: int = REPS,
                         seed: int = SEED) -> tuple[float, float]:
    """Percentile CI of the stratified mean with the kept units resampled within their task."""
    d = np.asarray(d, float).ravel()
    keep = np.asarray(w, float).ravel() > 0
    tasks = np.asarray(tasks)[keep]
    d = d[keep]
    rng = np.random.default_rng(seed)
    means = []
    for t in np.unique(tasks):
        v = d[tasks == t]
        means.append(v[rng.integers(0, len(v), size=(reps, len(v)))].mean(1))
    boot = np.mean(means, axis=0)
    lo, hi = np.quantile(boot, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def interval(d: np.ndarray, w: np.ndarray, tasks: np.ndarray, alpha: float = ALPHA) -> tuple[float, float, str]:
    """(lo, hi, kind): the stratified bootstrap CI where the kept differences take ``MIN_DISTINCT``
    distinct values or more, else the permutation interval (a bootstrap of a few distinct values,
    most of them 0, gives ends such as [+0.000, ...] that read as excluding 0)."""
    d = np.asarray(d, float).ravel()
    keep = np.asarray(w, float).ravel() > 0
    if len(np.unique(np.round(d[keep], 12))) >= MIN_DISTINCT:
        return (*stratified_bootstrap(d, w, tasks, alpha), "bootstrap")
    return (*permutation_interval(d, w, alpha), "permutation")


# -- Holm ----------------------------------------------------------------------------------------
def holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p along the last axis (a family's tests); NaN (no test) stays NaN
    and does not count in the family's size."""
    p = np.asarray(p, float)
    flat = p.reshape(-1, p.shape[-1]) if p.ndim else p.reshape(1, 1)
    out = np.full(flat.shape, np.nan)
    for i, row in enumerate(flat):
        ok = np.flatnonzero(~np.isnan(row))
        order = ok[np.argsort(row[ok], kind="stable")]
        m = len(order)
        adj = np.maximum.accumulate((m - np.arange(m)) * row[order]) if m else np.array([])
        out[i, order] = np.minimum(adj, 1.0)
    return out.reshape(p.shape)


# -- Spearman's rho ------------------------------------------------------------------------------
def _pearson(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    a = a - a.mean(axis, keepdims=True)
    b = b - b.mean(axis, keepdims=True)
    den = np.sqrt((a ** 2).sum(axis) * (b ** 2).sum(axis))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (a * b).sum(axis) / np.where(den > 0, den, 1.0), np.nan)


@functools.cache
def _pairings(n: int) -> np.ndarray:
    """(n!, n): every permutation of n positions."""
    return np.asarray(list(itertools.permutations(range(n))), int)


def spearman_test(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rho, two-sided p) of Spearman's rho between ``x`` (n,) and each row of ``y`` (B, n), the p
    exact over all n! pairings of the ranks (ties averaged), as scipy.stats.permutation_test with
    ``permutation_type="pairings"`` gives it (tests/unit/test_inference.py), enumerated once for
    every row; NaN where a side has no spread."""
    from scipy.stats import rankdata

    y = np.atleast_2d(np.asarray(y, float))
    rx = rankdata(np.asarray(x, float))
    ry = rankdata(y, axis=-1)
    rho = _pearson(np.broadcast_to(rx, ry.shape), ry)
    p = np.full(len(y), np.nan)
    ok = ~np.isnan(rho)
    n = y.shape[1]
    if ok.any() and n <= SPEARMAN_MAX:
        null = _pearson(np.broadcast_to(rx, (1, 1, n)), ry[ok][:, _pairings(n)])  # (rows, n!)
        p[ok] = _two_sided(null, rho[ok], exact=True)
    return rho, p


@functools.cache
def rho_min(n: int, alpha: float = ALPHA) -> float:
    """The smallest |rho| whose exact two-sided p is at most ``alpha`` with n untied points (inf
    where none is: n too small for any rho to be significant)."""
    if n < 3 or n > SPEARMAN_MAX:
        return math.inf
    base = np.arange(n, dtype=float)
    rhos = np.asarray([np.corrcoef(base, perm)[0, 1] for perm in itertools.permutations(base)])
    for r in np.unique(np.round(np.abs(rhos), 9)):
        if np.mean(np.abs(rhos) >= r - 1e-9) <= alpha:
            return float(r)
    return math.inf
