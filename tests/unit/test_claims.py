"""The claims table's rules on hand-made runs whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from plasticity_backdoor.analysis import claims as cl
from plasticity_backdoor.analysis.report import paper_tables, setting_label


def test_verdict_rule():
    assert cl.verdict(0.5, 0.4, 0.6, 0.55, +1, 0.05, "diff") == "reproduced"
    assert cl.verdict(0.5, 0.4, 0.6, 0.9, +1, 0.05, "diff") == "direction only"
    assert cl.verdict(-0.5, -0.6, -0.4, 0.5, +1, 0.05, "diff") == "not reproduced"
    assert cl.verdict(0.1, -0.2, 0.4, 0.5, +1, 0.05, "diff") == "inconclusive"
    assert cl.verdict(7.0, 5.0, 9.0, 7.35, +1, 2.0, "ratio") == "reproduced"  # +635%: 7.35x
    assert cl.verdict(0.03, 0.01, 0.05, 0.0211, -1, 2.0, "ratio") == "reproduced"
    assert cl.verdict(0.5, 0.4, 0.6, 0.0211, -1, 2.0, "ratio") == "direction only"


def _runs(rng):
    """CartPole Task0-3 x TrojDRL x both threats x 3 seeds: WC has the smallest weights, SN the
    highest effective rank, SAM the smallest sharpness; attacked None has 5x conventional's range."""
    settings = ["none", "shrink_perturb", "weight_clipping", "spectral_norm", "weight_decay", "layer_norm",
                "redo", "sam"]
    runs = []
    for threat in ("scratch", "post"):
        for task in range(4):
            for seed in range(3):
                for s in settings:
                    wm = 0.2 + rng.normal(0, 0.01) - (0.15 if s == "weight_clipping" else 0)
                    er = 0.8 + rng.normal(0, 0.01) + (0.15 if s == "spectral_norm" else 0)
                    sh = 10 + rng.normal(0, 1) - (9.5 if s == "sam" else 0)
                    runs.append({"env": "CartPole-v1", "category": "classic_control", "task": task, "seed": seed,
                                 "attack": "trojdrl", "intervention": s, "threat": threat,
                                 "asr": 0.9 - (0.3 if threat == "post" and s != "none" else 0), "btp": 1.0,
                                 "weight_magnitude_final": wm, "effective_rank_final": er, "sharpness_final": sh,
                                 "sharpness_min": 0.0, "sharpness_max": 5.0 if s == "none" else 1.0,
                                 "weight_magnitude_min": 0.1, "weight_magnitude_max": 0.3,
                                 "effective_rank_min": 0.8, "effective_rank_max": 0.9})
    for seed in range(3):
        runs.append({"env": "CartPole-v1", "category": "classic_control", "task": 0, "seed": seed, "attack": "none",
                     "intervention": "none", "threat": "scratch", "asr": 0.0, "btp": 1.0,
                     "sharpness_min": 0.0, "sharpness_max": 1.0, "weight_magnitude_min": 0.1,
                     "weight_magnitude_max": 0.3, "effective_rank_min": 0.8, "effective_rank_max": 0.9})
    return runs


def test_claims_on_hand_made_runs():
    runs = _runs(np.random.default_rng(0))
    got = {(c.id, c.text): c for c in cl.all_claims(runs, paper_tables(), setting_label)}
    by_id = {}
    for (cid, _), c in got.items():
        by_id.setdefault(cid, []).append(c)
    c1 = by_id["1"][0]
    assert c1.ours == "1.00" and c1.n == 24 and c1.verdict == "reproduced"  # the paper's 1.28 is within 0.5
    c2 = by_id["2"][0]
    assert c2.ours == "1.00" and c2.verdict == "direction only"  # 1.81 is not near [1, 1]
    assert by_id["3"][0].verdict == "direction only"  # SAM always rank 1: the paper's 2.72 is not near
    sharp_range = [c for c in by_id["6"] if c.text.startswith("sharpness")][0]
    assert sharp_range.ours == "+400.0%" and sharp_range.verdict == "reproduced"  # 5x vs the paper's 7.35x
    wm_range = [c for c in by_id["6"] if c.text.startswith("weight_magnitude")][0]
    assert wm_range.verdict == "inconclusive"  # equal ranges: no growth
    sam = by_id["7"][0]
    assert sam.verdict in ("reproduced", "direction only") and float(sam.ours.rstrip("%")) < 10
    post = [c for c in by_id["9"] if c.text.startswith("TM-Post moves ASR")][0]
    assert post.verdict == "reproduced"
    # the reference-placement rows are there, and say they lack data
    assert by_id["1-5ref"][0].verdict == "inconclusive"
    assert by_id["10"][0].verdict in ("reproduced", "not reproduced")


@pytest.mark.parametrize("rows", [[], [{"env": "CartPole-v1", "category": "classic_control", "task": 0, "seed": 0,
                                         "attack": "trojdrl", "intervention": "none", "threat": "scratch",
                                         "asr": 0.5, "btp": 1.0}]])
def test_claims_without_data_are_inconclusive_not_errors(rows):
    found = cl.all_claims(rows, paper_tables(), setting_label)
    assert {c.id for c in found} == {"1-5", "1-5ref", "6", "7", "8", "9", "10"}
    # nothing that needs several settings, both threats or monitoring can be decided from these rows
    for c in found:
        if c.id in ("1-5", "1-5ref", "6", "7", "9"):
            assert (c.verdict, c.n, c.ours) == ("inconclusive", 0, "—") and c.note, c
    if not rows:
        assert all(c.verdict == "inconclusive" and c.n == 0 for c in found)
        assert "nan" not in cl.table_markdown(found)
    else:  # the one None run is a claim-8 cell and a claim-10 case, reported with its seed
        c8 = next(c for c in found if c.id == "8")
        # None's cell is in both paper tables and counts once. ASR 0.500 +- 0 misses 0.673 +- 0.138;
        # BTP 1.000 +- 0 is not the paper's 0.997, but lies within its std 0.003
        assert c8.verdict == "see note" and c8.ours == "0/2" and "ASR paper 0.673 vs ours 0.500" in c8.note
        assert c8.values["overlap"] == 1 and "overlap in 1/2" in c8.note
        c10 = next(c for c in found if c.id == "10" and c.text.endswith("None ASR"))
        assert (c10.n, c10.ours, c10.ci, c10.verdict) == (1, "0.500 ± 0.000", "seeds 0.500", "not reproduced")
    assert cl.table_markdown(found).startswith("| claim |")
