"""The headline findings H1-H4, claim 9 and the log-prob rule rows: ``headline`` runs every family of
``hypotheses`` once (with each row's interval and nearness), and one function per family turns its
rows into claims, with the family's summary, the rules' missing attacks and H4's exact ρ.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable

import numpy as np

from plasticity_backdoor.analysis import hypotheses, inference, scc, verdicts
from plasticity_backdoor.analysis.claims.paired import (
    _delta_claim,
    _how,
    _members_claim,
    _names,
    _pcell,
    _pf,
    _post_scratch_claim,
    _rule_gap,
    _span,
    _values,
)
from plasticity_backdoor.analysis.claims.row import Claim, _f, _missing
from plasticity_backdoor.analysis.claims.rules import (
    ATTACK_LABELS,
    CATEGORIES,
    H3_COMBINATIONS,
    NEAR,
    PAPER_PD,
    RULES,
    THREATS,
)
from plasticity_backdoor.interventions.combinations import SINGLE

# H1's and H3's families: on every unit, then on the cells with room (suffix, threat, rule)
VIEWS = list(itertools.product(("", hypotheses.ROOMY), THREATS, RULES))
Found = dict[str, list[hypotheses.Row]] | None  # every family's rows (``headline``), computed once by all_claims


def h1_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H1: only SAM raises ASR against None, every other intervention lowers it."""
    found = found or headline(runs, paper, label)
    out: list[Claim] = []
    for sfx, threat, rule in VIEWS:
        cid = f"H1 {threat}/{rule}{sfx}"
        rows = found[cid]
        text = "summary: interventions with the paper's sign significantly (SAM up, the rest down)"
        if not rows:
            out.append(_missing(cid, "only SAM raises ASR; every other intervention lowers it",
                                f"TM-{threat.capitalize()} runs under the {rule} log-prob rule"))
            continue
        gap = _rule_gap(runs, rule, [threat])
        cats = list(dict.fromkeys(r.name[1] for r in rows))
        for r in rows:
            iv, cat = r.name
            c = _delta_claim(cid, f"{label(iv)} {'raises' if r.sign > 0 else 'lowers'} ASR vs None ({cat})", r,
                             label, "none")
            c.note += gap
            out.append(c)
        if not any(r.tested for r in rows):
            out.append(_missing(cid, text, f"matched runs of None and the interventions under TM-"
                                f"{threat.capitalize()}, {rule} rule", paper=f"{len(SINGLE)}/{len(SINGLE)}"))
            continue
        words = {r.name: str(r.verdict[0]) if r.tested else "untested" for r in rows}
        sig = [k for k, v in words.items() if v in ("reproduced", "direction only")]
        against = [k for k, v in words.items() if v == "not reproduced"]
        summary = str(hypotheses.h1_summary(rows)[0])
        per = "; ".join(f"{cat} {sum(1 for _, c in sig if c == cat)}/{len(SINGLE)}" for cat in cats)
        name = functools.partial(_names, label=label, many=len(cats) > 1)
        missing = [c for c in CATEGORIES if c not in cats]
        counts = ", ".join(f"{w} {n}" for w in verdicts.WORDS if (n := sum(v == w for v in words.values())))
        out.append(Claim(cid, text, f"{len(SINGLE)}/{len(SINGLE)}", per, "—", len(rows), summary,
                         "rows above (Holm over them)", f"significant the paper's way after Holm: {name(sig)}; "
                         f"the other way: {name(against)}; the rows: {counts}"
                         + (f"; no runs in: {', '.join(missing)}" if missing else "") + gap,
                         {"significant": [list(x) for x in sig], "against": [list(x) for x in against],
                          "words": {f"{k[0]}|{k[1]}": v for k, v in words.items()}, "categories": cats}))
    return out


def h2_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H2: interventions move ASR / BTP more under TM-Post than TM-Scratch, per log-prob rule."""
    found = found or headline(runs, paper, label)
    out = []
    for rule in RULES:
        cid = f"H2 post-scratch/{rule}"
        for r in found[cid]:
            c = _post_scratch_claim(cid, r, f"TM-Post moves {r.metric.upper()} more than TM-Scratch")
            c.note += _rule_gap(runs, rule)
            out.append(c)
    return out


def h3_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H3: combining interventions amplifies backdoors (against None; over every member)."""
    found = found or headline(runs, paper, label)
    out = []
    for sfx, threat, rule in VIEWS:
        cid = f"H3 {threat}/{rule}"
        gap = _rule_gap(runs, rule, [threat])
        for vs, over in zip(found[f"{cid} vs None{sfx}"], found[f"{cid} members{sfx}"], strict=True):
            pair = [_delta_claim(cid + sfx, f"{label(vs.name[0])} raises ASR vs None", vs, label, "none"),
                    _members_claim(cid + sfx, over, label)]
            for c in pair:
                c.note += gap
            out.extend(pair)
    return out


def h4_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H4: the larger a combination's PD, the larger its ΔASR against None (Spearman ρ > 0)."""
    found = found or headline(runs, paper, label)
    out = []
    paper_pd = {c: PAPER_PD[c] for c in H3_COMBINATIONS if c in PAPER_PD}
    text = "the larger a combination's PD, the larger its ΔASR vs None (Spearman ρ)"
    for threat in THREATS:
        table = f"combinations_tm_{threat}"
        for rule in RULES:
            cid = f"H4 {threat}/{rule}"
            r = found[cid][0]
            if not r.tested:
                out.append(_missing(cid, text, r.needs, len(r.extra.get("sets", [])), "ρ > 0"))
                continue
            rs = [x for x in hypotheses.under(runs, rule) if x["threat"] == threat]
            like = hypotheses.paper_attacks(paper, [table])
            cover = {(x["attack"], x.get("category", "?")) for x in rs
                     if x["intervention"] in H3_COMBINATIONS and x["attack"] in like}
            pdelta = {s: np.mean([hypotheses.paper_cell(paper, table, label(s), ATTACK_LABELS[a], cat, "asr")
                                  - hypotheses.paper_cell(paper, table, "None", ATTACK_LABELS[a], cat, "asr")
                                  for a, cat in cover]) for s in paper_pd} if cover else {}
            prho = (scc.spearman(np.asarray(list(paper_pd.values())), np.asarray([pdelta[s] for s in paper_pd]))
                    if pdelta else float("nan"))
            sets, n = r.extra["sets"], len(r.extra["sets"])
            need = r.extra["rho_min"]
            pds = "; ".join(f"{label(s)} PD {_f(p)} ΔASR {d:+.3f}" for s, p, d in
                            zip(sets, r.extra["pd"], r.extra["delta_asr"][0], strict=True))
            reach = (f"at n = {n} only |ρ| ≥ {need:.2f} can reach p ≤ {inference.ALPHA}" if math.isfinite(need)
                     else f"at n = {n} no ρ can reach p ≤ {inference.ALPHA}")
            note = (f"{pds}; {reach}; room: {100 * float(r.room[0]):.0f}% of None's units in cells with ASR in "
                    f"[{verdicts.ROOM_LO}, {verdicts.ROOM_HI}] (needs {100 * verdicts.ROOM_SHARE:.0f}%); the paper "
                    f"states no ρ: its own PDs and cells give {_f(prho)} over {len(paper_pd)} combinations"
                    + _rule_gap(runs, rule, [threat]))
            out.append(Claim(cid, text, "ρ > 0", f"{r.point[0]:+.2f}", f"exact p over {n}! pairings", n,
                             str(r.verdict[0]), "Spearman ρ(PD, ΔASR vs None) over the combinations", note,
                             {"rho": r.point[0], "p": r.p[0], "p_holm": r.p_holm[0], "rho_min": need,
                              "paper_rho": prho, "room": r.room[0], "verdict": str(r.verdict[0]),
                              "sets": [{"set": s, "pd": p, "delta_asr": d} for s, p, d in
                                       zip(sets, r.extra["pd"], r.extra["delta_asr"][0], strict=True)]},
                             "exact", f"{_pf(r.p[0])}; one test"))
    return out


def threat_claim(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
                 found: Found = None) -> list[Claim]:
    """Claim 9: interventions move ASR and BTP more under TM-Post than TM-Scratch (the rules
    pooled); Weight Clipping's and Spectral Norm's TM-Post changes on the TrojDRL classic-control
    runs the paper's cells cover. Holm over the five rows."""
    rows = (found or headline(runs, paper, label))["claim 9"]
    out = [_post_scratch_claim("9", r, f"TM-Post moves {r.metric.upper()} more than TM-Scratch") for r in rows[:2]]
    for r in rows[2:]:
        who, metric = r.name
        c = _delta_claim("9", f"TM-Post {who} lowers {metric.upper()} vs None", r, label, "none")
        if r.tested:
            c.ci = "Δ " + c.ci
            c.note = "ours: the grid's TrojDRL classic-control runs, as the paper's cell; " + c.note
        out.append(c)
    return out


def rule_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
                found: Found = None) -> list[Claim]:
    """The log-prob rule as a factor: recomputed minus released ASR in each TM-Post cell run under
    both rules (Holm over the cells)."""
    rows = (found or headline(runs, paper, label))["rule"]
    text = "the log-prob rule: recomputed − released ASR (TM-Post cells run under both)"
    if not rows:
        return [_missing("rule", text, "TM-Post runs of one cell under both log-prob rules")]
    out = []
    for r in rows:
        env, task, attack, iv = r.name
        c = r.cmp
        m = int((np.abs(c.d[0]) > 0).sum())
        floor = inference.smallest_p(m)
        note = (f"recomputed {c.who_mean[0]:.3f}, released {c.base_mean[0]:.3f} over {c.n} seeds; per seed "
                + ", ".join(f"{x:+.3f}" for x in c.d[0]) + f"; {_how(c)}; with {m} non-zero differences the smallest "
                f"two-sided p a sign flip can give is {floor:.3f}" + ("" if floor <= inference.ALPHA else
                                                                      ": no shift can be rejected at this n"))
        out.append(Claim("rule", f"recomputed − released ASR: {env.split('-')[0]} Task{int(task)} "
                         f"{ATTACK_LABELS.get(attack, attack)} {iv}, TM-Post", "—", f"{r.point[0]:+.3f}", _span(r),
                         c.n, str(r.verdict[0]), "paired per seed, the same providers", note, _values(r),
                         r.interval[2], _pcell(r)))
    return out


def headline(runs: list[dict], paper: dict[str, list[dict]],
             label: Callable[[str], str]) -> dict[str, list[hypotheses.Row]]:
    """Every headline family on the runs, with each tested row's interval and nearness."""

    def near(r: hypotheses.Row) -> bool:
        if r.family.startswith("H4"):
            r.interval = (float("nan"), float("nan"), "exact")
            return True
        c = r.members[list(r.members)[int(r.extra["worst"][0])]] if r.members else r.cmp
        r.interval = inference.interval(c.d[0], c.w[0], c.tasks)
        return math.isnan(r.paper) or verdicts.is_near(r.paper, r.interval[0], r.interval[1], NEAR["rate"])

    found = hypotheses.evaluate(runs, paper, label, near=near)
    for r in found["rule"]:
        if r.tested:
            r.interval = inference.interval(r.cmp.d[0], r.cmp.w[0], r.cmp.tasks)
    return found
