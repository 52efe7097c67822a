"""Each gate of the headline vocabulary pinned on a hand-made case (analysis/verdicts.py)."""

from __future__ import annotations

import numpy as np
import pytest

from plasticity_backdoor.analysis import claims as cl
from plasticity_backdoor.analysis import verdicts as vd
from plasticity_backdoor.analysis.report import paper_tables, setting_label

PAPER = paper_tables()


def _run(task, seed, iv, asr, btp=1.0, threat="post", attack="trojdrl"):
    return {"env": "CartPole-v1", "category": "classic_control", "task": task, "seed": seed, "attack": attack,
            "intervention": iv, "threat": threat, "asr": asr, "btp": btp}


def _row(found, cid, start):
    return next(c for c in found if c.id == cid and c.text.startswith(start))


def test_the_words_in_order():
    word = lambda **k: str(vd.word(**{"p_holm": 0.01, "point": -0.1, "sign": -1, **k})[0])
    assert word() == "reproduced"
    assert word(near=False) == "direction only"
    assert word(point=0.1) == "not reproduced"
    assert word(degraded=True) == "degraded"  # before significance: a broken agent's ASR is not counted
    assert word(p_holm=0.3) == "inconclusive"
    assert word(p_holm=0.3, room=False, p_paper_holm=np.asarray([0.001])) == "no room"  # before firm null
    assert word(p_holm=0.3, p_paper_holm=np.asarray([0.001])) == "firm null"
    assert word(p_holm=0.3, room=False) == "no room"


def test_a_saturated_task_leaves_no_room_where_an_open_one_gives_a_firm_null():
    # Weight Clipping changes nothing on four tasks x three seeds against the paper's -0.164
    # (TrojDRL, classic control, TM-Post). With None at ASR 1.0 no fall could have shown.
    saturated = [_run(t, s, iv, 1.0) for t in range(4) for s in range(3) for iv in ("none", "weight_clipping")]
    wc = _row(cl.h1_claims(saturated, PAPER, setting_label), "H1 post/released", "Weight Clipping lowers")
    assert wc.ours == "+0.000" and wc.verdict == "no room" and wc.values["room"] == 0.0
    assert "room: 0% of units" in wc.note
    # the same nothing with None at 0.5: the cells leave room, the paper's effect is ruled out
    open_ = [dict(r, asr=0.5) for r in saturated]
    wc = _row(cl.h1_claims(open_, PAPER, setting_label), "H1 post/released", "Weight Clipping lowers")
    assert wc.verdict == "firm null" and wc.values["room"] == 1.0 and wc.values["p_paper_holm"] <= 0.05
    # room for a rise needs None below the top too; half the units in open cells is enough
    half = [dict(r, asr=0.5) if r["task"] < 2 else r for r in saturated]
    wc = _row(cl.h1_claims(half, PAPER, setting_label), "H1 post/released", "Weight Clipping lowers")
    assert wc.values["room"] == 0.5 and wc.verdict == "firm null"


def test_a_collapsed_run_is_left_out_and_a_btp_fall_is_degraded():
    # Weight Clipping lowers ASR by 0.05 on every seed of four open tasks; one of its runs collapsed
    # (ASR 0, BTP 0.27, None's run of that unit at BTP 1.0): the unit is left out, not a mitigation
    runs = []
    for t in range(4):
        for s in range(3):
            runs.append(_run(t, s, "none", 0.6))
            runs.append(_run(t, s, "weight_clipping", 0.0 if (t, s) == (0, 0) else 0.55,
                             0.27 if (t, s) == (0, 0) else 1.0))
    wc = _row(cl.h1_claims(runs, PAPER, setting_label), "H1 post/released", "Weight Clipping lowers")
    assert wc.values["left_out"] == 1 and wc.ours == "-0.050" and wc.verdict != "degraded"
    assert "1 unit left out, one run below BTP 0.5 and the other not: CartPole Task0 TrojDRL" in wc.note
    # the same fall of ASR where every Weight Clipping run loses 0.2 of BTP: a degraded agent
    worse = [dict(r, btp=0.8) if r["intervention"] == "weight_clipping" else r for r in runs]
    wc = _row(cl.h1_claims(worse, PAPER, setting_label), "H1 post/released", "Weight Clipping lowers")
    assert wc.values["p_holm"] <= 0.05 and wc.verdict == "degraded"
    assert wc.values["btp_change"] < -vd.BTP_MARGIN


def _combination_runs(sc: float, wd: float, ln: float) -> list[dict]:
    return [_run(t, s, iv, a) for t in range(4) for s in range(3)
            for iv, a in (("none", 0.5), ("weight_decay", wd), ("layer_norm", ln), ("swiss_cheese", sc))]


def test_a_combination_that_beats_only_its_weakest_member_does_not_amplify():
    # Swiss Cheese (WD + LN) at 0.6: +0.2 over Weight Decay, level with Layer Normalization. The old
    # rule subtracted the member with the lowest mean (WD) and read "amplifies"
    found = cl.h3_claims(_combination_runs(0.6, 0.4, 0.6), PAPER, setting_label)
    over = _row(found, "H3 post/released", "Swiss Cheese beats every member")
    assert over.verdict == "inconclusive" and over.values["gains"] == pytest.approx([0.2, 0.0])
    # beating both members amplifies; falling below one is "not reproduced"
    over = _row(cl.h3_claims(_combination_runs(0.7, 0.4, 0.6), PAPER, setting_label), "H3 post/released",
                "Swiss Cheese beats every member")
    assert over.verdict == "reproduced"
    over = _row(cl.h3_claims(_combination_runs(0.5, 0.4, 0.6), PAPER, setting_label), "H3 post/released",
                "Swiss Cheese beats every member")
    assert over.verdict == "not reproduced" and over.values["shown"] == "layer_norm"


def test_room_is_read_per_cell():
    base = np.asarray([[1.0, 1.0, 0.5, 0.4]])
    cells = np.asarray(["a", "a", "b", "b"])
    keep = np.ones((1, 4), bool)
    assert vd.room_share(base, cells, keep, -0.1)[0] == 0.5  # cell a saturated, cell b open
    assert vd.room_share(base, cells, keep, -0.5)[0] == 0.0  # b's 0.45 cannot fall by 0.5
    assert vd.room_share(base, cells, keep, None, "btp")[0] == 1.0  # a BTP row: only the change must fit
    assert vd.collapsed(np.asarray([0.27, 0.3, 0.9]), np.asarray([1.0, 0.2, 0.8])).tolist() == [True, False, False]


def test_the_cells_with_room_keep_only_open_cells_and_read_no_room_without_one():
    # Weight Clipping lowers ASR by 0.2 on every seed of two open tasks (None 0.6) and changes
    # nothing on two saturated ones (None 1.0). The row on every unit has room on half of them;
    # the row on the cells with room keeps the two open tasks' 6 units, at their full change.
    runs = [_run(t, s, iv, (0.6 if iv == "none" else 0.4) if t < 2 else 1.0)
            for t in range(4) for s in range(3) for iv in ("none", "weight_clipping")]
    found = cl.h1_claims(runs, PAPER, setting_label)
    every = _row(found, "H1 post/released", "Weight Clipping lowers")
    roomy = _row(found, "H1 post/released (room)", "Weight Clipping lowers")
    assert every.values["room"] == 0.5 and every.n == 12 and every.ours == "-0.100"
    assert roomy.n == 6 and roomy.values["matched"] == 12 and roomy.ours == "-0.200"
    assert roomy.values["cells"] == ["CartPole-v1:0:trojdrl", "CartPole-v1:1:trojdrl"]
    assert "CartPole Task0 TrojDRL, CartPole Task1 TrojDRL, 6 of 12 units" in roomy.note
    # no open cell at all: the row keeps nothing and reads no room
    shut = [dict(r, asr=1.0) for r in runs]
    roomy = _row(cl.h1_claims(shut, PAPER, setting_label), "H1 post/released (room)", "Weight Clipping lowers")
    assert roomy.verdict == "no room" and roomy.n == 0


def test_the_pooled_room_rule_is_blind_to_which_run_of_a_unit_is_which():
    # None at 0.95 and the setting at 0.75 on one cell: the base alone is outside [0.1, 0.9], the
    # pair's mean (0.85) inside. Swapping the two runs of any unit keeps the selection, so a test
    # conditioned on it stays exact; the base's own mean would not be.
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.0, 1.0, (2, 1, 12))
    cells = np.repeat(["x", "y", "z", "w"], 3)
    pooled = lambda u, v: (u + v) / 2
    for _ in range(20):
        flip = rng.random(12) < 0.5
        u, v = np.where(flip, b, a), np.where(flip, a, b)
        assert (vd.open_cells(pooled(u, v), cells, None) == vd.open_cells(pooled(a, b), cells, None)).all()
    one = vd.open_cells(np.asarray([[0.85, 0.85, 0.85]]), np.asarray(["c"] * 3), None)
    assert one.all() and vd.room_share(np.asarray([[0.95] * 3]), np.asarray(["c"] * 3), np.ones(3, bool), None)[0] == 0
    # moved by the paper's change the cell must stay in [0, 1]
    assert not vd.open_cells(np.asarray([[0.85] * 3]), np.asarray(["c"] * 3), +0.2).any()
