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
    assert roomy.paper == every.paper == "-0.164"  # the paper's TrojDRL classic-control change, its kept cells'
    # with SleeperNets on the open tasks instead, the paper's figure follows the kept cells (-0.009)
    sn = [dict(r, attack="sleepernets") if r["task"] < 2 else r for r in runs]
    other = _row(cl.h1_claims(sn, PAPER, setting_label), "H1 post/released (room)", "Weight Clipping lowers")
    assert other.paper == "-0.009" and other.n == 6
    assert roomy.values["cells"] == ["CartPole-v1:0:trojdrl", "CartPole-v1:1:trojdrl"]
    assert "CartPole Task0 TrojDRL, CartPole Task1 TrojDRL, 6 of 12 units" in roomy.note
    # no open cell at all: the row keeps nothing and reads no room
    shut = [dict(r, asr=1.0) for r in runs]
    roomy = _row(cl.h1_claims(shut, PAPER, setting_label), "H1 post/released (room)", "Weight Clipping lowers")
    assert roomy.verdict == "no room" and roomy.n == 0


def test_the_pooled_room_rule_is_blind_to_which_run_of_a_unit_is_which():
    # the rows' own selection (hypotheses._within over matched.pooled) on a grid whose units' runs
    # trade places at random: the same units are kept in every dataset, for a pair and for a
    # combination with its members; the base's own room would not be
    from plasticity_backdoor.analysis import hypotheses, matched

    rng = np.random.default_rng(0)
    settings = ["none", "sam", "ssw", "shrink_perturb", "weight_decay"]
    keys = [("CartPole-v1", t, "trojdrl", s) for t in range(4) for s in range(3)]
    level = np.repeat([0.05, 0.5, 0.93, 0.97], 3)[:, None]  # two cells at the edges, one open, one saturated
    asr = np.clip(level + rng.normal(0, 0.06, (12, len(settings))), 0, 1)[None]
    g = matched.Grid(keys, settings, asr, np.ones_like(asr), np.asarray(["classic_control"] * 12))
    idx = np.arange(12)
    for cols in (("sam", "none"), ("ssw", "shrink_perturb", "weight_decay")):
        halves = ([settings.index(cols[0])], [settings.index(cols[1])])
        mixed = matched.swapped(g, halves, 200, seed=1)
        kept = hypotheses._within(mixed, cols, idx, 0.1)
        assert (kept == kept[:1]).all() and kept[0].any() and not kept[0].all()
    base = matched.swapped(g, ([1], [0]), 200, seed=1).asr[:, :, 0]
    shares = vd.room_share(base, g.cells, np.ones(base.shape, bool), None)
    assert len(np.unique(shares)) > 1  # by the base alone, which units count depends on the swap
    # the pooled fit: two settings 0.2 apart around a cell mean of 0.85 fit, 0.4 apart do not
    one = lambda m, d: vd.open_cells(np.asarray([[m] * 3]), np.asarray(["c"] * 3), d).all()
    assert one(0.85, None) and one(0.85, 0.2) and one(0.85, -0.2) and not one(0.85, 0.4)
    assert not one(0.95, None) and not one(0.05, None)
