"""The SCC diagnosis (`pbd diagnose`): mean ranks with ties averaged on a hand-made store, the
paper's PD from its published vectors, every subset quickly, and bad input."""

import csv
import time

import numpy as np
import pytest

from plasticity_backdoor import cli
from plasticity_backdoor.analysis import scc

SETTINGS = scc.SETTINGS  # none, S&P, WC, SN, WD, LN, ReDo, SAM
# three attacked cases: (weight magnitude, effective rank, sharpness) finals per setting
CASES = [
    ([8, 7, 1, 3, 5, 2, 6, 4], [1, 2, 3, 4, 5, 6, 7, 8], [5, 5, 1, 2, 3, 4, 6, 7]),
    ([1, 2, 3, 4, 5, 6, 7, 8], [3, 3, 3, 3, 3, 3, 3, 3], [8, 7, 6, 5, 4, 3, 2, 1]),
    ([2, 2, 2, 2, 1, 1, 1, 1], [8, 7, 6, 5, 4, 3, 2, 1], [1, 1, 1, 1, 1, 1, 1, 1]),
]
# the same ranks by hand: smaller first for weight magnitude and sharpness, larger first for
# effective rank; tied values share the mean of the ranks they span
RANKS = [
    ([8, 7, 1, 3, 5, 2, 6, 4], [8, 7, 6, 5, 4, 3, 2, 1], [5.5, 5.5, 1, 2, 3, 4, 7, 8]),
    ([1, 2, 3, 4, 5, 6, 7, 8], [4.5] * 8, [8, 7, 6, 5, 4, 3, 2, 1]),
    ([6.5] * 4 + [2.5] * 4, [1, 2, 3, 4, 5, 6, 7, 8], [4.5] * 8),
]


def _runs(asr_of=lambda s, seed: 0.5) -> list[dict]:
    out = []
    for seed, (wm, er, sh) in enumerate(CASES):
        for k, s in enumerate(SETTINGS):
            out.append({"case_id": f"{s}-{seed}", "env": "CartPole-v1", "task": 0, "attack": "trojdrl",
                        "intervention": s, "threat": "scratch", "seed": seed, "asr": asr_of(s, seed), "btp": 0.9,
                        "weight_magnitude_final": wm[k], "effective_rank_final": er[k], "sharpness_final": sh[k]})
    return out


def test_hand_made_store_gives_hand_computed_mean_ranks():
    d = scc.diagnose(_runs(), scc.candidate_sets(), reps=200)
    want = np.mean(np.asarray(RANKS, float), axis=0)  # (3 pathologies, 8 settings)
    assert d["cases"] == 3
    for k, s in enumerate(SETTINGS):
        np.testing.assert_allclose(d["vectors"][s]["v"], want[:, k], atol=1e-12)
    sc = next(r for r in d["sets"] if r["set"] == "swiss_cheese")
    v = {s: want[:, k] for k, s in enumerate(SETTINGS)}
    assert sc["pd"] == pytest.approx(np.linalg.norm(v["weight_decay"] - v["layer_norm"]))
    assert sc["roles"] == ["Converter"] and not sc["has_connector"]
    plastic = next(r for r in d["sets"] if r["set"] == "plastic")
    assert plastic["has_connector"] and plastic["roles"] == ["Connector", "Converter", "Sweeper"]
    assert plastic["mean_pairwise"] == pytest.approx(plastic["pd"] / 3)


def test_deltas_and_correlation_use_matched_strata():
    # sets' runs with ASR rising with their PD: rho must be +1
    runs = _runs()
    d0 = scc.diagnose(runs, scc.candidate_sets(), reps=200)
    pds = {r["set"]: r["pd"] for r in d0["sets"]}
    order = sorted(pds, key=pds.get)
    for rank, name in enumerate(order):
        for seed in range(3):
            runs.append({"case_id": f"{name}-{seed}", "env": "CartPole-v1", "task": 0, "attack": "trojdrl",
                         "intervention": name, "threat": "scratch", "seed": seed, "asr": 0.5 + 0.05 * rank,
                         "btp": 0.9})
    d = scc.diagnose(runs, scc.candidate_sets(), reps=200, seed=3)
    by = {r["set"]: r for r in d["sets"]}
    assert by[order[-1]]["delta_asr"] == pytest.approx(0.05 * (len(order) - 1))
    assert by[order[0]]["n_runs"] == 3
    assert d["correlation"]["rho"] == pytest.approx(1.0)
    again = scc.diagnose(runs, scc.candidate_sets(), reps=200, seed=3)
    assert again["correlation"] == d["correlation"]  # deterministic for a fixed seed


def test_all_subsets_are_every_multi_member_set_and_fast():
    sets = scc.candidate_sets(all_subsets=True)
    assert len(sets) == 2 ** 7 - 1 - 7
    t = time.perf_counter()
    d = scc.diagnose(_runs(), sets)
    assert time.perf_counter() - t < 1.0
    assert all(r["pd"] is not None for r in d["sets"])


def test_paper_vectors_reproduce_the_papers_pd(capsys):
    assert cli.main(["diagnose", "--vectors", "paper", "--combination", "swiss_cheese", "--json"]) == 0
    import json

    d = json.loads(capsys.readouterr().out)
    row = d["sets"][0]
    assert round(row["pd"], 2) == 0.52 and row["paper_pd"] == 0.52
    stated = scc.paper_pds(__import__("plasticity_backdoor.analysis.report", fromlist=["x"]).paper_table(
        "pathological_diagnosis"))
    assert sorted(stated.values()) == [0.52, 9.43, 17.42, 18.64]  # every combination the paper diagnoses


def _write_csv(path, runs):
    cols = list(runs[0])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in runs:
            w.writerow([r.get(c, "") for c in cols])


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    p = tmp_path / "runs.csv"
    _write_csv(p, [r for r in _runs() if r["intervention"] != "sam"])
    assert cli.main(["diagnose", "--csv", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "sam" in err
    _write_csv(p, _runs())
    assert cli.main(["diagnose", "--csv", str(p), "--combination", "layer_norm+dropout"]) == 2
    assert "unknown intervention 'dropout'" in capsys.readouterr().err
    assert cli.main(["diagnose", "--csv", str(p), "--combination", "sam"]) == 2
    assert cli.main(["diagnose", "--csv", str(p)]) == 0
