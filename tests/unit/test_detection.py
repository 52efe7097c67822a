"""Detection statistics (AUROC with ties, TPR at 5% FPR, the stratified bootstrap), the monitor
features, the z-scored evaluation on a hand-made population, and `pbd detect`'s bad input."""

import numpy as np
import pytest

from plasticity_backdoor import cli
from plasticity_backdoor.analysis import detection as det


def test_auroc_of_the_textbook_case_and_ties_count_half():
    assert det.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert det.auroc([0.5, 0.5, 0.5, 0.5], [0, 1, 0, 1]) == pytest.approx(0.5)
    assert det.auroc([0.2, 0.5, 0.5, 0.9], [0, 0, 1, 1]) == pytest.approx((1 + 1 + 0.5 + 1) / 4)


def test_tpr_at_5pct_fpr_on_two_gaussians_with_d_prime_2():
    rng = np.random.default_rng(0)
    n = 5000
    s = np.concatenate([rng.normal(0, 1, n), rng.normal(2, 1, n)])
    y = np.concatenate([np.zeros(n), np.ones(n)])
    assert det.tpr_at_fpr(s, y) == pytest.approx(0.64, abs=0.03)  # Phi(2 - 1.645) = 0.639
    t = det.threshold_at(s[:n])
    assert np.mean(s[:n] > t) <= 0.05


def test_bootstrap_is_deterministic_for_a_fixed_seed_and_brackets_the_point():
    rng = np.random.default_rng(1)
    s = np.concatenate([rng.normal(0, 1, 60), rng.normal(1, 1, 60)])
    y = np.r_[np.zeros(60), np.ones(60)]
    env = np.tile(["a", "b"], 60)
    a = det.bootstrap_auroc(s, y, env, reps=500, seed=7)
    assert a == det.bootstrap_auroc(s, y, env, reps=500, seed=7)
    assert a != det.bootstrap_auroc(s, y, env, reps=500, seed=8)
    assert a[0] < det.auroc(s, y) < a[1]


def test_series_features_on_log_sharpness():
    f = det.series_features({"sharpness": [1.0, -100.0, 10.0, None], "weight_magnitude": [1.0, 3.0, 2.0],
                             "effective_rank": []}, post=True)
    assert f["sharpness:range"] == pytest.approx(2.0) and f["sharpness:max"] == pytest.approx(2.0)
    assert f["sharpness:final"] == pytest.approx(1.0) and f["sharpness:jump"] == pytest.approx(2.0)
    assert f["sharpness:delta"] == pytest.approx(1.0)
    assert f["weight_magnitude:jump"] == pytest.approx(2.0)
    assert np.isnan(f["effective_rank:range"])


def _population(shift: float, n_seeds: int = 10):
    """Two envs whose clean feature scales differ 1000x; attacked runs sit ``shift`` clean SDs up."""
    rng = np.random.default_rng(0)
    runs, feats = [], {}
    for env, scale in (("CartPole-v1", 1.0), ("Acrobot-v1", 1000.0)):
        for attack in ("none", "trojdrl"):
            for seed in range(n_seeds):
                cid = f"{env}-{attack}"
                runs.append({"case_id": cid, "seed": seed, "env": env, "attack": attack, "intervention": "none",
                             "threat": "scratch", "total_timesteps": 100, "asr": 0.9 if attack != "none" else 0.0})
                x = scale * (10 + rng.normal() + (shift if attack != "none" else 0.0))
                feats[(cid, seed)] = {"f": x}
    return runs, feats


def test_z_scores_remove_the_scale_and_separate_a_shifted_class():
    runs, feats = _population(shift=3.0)
    rows, why = det.population(runs, feats)
    assert why is None and len(rows) == 40
    cells = det.evaluate(rows, "monitor", reps=200)
    c = next(c for c in cells if c["statistic"] == "f z" and c["subset"] == "all" and c["positives"] == "all")
    assert c["n_pos"] == 10 and c["n_neg"] == 10  # the test split: seeds 5..9 of each env and class
    assert c["auroc"] > 0.9
    loo = [c for c in cells if c["statistic"] == "f z" and c["subset"].startswith("leave-out=")
           and c["positives"] == "all"]
    assert len(loo) == 2 and all(c["tpr5"] is not None for c in loo)
    per = {c["subset"]: c for c in cells if c["statistic"] == "f z" and c["positives"] == "all"}
    envs = sorted(s for s in per if s.startswith("env="))
    assert len(envs) == 2 and sum(per[s]["n_pos"] for s in envs) == c["n_pos"]
    crossed = [s for s in per if s.startswith("intervention=") and ",threat=" in s]
    assert crossed and sum(per[s]["n_neg"] for s in crossed) == c["n_neg"]
    null = det.evaluate(det.population(*_population(shift=0.0))[0], "monitor", reps=200)
    c0 = next(c for c in null if c["statistic"] == "f z" and c["subset"] == "all" and c["positives"] == "all")
    assert c0["lo"] < 0.5 < c0["hi"] or abs(c0["auroc"] - 0.5) < 0.3


def test_population_says_what_is_missing():
    runs, feats = _population(shift=1.0)
    only_attacked = [r for r in runs if r["attack"] != "none"]
    rows, why = det.population(only_attacked, feats)
    assert rows == [] and "both attacked and clean" in why


def test_detect_bad_input_exits_2(tmp_path, capsys):
    assert cli.main(["detect", "--db", str(tmp_path / "nope.sqlite")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "notazoo").mkdir()
    (tmp_path / "notazoo" / "x.txt").write_text("x")
    from plasticity_backdoor.study.store import Store

    Store(str(tmp_path / "s.sqlite")).close()
    assert cli.main(["detect", "--db", str(tmp_path / "s.sqlite"), "--agents", str(tmp_path / "notazoo")]) == 2
    assert "not a zoo" in capsys.readouterr().err
    assert cli.main(["detect", "--db", str(tmp_path / "s.sqlite")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "attacked" in err


def test_the_published_features_csv_recomputes_the_same_cells(tmp_path):
    runs, feats = _population(shift=2.0)
    rows, _ = det.population(runs, feats)
    rows = [{**r, "seed": float(r["seed"])} if i % 2 else r for i, r in enumerate(rows)]  # a store's are floats
    path = str(tmp_path / "features.csv")
    det.write_features(path, {"monitor": rows})
    back = det.read_features(path)
    a = det.evaluate(rows, "monitor", reps=100)
    b = det.evaluate(back["monitor"], "monitor", reps=100)
    assert a == b
