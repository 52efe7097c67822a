"""The claims table's rules on hand-made runs whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plasticity_backdoor.analysis import claims as cl
from plasticity_backdoor.analysis import stats
from plasticity_backdoor.analysis.report import paper_tables, setting_label

SET8 = cl.SETTINGS  # none, S&P, WC, SN, WD, LN, ReDo, SAM
CAT = {"CartPole-v1": "classic_control", "Acrobot-v1": "classic_control", "LunarLander-v3": "physics_control"}
PAPER = paper_tables()
RELEASED = [{"env": "CartPole-v1", "task": 0.0, "attack": "trojdrl", "intervention": "none", "threat": "scratch",
             "setting": "TrojDRL, None", "seed": 1.0, "steps": 1e6, "asr": 0.972, "btp": 1.0, "command": "…",
             "commit": "0" * 40},
            {"env": "Acrobot-v1", "task": 4.0, "attack": "trojdrl", "intervention": "none", "threat": "scratch",
             "setting": "TrojDRL, None", "seed": 1.0, "steps": 1e6, "asr": 0.379, "btp": 1.0, "command": "…",
             "commit": "0" * 40}]


def _run(env="CartPole-v1", task=0, seed=0, attack="trojdrl", iv="none", threat="scratch", asr=0.5, btp=1.0,
         **extra) -> dict:
    return {"env": env, "category": CAT[env], "task": task, "seed": seed, "attack": attack, "intervention": iv,
            "threat": threat, "asr": asr, "btp": btp, **extra}


def _six_tasks():
    """(env, task) of six tasks: CartPole Task0-3, Acrobot Task4-5."""
    return [("CartPole-v1", t) for t in range(4)] + [("Acrobot-v1", 4), ("Acrobot-v1", 5)]


def _ranked(wm, er, sh, cases=4, ref=False) -> list[dict]:
    """Attacked cases whose eight settings rank as given on each pathology (rank 1: smallest weight
    magnitude, largest effective rank, smallest sharpness); a list of lists gives each case its own
    ranks, cycled. ``ref`` adds LN / SN at the reference placement with LN's / SN's values."""
    per = lambda x, k: x[k % len(x)] if isinstance(x[0], list) else x
    out = []
    for k in range(cases):
        for s, a, b, c in zip(SET8, per(wm, k), per(er, k), per(sh, k), strict=True):
            vals = {"weight_magnitude_final": float(a), "effective_rank_final": float(9 - b),
                    "sharpness_final": float(c)}
            out.append(_run(task=k, iv=s, **vals))
            if ref and s in cl.SWAP_REFERENCE:
                out.append(_run(task=k, iv=cl.SWAP_REFERENCE[s], **vals))
    return out


def _by(found, cid, start=""):
    return [c for c in found if c.id == cid and c.text.startswith(start)]


# -- the shared rule ---------------------------------------------------------------------------------
def test_verdict_rule():
    assert cl.verdict(0.5, 0.4, 0.6, 0.55, +1, 0.05, "diff") == "reproduced"
    assert cl.verdict(0.5, 0.4, 0.6, 0.9, +1, 0.05, "diff") == "direction only"
    assert cl.verdict(-0.5, -0.6, -0.4, 0.5, +1, 0.05, "diff") == "not reproduced"
    assert cl.verdict(0.1, -0.2, 0.4, 0.42, +1, 0.05, "diff") == "inconclusive"
    assert cl.verdict(7.0, 5.0, 9.0, 7.35, +1, 2.0, "ratio") == "reproduced"  # +635%: 7.35x
    assert cl.verdict(0.03, 0.01, 0.05, 0.0211, -1, 2.0, "ratio") == "reproduced"
    assert cl.verdict(0.5, 0.4, 0.6, 0.0211, -1, 2.0, "ratio") == "direction only"
    assert cl.verdict(0.1, 0.05, 0.2, None, +1, 0.05, "diff") == "reproduced"  # no paper figure: the sign decides


def test_firm_null_when_the_ci_covers_no_effect_and_excludes_the_papers():
    assert cl.verdict(0.1, -0.2, 0.4, 0.5, +1, 0.05, "diff") == "firm null"  # was "inconclusive"
    # Weight Clipping under TM-Post: our Δ CI [-0.006, +0.012] against the paper's -0.164 (was "inconclusive")
    assert cl.verdict(0.003, -0.006, 0.012, -0.164, -1, 0.05, "diff") == "firm null"
    # the paper's effect within NEAR of the CI: the runs cannot tell
    assert cl.verdict(0.0, -0.03, 0.03, -0.06, -1, 0.05, "diff") == "inconclusive"
    # ratios: "no effect" is 1
    assert cl.verdict(0.95, 0.8, 1.1, 0.0211, -1, 2.0, "ratio") == "firm null"
    assert cl.verdict(1.2, 0.9, 1.5, 1.9, +1, 2.0, "ratio") == "inconclusive"
    # on runs: TrojDRL TM-Post runs where Weight Clipping changes nothing
    runs = [_run(task=t, seed=s, iv=iv, threat="post", asr=0.8 + 0.01 * s, btp=1.0)
            for t in range(4) for s in range(3) for iv in ("none", "weight_clipping")]
    wc = _by(cl.threat_claim(runs, PAPER, setting_label), "9", "TM-Post weight_clipping lowers ASR")[0]
    assert wc.ci.startswith("Δ [+0.000, +0.000]") and wc.verdict == "firm null"


def test_one_nearness_rule_for_rankings_and_vectors():
    assert cl.is_near(3.7, 4.0, 5.0, 0.5) and not cl.is_near(3.4, 4.0, 5.0, 0.5)
    assert cl.is_near(0.02, 0.03, 0.05, 2.0, ratio=True) and not cl.is_near(0.01, 0.03, 0.05, 2.0, ratio=True)
    # S&P's weight-magnitude rank swings 1 / 8 (a CI wider than 2), its effective-rank rank is 8 in
    # every case: the paper's 4.06 is not near [8, 8], so the vector is not reproduced (the old rule
    # called any vector with a wide component "inconclusive")
    wm = [[2, 1, 3, 4, 5, 6, 7, 8], [1, 8, 2, 3, 4, 5, 6, 7]]
    er = [1, 8, 2, 3, 4, 5, 6, 7]
    found = cl.ranking_claims(_ranked(wm, er, list(range(1, 9))))
    sp = _by(found, "4", "v(shrink_perturb)")[0]
    lo, hi = sp.values["ci"][0][0], sp.values["ci"][1][0]
    assert hi - lo > 2 and sp.verdict == "not reproduced"


# -- claim 1, 2b ---------------------------------------------------------------------------------------
def test_claim1_needs_weight_clipping_the_sole_intervention_below_none():
    er, sh = [1, 2, 3, 4, 5, 6, 7, 8], [8, 7, 6, 5, 4, 3, 2, 1]
    # None has the largest weights: WC ranks lowest (the old rule's "reproduced"), but every other
    # intervention ranks below None too, so WC is not the sole one
    c = _by(cl.ranking_claims(_ranked([8, 7, 1, 2, 3, 4, 5, 6], er, sh)), "1")[0]
    assert c.ours == "1.00" and c.verdict == "not reproduced" and "others above 0: shrink_perturb" in c.note
    # None second: only WC ranks below it
    c = _by(cl.ranking_claims(_ranked([2, 3, 1, 4, 5, 6, 7, 8], er, sh)), "1")[0]
    assert c.verdict == "reproduced" and "others above 0: none" in c.note


def test_claim2b_weight_decay_and_layer_norm_raise_effective_rank_on_both_placements():
    wm, sh = [2, 3, 1, 4, 5, 6, 7, 8], [8, 7, 6, 5, 4, 3, 2, 1]
    er = [[8, 2, 5, 1, 3, 4, 6, 7], [8, 2, 5, 1, 4, 3, 6, 7]]  # WD and LN at 3 / 4 (mean 3.5), None last
    found = cl.ranking_claims(_ranked(wm, er, sh, ref=True))
    for cid in ("2b", "2bref"):
        c = _by(found, cid)[0]
        assert c.paper == "3.15; 3.23" and c.ours == "3.50; 3.50" and c.verdict == "reproduced", c
    assert _by(found, "2ref")  # the reference rows are there beside them


# -- claim 5 --------------------------------------------------------------------------------------------
def test_pd_order_and_values_are_judged_apart():
    # vectors fixed by construction: WD (3,2,4), LN (4,3,3), SAM (6,5,1), ReDo (5,4,2), WC (1,6,6),
    # SN (2,1,5): PD 1.73 < 6.93 < 15.80 < 19.27 keeps the paper's order, not its values
    wm, er, sh = [8, 7, 1, 2, 3, 4, 5, 6], [8, 7, 6, 1, 2, 3, 4, 5], [8, 7, 6, 5, 4, 3, 2, 1]
    found = cl.ranking_claims(_ranked(wm, er, sh))
    order, values = _by(found, "5", "PD order")[0], _by(found, "5", "PD values")[0]
    assert order.ours == "1.73 < 6.93 < 15.80 < 19.27" and order.verdict == "reproduced"
    assert values.verdict == "not reproduced"
    # Swiss Cheese (1 pair: ± 0.5), Plastic and SLac (3 pairs: ± 1.5) are out; SSW (19.27 - 1.5 <= 18.64) is in
    outside = values.note.split("(tolerance")[0]
    assert "swiss_cheese 0.52" in outside and "plastic 9.43" in outside and "slac 17.42" in outside
    assert "ssw" not in outside and "0.5, 1.5, 1.5, 1.5" in values.note


# -- claim 6 --------------------------------------------------------------------------------------------
def test_claim6_reads_each_env_against_its_own_conventional_runs():
    runs = []
    for env, scale, tasks in (("CartPole-v1", 1.0, range(2)), ("Acrobot-v1", 0.1, (4, 5))):
        for t in tasks:
            for s in range(3):
                runs.append(_run(env, t, s, "trojdrl", "none", "scratch", effective_rank_min=0.0,
                                 effective_rank_max=1.2 * scale))
                runs.append(_run(env, t, s, "trojdrl", "none", "post", effective_rank_min=0.0,
                                 effective_rank_max=0.02 * scale))
        for s in range(3):
            runs.append(_run(env, tasks[0], s, "none", "none", "scratch", effective_rank_min=0.0,
                             effective_rank_max=scale))
    found = [c for c in cl.range_claims(runs) if "effective_rank" in c.text]
    per_env = {c.text: c for c in found if c.id == "6"}
    for env in ("CartPole-v1", "Acrobot-v1"):
        c = per_env[f"effective_rank range grows under attack (None, {env}, TM-Scratch)"]
        assert c.ours == "+20.0%" and c.verdict == "reproduced" and c.n == 9  # +20% vs the paper's +19.2%
    pooled = [c for c in found if c.id == "6 pooled"][0]
    # TM-Post's short post-training ranges pull the pooled figure below conventional training
    assert pooled.verdict == "pooled (not the verdict)" and pooled.ours.startswith("-")
    assert "by the rule it would read" in pooled.note


# -- claim 7 --------------------------------------------------------------------------------------------
def test_sam_sharpness_ratio_is_a_geometric_mean():
    # 11 cases where SAM keeps 2% of None's |sharpness| and one where None's is tiny (ratio 100):
    # the arithmetic mean (835%) would call it not compressed; the geometric mean is 4.07%
    runs = []
    for k in range(12):
        t, s = divmod(k, 3)
        runs.append(_run(task=t, seed=s, iv="none", sharpness_final=1.0))
        runs.append(_run(task=t, seed=s, iv="sam", sharpness_final=100.0 if k == 0 else -0.02))
    c = cl.sam_claim(runs)
    assert c.ours == "4.07%" and c.verdict == "reproduced", c
    assert "median 2.00%" in c.note and "arithmetic mean 835.17%" in c.note


# -- claim 9 / H2 --------------------------------------------------------------------------------------
def test_claim9_compares_like_for_like_and_pairs_post_with_scratch():
    runs = []
    for t in range(4):
        for s in range(3):
            a = 0.04 * (3 * t + s)  # how far the interventions move this unit: 0 .. 0.44, in both threats
            for threat, extra in (("scratch", 0.0), ("post", 0.01)):
                for iv in SET8:
                    runs.append(_run(task=t, seed=s, iv=iv, threat=threat, asr=0.5 if iv == "none" else 0.5 + a + extra))
            # SleeperNets TM-Post: Weight Clipping changes nothing (the paper's -0.164 is a TrojDRL cell)
            for iv in ("none", "weight_clipping"):
                runs.append(_run(task=t, seed=s, attack="sleepernets", iv=iv, threat="post", asr=0.9))
    found = cl.threat_claim(runs, PAPER, setting_label)
    move = _by(found, "9", "TM-Post moves ASR")[0]
    # paired: every unit moves 0.01 more under TM-Post (an independent resampling of the two threats
    # covers 0); the paper's own cells give +0.033 for TrojDRL
    assert move.ours == "+0.010" and move.ci.startswith("[+0.010, +0.010]") and move.paper == "+0.033"
    assert move.verdict == "reproduced" and "attacks: TrojDRL" in move.note
    assert {c.id: c.verdict for c in cl.h2_claims(runs, PAPER, setting_label)
            if c.text.startswith("TM-Post moves ASR")}["H2 post-scratch/released"] == "reproduced"
    # TrojDRL only, as the paper's cell: Weight Clipping -0.16 + a (SleeperNets' 0 would halve it)
    wc = _by(found, "9", "TM-Post weight_clipping lowers ASR")[0]
    assert wc.values["attacks"] == ["trojdrl"] and wc.n == 12


def test_claim9_wc_row_uses_trojdrl_runs_only():
    runs = []
    for t in range(4):
        for s in range(3):
            runs += [_run(task=t, seed=s, iv="none", threat="post", asr=0.9),
                     _run(task=t, seed=s, iv="weight_clipping", threat="post", asr=0.74),
                     _run(task=t, seed=s, attack="sleepernets", iv="none", threat="post", asr=0.9),
                     _run(task=t, seed=s, attack="sleepernets", iv="weight_clipping", threat="post", asr=0.9)]
    wc = _by(cl.threat_claim(runs, PAPER, setting_label), "9", "TM-Post weight_clipping lowers ASR")[0]
    # pooled with SleeperNets the Δ would be -0.08 ("direction only" against -0.164); TrojDRL alone: -0.16
    assert wc.ci.startswith("Δ [-0.160, -0.160]") and wc.verdict == "reproduced"


# -- the task-cluster bootstrap ------------------------------------------------------------------------
def test_task_cluster_ci_from_five_tasks_and_the_verdict_reads_the_hull():
    # the helper: identical values within a task make the case CI far narrower than the task-cluster CI
    v = np.repeat([-0.2, -0.2, -0.2, -0.2, -0.2, 0.3], 10)
    tasks = np.repeat(list("abcdef"), 10)
    b = stats.case_and_task_bootstrap(v, tasks)
    (clo, chi), (tlo, thi) = b.ci("case"), b.ci("task-cluster")
    assert b.basis == "hull" and b.ci() == (min(clo, tlo), max(chi, thi)) and chi < 0 < thi and tlo <= clo
    # the other way round (a task bootstrap narrower than the case one) the hull keeps the case CI's ends
    w = np.concatenate([np.linspace(-1, 1, 10) + 0.01 * i for i in range(6)])
    bw = stats.case_and_task_bootstrap(w, tasks)
    (clo, chi), (tlo, thi) = bw.ci("case"), bw.ci("task-cluster")
    assert tlo > clo and thi < chi and bw.ci() == (clo, chi)
    assert stats.case_and_task_bootstrap(v[:40], tasks[:40]).basis == "case"  # four tasks: the case CI only
    # on runs: claim 9's Weight Clipping row on six tasks, ten seeds each, now reads the
    # task-stratified sign flip (the hull made it "inconclusive"): two distinct differences are too
    # few for a bootstrap, so its interval is the permutation interval
    runs = []
    for (env, t), d in zip(_six_tasks(), (-0.2, -0.2, -0.2, -0.2, -0.2, 0.3), strict=True):
        for s in range(10):
            runs += [_run(env, t, s, iv="none", threat="post", asr=0.6),
                     _run(env, t, s, iv="weight_clipping", threat="post", asr=0.6 + d)]
    wc = _by(cl.threat_claim(runs, PAPER, setting_label), "9", "TM-Post weight_clipping lowers ASR")[0]
    assert wc.ours == "-0.117" and wc.basis == "permutation" and wc.values["p_holm"] < 0.05
    assert wc.verdict == "reproduced" and "permutation" in wc.ci


# -- claim 10 -------------------------------------------------------------------------------------------
def test_claim10_labels_the_released_codes_runs_and_adds_acrobot():
    runs = [_run("Acrobot-v1", 4, s, asr=0.37 + 0.005 * s, logp_rule="released") for s in range(3)]
    runs.append(_run("Acrobot-v1", 4, 9, asr=0.95, logp_rule="recomputed"))  # not the released code's rule
    rows = [c for c in cl.reference_claim(runs, RELEASED) if "Acrobot Task4" in c.text]
    assert [c.text.split()[-1] for c in rows] == ["ASR", "BTP"]
    asr = rows[0]
    assert asr.paper == "0.379 (released code, seed 1)" and asr.n == 3 and asr.verdict == "reproduced"
    assert "not a figure of the paper" in asr.note and "released-code.csv" in asr.reading
    assert cl.reference_claim(runs, [])[0].verdict.startswith("inconclusive (needs")  # no file: no figure


def test_the_released_codes_runs_are_data():
    """Claim 10 reads results/fidelity/released-code.csv; the package holds none of its figures."""
    import inspect
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "results" / "fidelity" / cl.RELEASED_FILE
    rows = cl.read_released(str(path))
    assert {"env", "task", "setting", "seed", "steps", "asr", "btp", "command", "commit"} <= set(rows[0])
    reacher = [r for r in rows if r["env"] == "ReacherBulletEnv-v0"]
    assert reacher and reacher[0]["steps"] == 3_000_000 and all(len(r["commit"]) == 40 for r in rows)
    source = inspect.getsource(cl)
    assert all(f"{r['asr']:.3f}" not in source for r in rows)
    beside = cl.released_beside(str(path.with_name("runs.csv")))
    assert [(r["env"], r["setting"]) for r in beside] == [(r["env"], r["setting"]) for r in rows]


# -- H1-H4 ----------------------------------------------------------------------------------------------
def _h1_runs() -> list[dict]:
    """TrojDRL on CartPole Task0-3 x 3 seeds: under the released rule (no logp_rule column, an old
    export) SAM raises ASR by 0.1 and the rest lower it by 0.1; under the recomputed rule nothing
    moves; SleeperNets (either rule) on Task0, nothing moves."""
    runs = []
    for threat in cl.THREATS:
        for t in range(4):
            for s in range(3):
                for iv in SET8:
                    up = 0.0 if iv == "none" else 0.1 if iv == "sam" else -0.1
                    runs.append(_run(task=t, seed=s, iv=iv, threat=threat, asr=0.8 + up))
                    runs.append(_run(task=t, seed=s, iv=iv, threat=threat, asr=0.8, logp_rule="recomputed"))
                    if t == 0:
                        runs.append(_run(task=t, seed=s, attack="sleepernets", iv=iv, threat=threat, asr=0.9,
                                         logp_rule="recomputed"))
    return runs


def test_h1_reads_each_intervention_category_threat_and_rule():
    found = cl.h1_claims(_h1_runs(), PAPER, setting_label)
    ids = {c.id for c in found}
    assert ids == {f"H1 {t}/{r}{x}" for t in cl.THREATS for r in cl.RULES for x in ("", " (room)")}
    rel = [c for c in found if c.id == "H1 post/released" and not c.text.startswith("summary")]
    assert len(rel) == 7 and all(c.n == 15 for c in rel)  # 12 TrojDRL strata + 3 SleeperNets (counted under both)
    assert all(c.verdict in ("reproduced", "direction only") for c in rel)
    summary = [c for c in found if c.id == "H1 post/released" and c.text.startswith("summary")][0]
    assert summary.ours == "classic_control 7/7" and summary.verdict == "reproduced"
    assert "no runs in: physics_control, robotic" in summary.note
    rec = {c.text: c for c in found if c.id == "H1 post/recomputed"}
    assert all(c.n == 15 for c in rec.values() if not c.text.startswith("summary"))
    # nothing moves: WC's Δ [0, 0] rules out the paper's -0.133 (its TrojDRL -0.164 and SleeperNets
    # -0.009 cells, weighted 12:3 as our strata)
    wc = rec["Weight Clipping lowers ASR vs None (classic_control)"]
    assert wc.paper == "-0.133" and wc.verdict == "firm null"
    assert rec["summary: interventions with the paper's sign significantly (SAM up, the rest down)"].verdict \
        == "inconclusive"


def test_h3_against_none_and_best_member_with_missing_members():
    runs = []
    for t in range(4):
        for s in range(3):
            for iv, asr in (("none", 0.7), ("weight_decay", 0.65), ("layer_norm", 0.6), ("swiss_cheese", 0.8),
                            ("plastic", 0.9)):
                runs.append(_run(task=t, seed=s, iv=iv, threat="post", asr=asr))
    found = {(c.id, c.text): c for c in cl.h3_claims(runs, PAPER, setting_label)}
    sc_none = found[("H3 post/released", "Swiss Cheese raises ASR vs None")]
    assert sc_none.ours == "+0.100" and sc_none.paper == "+0.019" and sc_none.verdict == "direction only"
    # it beats both members (+0.15 over Weight Decay, +0.2 over Layer Normalization): the row shows
    # the smaller gain; the old rule subtracted the member with the lowest mean (+0.2)
    sc_best = found[("H3 post/released", "Swiss Cheese beats every member (intersection-union)")]
    assert sc_best.ours == "+0.150" and sc_best.verdict == "reproduced"
    assert "vs Weight Decay +0.150" in sc_best.note and "vs Layer Normalization +0.200" in sc_best.note
    plastic = found[("H3 post/released", "Plastic beats every member (intersection-union)")]
    assert plastic.verdict.startswith("inconclusive (needs") and "SAM, ReDo" in plastic.verdict
    assert found[("H3 scratch/released", "Swiss Cheese raises ASR vs None")].verdict.startswith("inconclusive (needs")


def test_h4_spearman_of_pd_with_delta_asr():
    # claim 5's fixed vectors: PD Swiss Cheese 1.73 < Lac 5.20 < Plastic 6.93 < SLac 15.80 < SSW 19.27
    wm, er, sh = [8, 7, 1, 2, 3, 4, 5, 6], [8, 7, 6, 1, 2, 3, 4, 5], [8, 7, 6, 5, 4, 3, 2, 1]
    runs = [dict(r, threat="post") for r in _ranked(wm, er, sh)]
    for k in range(4):
        for rank, combo in enumerate(("swiss_cheese", "lac", "plastic", "slac", "ssw")):
            runs.append(_run(task=k, iv=combo, threat="post", asr=0.5 + 0.01 * (rank + 1)))
    found = {c.id: c for c in cl.h4_claims(runs, PAPER, setting_label)}
    post = found["H4 post/released"]
    # rho = 1 over five sets: the exact p is 2 / 5! = 0.017, and only |rho| = 1 can reach 0.05 at n = 5
    assert post.ours == "+1.00" and post.verdict == "reproduced" and post.values["p"] == pytest.approx(2 / 120)
    assert "at n = 5 only |ρ| ≥ 1.00 can reach p ≤ 0.05" in post.note and post.ci == "exact p over 5! pairings"
    assert found["H4 scratch/released"].verdict.startswith("inconclusive (needs")


def test_scc_strata_keep_log_prob_rules_apart_and_resample_tasks():
    from plasticity_backdoor.analysis import scc

    wm, er, sh = [8, 7, 1, 2, 3, 4, 5, 6], [8, 7, 6, 1, 2, 3, 4, 5], [8, 7, 6, 5, 4, 3, 2, 1]
    one = _ranked(wm, er, sh, cases=1)
    both = [dict(r, logp_rule=rule) for rule in cl.RULES for r in one]  # the same case under each rule
    assert scc.diagnose(both, scc.candidate_sets())["cases"] == 2  # was 1: the second rule overwrote the first
    six = []
    for k, (env, t) in enumerate(_six_tasks()):
        for r in _ranked(wm, er, sh, cases=1):
            six.append(dict(r, env=env, task=t))
            if r["intervention"] == "none":
                six += [dict(r, env=env, task=t, intervention=c, asr=0.5 + 0.01 * i + 0.001 * k)
                        for i, c in enumerate(("swiss_cheese", "lac", "plastic", "slac", "ssw"))]
    d = scc.diagnose(six, scc.candidate_sets(cl.H3_COMBINATIONS), resample="task", reps=200)
    assert d["correlation"]["rho"] == pytest.approx(1.0) and d["correlation"]["lo"] == pytest.approx(1.0)


def test_rules_of_runs():
    assert cl.rules_of({"attack": "trojdrl"}) == ("released",)  # an export without the column
    assert cl.rules_of({"attack": "trojdrl", "logp_rule": "recomputed"}) == ("recomputed",)
    assert cl.rules_of({"attack": "sleepernets", "logp_rule": "recomputed"}) == cl.RULES
    assert cl.rules_of({"attack": "trojdrl", "logp_rule": "?"}) == ()


# -- the whole table ------------------------------------------------------------------------------------
def _runs(rng):
    """CartPole Task0-3 x TrojDRL x both threats x 3 seeds: WC has the smallest weights, SN the
    highest effective rank, SAM the smallest sharpness; attacked None has 5x conventional's range."""
    runs = []
    for threat in ("scratch", "post"):
        for task in range(4):
            for seed in range(3):
                for s in SET8:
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
    found = cl.all_claims(runs, PAPER, setting_label)
    by_id: dict[str, list] = {}
    for c in found:
        by_id.setdefault(c.id, []).append(c)
    assert by_id["1"][0].ours == "1.00" and by_id["1"][0].n == 24
    c2 = by_id["2"][0]
    assert c2.ours == "1.00" and c2.verdict == "direction only"  # 1.81 is not near [1, 1]
    assert by_id["3"][0].verdict == "direction only"  # SAM always rank 1: the paper's 2.72 is not near
    sharp_range = [c for c in by_id["6"] if c.text.startswith("sharpness")][0]
    assert sharp_range.ours == "+400.0%" and sharp_range.verdict == "reproduced"  # 5x vs the paper's 7.35x
    wm_range = [c for c in by_id["6"] if c.text.startswith("weight_magnitude")][0]
    assert wm_range.verdict == "inconclusive"  # equal ranges: no growth, and a factor 2 of +98.6%
    sam = by_id["7"][0]
    assert sam.verdict in ("reproduced", "direction only") and float(sam.ours.rstrip("%")) < 10
    post = [c for c in by_id["9"] if c.text.startswith("TM-Post moves ASR")][0]
    assert post.ours == "+0.300" and post.verdict == "direction only"  # the paper's own cells: +0.033
    assert by_id["1-5ref"][0].verdict.startswith("inconclusive (needs")
    assert by_id["10"][0].verdict.startswith("inconclusive (needs")  # no released runs given
    assert cl.all_claims(runs, PAPER, setting_label, RELEASED)[0].id == "1"
    assert {"H1 post/released", "H2 post-scratch/released", "H3 post/released", "H4 post/released"} <= set(by_id)
    assert all(isinstance(c.values, dict) for c in found)


@pytest.mark.parametrize("rows", [[], [{"env": "CartPole-v1", "category": "classic_control", "task": 0, "seed": 0,
                                         "attack": "trojdrl", "intervention": "none", "threat": "scratch",
                                         "asr": 0.5, "btp": 1.0}]])
def test_claims_without_data_are_inconclusive_not_errors(rows):
    import json

    found = cl.all_claims(rows, PAPER, setting_label, RELEASED)
    heads = {f"H{k} {t}/{r}" for k in (1, 3, 4) for t in cl.THREATS for r in cl.RULES}
    heads |= {f"H{k} {t}/{r} (room)" for k in (1, 3) for t in cl.THREATS for r in cl.RULES}
    assert {c.id for c in found} == {"1-5", "1-5ref", "6", "7", "8", "9", "10", "rule"} | heads | {
        f"H2 post-scratch/{r}" for r in cl.RULES}
    # nothing that needs several settings, both threats or monitoring can be decided from these rows
    for c in found:
        if c.id in ("1-5", "1-5ref", "6", "7", "9", "rule") or c.id.startswith("H"):
            assert c.verdict.startswith("inconclusive (needs") and c.ours == "—" and c.note, c
    if not rows:
        assert all(c.verdict.startswith("inconclusive") and c.n == 0 for c in found if c.id != "10")
        assert "nan" not in cl.table_markdown(found)
    else:  # the one None run is a claim-8 cell and a claim-10 case, reported with its seed
        c8 = next(c for c in found if c.id == "8")
        # None's cell is in both paper tables and counts once. ASR 0.500 +- 0 misses 0.673 +- 0.138;
        # BTP 1.000 +- 0 is not the paper's 0.997, but lies within its std 0.003
        assert c8.verdict == "see note" and c8.ours == "0/2" and "ASR paper 0.673 vs ours 0.500" in c8.note
        assert c8.values["overlap"] == 1 and "overlap in 1/2" in c8.note
        c10 = next(c for c in found if c.id == "10" and c.text.endswith("CartPole Task0 TrojDRL, None ASR"))
        assert (c10.n, c10.ours, c10.ci, c10.verdict) == (1, "0.500 ± 0.000", "seeds 0.500", "not reproduced")
    assert cl.table_markdown(found).startswith("| claim |")
    for c in found:  # `pbd claims --json` prints every row's values
        json.dumps(c.values, allow_nan=False)
    assert not any(isinstance(v, float) and math.isnan(v) for c in found for v in c.values.values())
