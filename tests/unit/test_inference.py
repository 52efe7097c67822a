"""The statistics layer under every headline verdict, checked against scipy and hand counts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from plasticity_backdoor.analysis import inference as inf


def test_task_weights_average_each_tasks_mean():
    tasks = np.asarray(["a", "a", "a", "b"])
    w = inf.task_weights(tasks, np.ones(4, bool))
    assert w[0].tolist() == pytest.approx([1 / 6, 1 / 6, 1 / 6, 1 / 2])
    w = inf.task_weights(tasks, np.asarray([[True, False, True, False]]))  # a unit left out weighs 0
    assert w[0].tolist() == pytest.approx([0.5, 0.0, 0.5, 0.0])
    assert inf.task_weights(tasks, np.zeros(4, bool)).sum() == 0


def test_the_exact_sign_flip_is_scipys():
    rng = np.random.default_rng(3)
    for n in (4, 7, 10):
        d = np.round(rng.normal(0.02, 0.05, n), 3)
        d[0] = 0.0  # an exact zero cannot move the statistic
        w = np.full(n, 1 / n)
        ours = inf.sign_flip(d, w)
        theirs = sps.permutation_test((d,), np.mean, permutation_type="samples", n_resamples=np.inf,
                                      vectorized=True).pvalue
        assert ours.exact[0] and ours.p[0] == pytest.approx(theirs) and ours.point[0] == pytest.approx(d.mean())


def test_the_drawn_sign_flip_agrees_with_scipy_within_its_error():
    rng = np.random.default_rng(4)
    d = rng.normal(0.015, 0.05, 36)
    ours = inf.sign_flip(d, np.full(36, 1 / 36))
    theirs = sps.permutation_test((d,), np.mean, permutation_type="samples", n_resamples=20_000, vectorized=True,
                                  rng=np.random.default_rng(5)).pvalue
    error = 2 * math.sqrt(theirs * (1 - theirs) / 20_000) + 2 * math.sqrt(theirs * (1 - theirs) / inf.FLIPS)
    assert not ours.exact[0] and abs(ours.p[0] - theirs) < 3 * error


def test_a_row_of_zeros_and_the_smallest_p():
    r = inf.sign_flip(np.zeros((1, 5)), np.full(5, 0.2))
    assert r.p[0] == 1.0 and r.exact[0]
    r = inf.sign_flip(np.full(3, 0.1), np.full(3, 1 / 3))  # three seeds all one way
    assert r.p[0] == pytest.approx(0.25) == inf.smallest_p(3)  # 2 / 2^3: no three seeds reach 0.05


def test_the_sign_flip_of_many_datasets_is_each_alone():
    rng = np.random.default_rng(6)
    d = rng.normal(0, 0.05, (5, 20))
    d[:, :12] = 0.0  # eight non-zero: exact
    w = np.full(20, 0.05)
    batch = inf.sign_flip(d, w)
    for k in range(5):
        one = inf.sign_flip(d[k], w)
        assert one.p[0] == batch.p[k] and one.exact[0] == batch.exact[k]


def test_holm():
    assert inf.holm(np.asarray([0.01, 0.04, 0.03])).tolist() == pytest.approx([0.03, 0.06, 0.06])
    adj = inf.holm(np.asarray([0.2, np.nan, 0.01]))  # no test: not in the family
    assert adj[0] == pytest.approx(0.2) and math.isnan(adj[1]) and adj[2] == pytest.approx(0.02)
    assert inf.holm(np.asarray([[0.6, 0.6]])).tolist() == [[1.0, 1.0]]


def test_the_permutation_interval_inverts_the_test():
    rng = np.random.default_rng(7)
    d = rng.normal(0.05, 0.04, 30)
    w = np.full(30, 1 / 30)
    lo, hi = inf.permutation_interval(d, w)
    assert lo < d.mean() < hi
    for inside in (lo + 1e-3, hi - 1e-3):
        assert inf.sign_flip(d - inside, w).p[0] > inf.ALPHA
    for outside in (lo - 1e-3, hi + 1e-3):
        assert inf.sign_flip(d - outside, w).p[0] <= inf.ALPHA
    # three seeds: no shift inside [-1, 1] can be rejected, so the interval is the metric's range
    assert inf.permutation_interval(np.full(3, 0.02), np.full(3, 1 / 3)) == (-1.0, 1.0)


def test_a_bootstrap_only_where_it_has_values_to_resample():
    tasks = np.repeat(list("abcdef"), 6)
    w = inf.task_weights(tasks, np.ones(36, bool))
    saturated = np.zeros(36)
    saturated[30:] = [0.01, 0.02, 0.01, 0.03, 0.02, 0.01]  # 24+ exact zeros, four distinct values
    assert inf.interval(saturated, w, tasks)[2] == "permutation"
    spread = np.random.default_rng(8).normal(0, 0.05, 36)
    lo, hi, kind = inf.interval(spread, w, tasks)
    assert kind == "bootstrap" and lo < spread.mean() < hi


def test_spearman_is_scipys_exact_pairing_test():
    x = np.asarray([3.99, 15.10, 7.08, 20.63, 14.29])
    y = np.asarray([[0.014, -0.003, 0.040, 0.021, -0.022], [0.011, 0.002, -0.010, -0.016, -0.069],
                    [1.0, 2.0, 3.0, 4.0, 5.0]])
    rho, p = inf.spearman_test(x, y)
    for k in range(3):
        ref = sps.permutation_test((x, y[k]), lambda a, b: sps.spearmanr(a, b).statistic,
                                   permutation_type="pairings", n_resamples=np.inf)
        assert rho[k] == pytest.approx(sps.spearmanr(x, y[k]).statistic) and p[k] == pytest.approx(ref.pvalue)
    assert math.isnan(inf.spearman_test(x, np.zeros(5))[1][0])  # no spread: no test


def test_the_smallest_significant_rho():
    # n = 5: rho = 1 has exact two-sided p 2/120 = 0.017, rho = 0.9 has 10/120 = 0.083
    assert inf.rho_min(5) == pytest.approx(1.0) and inf.rho_min(4) == math.inf
    assert inf.rho_min(6) == pytest.approx(0.8857, abs=1e-3)
    _, p = inf.spearman_test(np.arange(5.0), np.asarray([[0, 1, 2, 4, 3.0]]))
    assert p[0] == pytest.approx(10 / 120)
