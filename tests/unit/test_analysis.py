"""Statistics, ranking and the diagnosis on hand-made numbers; the paper's values in the tables."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import scipy.stats

from plasticity_backdoor.analysis import ranking, report, stats


@pytest.mark.parametrize("n", [4, 5, 7, 12])
def test_iqm_is_the_25_percent_trimmed_mean(n):
    x = np.random.default_rng(n).normal(size=(3, n))
    assert np.allclose(stats.iqm(x), scipy.stats.trim_mean(x, 0.25, axis=1))


def test_stratified_bootstrap_resamples_within_tasks():
    scores = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])  # each task's runs agree: no spread at all
    point, lo, hi = stats.stratified_bootstrap_ci(scores, stat=lambda x, axis=None: np.mean(x, axis=axis))
    assert point == lo == hi == 0.5
    noisy = np.random.default_rng(0).normal(size=(6, 5))
    p, lo, hi = stats.stratified_bootstrap_ci(noisy)
    assert lo < p < hi and stats.stratified_bootstrap_ci(noisy) == (p, lo, hi)
    assert np.isnan(stats.stratified_bootstrap_ci(np.full((2, 2), np.nan))[0])


def test_ranks_and_ties():
    r = ranking.ranks(np.array([[0.3, 0.1, 0.2, 0.1]]), smaller_first=True)
    assert r.tolist() == [[4.0, 1.5, 3.0, 1.5]]
    assert ranking.ranks(np.array([[0.3, 0.1, 0.2]]), smaller_first=False).tolist() == [[1.0, 3.0, 2.0]]


def test_vectors_and_pd_reproduce_the_papers_swiss_cheese():
    v = {"weight_decay": np.array([6.02, 3.15, 5.09]), "layer_norm": np.array([5.68, 3.23, 4.70])}
    assert ranking.pathological_distance(v, ["weight_decay", "layer_norm"]) == pytest.approx(0.52, abs=0.005)
    finals = {"weight_magnitude": np.array([[0.2, 0.1], [0.3, 0.1]]),
              "effective_rank": np.array([[0.9, 0.8], [0.7, 0.8]]),
              "sharpness": np.array([[1.0, 2.0], [np.nan, 1.0]])}
    vec = ranking.pathological_vectors(finals, ["a", "b"])
    assert vec["b"].tolist() == [1.0, 1.5, 2.0]  # the NaN case is left out of sharpness only


def test_paper_column_matches_the_papers_csv():
    t = report.effect_tables([], "scratch", "interventions")
    rows = {(r[0], r[1], r[2]): r for r in t.rows}
    with open(report.resources.files("plasticity_backdoor.data").joinpath("paper/interventions_tm_scratch.csv")) as f:
        for p in csv.DictReader(f):
            if p["attack"] == "Average":
                continue
            row = rows[(p["intervention"], p["attack"], p["category"])]
            assert row[5] == f"{float(p['asr_mean']):.3f} ± {float(p['asr_std']):.3f}"
            assert row[7] == f"{float(p['btp_mean']):.3f} ± {float(p['btp_std']):.3f}"
    assert "No runs" in t.note


def test_the_report_says_how_sharpness_was_measured(tmp_path):
    import json

    from plasticity_backdoor.analysis.report import monitor_settings
    from plasticity_backdoor.study.store import Store

    store = Store(str(tmp_path / "s.sqlite"))
    assert monitor_settings(store) is None
    new = {"wrt": "params", "states": 64, "tau": 0.2, "trigger_index": 0, "iters": 20, "sharpness_states": 256,
           "sharpness_tol": 0.0}
    old = {"wrt": "params", "states": 64, "tau": 0.2, "trigger_index": 0}
    with store.db:
        for i, v in enumerate((new, new, old)):
            store.db.execute("INSERT INTO artifacts VALUES (?, ?, ?, ?)", ("c", i, "pathology_settings", json.dumps(v)))
    line = monitor_settings(store)
    assert "2 runs with sharpness on 256 states (the whole minibatch), 20 power iterations" in line
    assert "1 runs stored before the whole-minibatch default" in line


def test_significance_marks_a_change_against_none_in_matched_runs():
    from plasticity_backdoor.analysis.report import significance

    base = {("CartPole-v1", t, "trojdrl", s): {"asr": 0.5} for t in range(3) for s in range(3)}
    up = [{"env": "CartPole-v1", "task": t, "attack": "trojdrl", "seed": s, "asr": 0.8 + 0.01 * s}
          for t in range(3) for s in range(3)]
    mixed = [{**r, "asr": 0.5 + (0.1 if r["seed"] == 0 else -0.1)} for r in up]
    assert significance(up, base, "asr") == " ▲"
    assert significance([{**r, "asr": 0.2} for r in up], base, "asr") == " ▼"
    assert significance(mixed, base, "asr") == ""
    assert significance(up[:2], base, "asr") == ""  # too few matched runs


def test_a_long_cell_folds_in_the_html_and_stays_whole_elsewhere():
    misses = "; ".join(f"cell {i} paper 0.9{i} vs ours 1.000±0.000" for i in range(20))
    t = report.Table("claims", "Claims", ["claim", "note"], [["8", misses], ["9", "short"]])
    page = t.html()
    assert page.count("<details>") == 1 and "<summary>cell 0 paper 0.90" in page
    assert "cell 19 paper" in page and "<td>short</td>" in page  # nothing dropped, short cells plain
    assert misses in t.markdown() and misses in t.csv()
