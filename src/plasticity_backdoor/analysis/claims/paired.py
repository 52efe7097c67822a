"""One paired-test row of ``hypotheses`` (H1-H4, claim 9, the log-prob rule) said as a ``Claim``: its
raw and Holm p, how the p was drawn, the interval, the room and BTP gates, the units left out and the
values behind it. The headline families (``findings``) compose their rows from these.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import hypotheses, inference, matched, verdicts
from plasticity_backdoor.analysis.claims.row import Claim, _f, _missing
from plasticity_backdoor.analysis.claims.rules import ATTACK_LABELS, THREATS


def _pf(p: float) -> str:
    return "—" if p is None or math.isnan(p) else f"{p:.4f}" if p < 0.01 else f"{p:.3f}"


def _pcell(r: hypotheses.Row) -> str:
    return f"{_pf(r.p[0])}; Holm {_pf(r.p_holm[0])}"


def _how(c: matched.Comparison) -> str:
    """Whether the row's p is exact or drawn, with the draw's error."""
    if c.test.exact[0]:
        return "p exact (every sign vector)"
    p = float(c.test.p[0])
    error = math.sqrt(max(p * (1 - p), 1e-12) / inference.FLIPS)
    return f"p from {inference.FLIPS:,} drawn sign vectors (± {error:.4f})"


def _span(r: hypotheses.Row, fmt: Callable[[float], str] = lambda x: f"{x:+.3f}") -> str:
    lo, hi, kind = r.interval
    return f"[{fmt(lo)}, {fmt(hi)}] {kind}"


def cell_names(cells: Sequence[str]) -> str:
    """Cells ("env:task:attack") as a reader names them: "Acrobot Task5 SleeperNets, ..."."""
    return ", ".join(f"{e.split('-')[0]} Task{int(float(t))} {ATTACK_LABELS.get(a, a)}"
                     for e, t, a in (c.split(":") for c in cells)) or "none"


def _left_out(c: matched.Comparison) -> str:
    out = np.flatnonzero(c.left_out[0])
    if not len(out):
        return ""
    return (f"; {len(out)} unit{'s' if len(out) > 1 else ''} left out, one run below BTP {verdicts.BTP_FLOOR} and "
            "the other not: " + cell_names([c.cells[i] for i in out]))


def _kept(r: hypotheses.Row) -> int:
    """Units the row tests: on the cells with room, those of its open cells; else all it matched."""
    within = r.extra.get("within")
    return r.cmp.n if within is None else int(within[0].sum())


def kept_cells(r: hypotheses.Row) -> list[str]:
    """The cells a row on the cells with room kept (env:task:attack), in order."""
    within = r.extra.get("within")
    return [] if within is None else sorted(set(r.cmp.cells[within[0]]))


def _gates(r: hypotheses.Row) -> str:
    """The row's room and BTP gates, said."""
    if r.extra.get("within") is not None:
        out = (f"on the cells with room alone (the compared settings' pooled ASR in [{verdicts.ROOM_LO}, "
               f"{verdicts.ROOM_HI}]" + ("" if math.isnan(r.paper) else ", the paper's change fitting in [0, 1] "
                                         "around it") + f"): {cell_names(kept_cells(r))}, {_kept(r)} of {r.cmp.n} "
               "units")
        base = r.extra.get("none") if r.members else r.cmp
        if r.degraded is not None and base is not None:
            out += f"; BTP {base.btp_change[0]:+.3f} against None (degraded below -{verdicts.BTP_MARGIN})"
        return out + ("" if r.members else _left_out(r.cmp))
    room = 100 * float(r.room[0])
    need = f"(needs {100 * verdicts.ROOM_SHARE:.0f}%)"
    if r.metric != "asr":
        return f"room: a BTP row needs only the paper's change inside [0, 1], true in {room:.0f}% of units {need}"
    shift = not math.isnan(r.paper) and r.extra.get("room_shift", True)
    out = (f"room: {room:.0f}% of units in cells whose base ASR lies in [{verdicts.ROOM_LO}, {verdicts.ROOM_HI}]"
           + (" with the paper's change inside [0, 1]" if shift else "") + f" {need}")
    base = r.extra.get("none") if r.members else r.cmp
    if r.degraded is not None and base is not None:
        out += f"; BTP {base.btp_change[0]:+.3f} against None (degraded below -{verdicts.BTP_MARGIN})"
    return out + ("" if r.members else _left_out(r.cmp))


def _firm(r: hypotheses.Row) -> str:
    if math.isnan(r.paper) or r.p_paper is None:
        return ""
    return f"; test of Δ = the paper's {r.paper:+.3f}: p {_pf(r.p_paper[0])}, Holm {_pf(r.p_paper_holm[0])}"


def _values(r: hypotheses.Row) -> dict[str, Any]:
    out: dict[str, Any] = {"family": r.family, "p": r.p[0], "p_holm": r.p_holm[0], "paper": r.paper,
                           "room": r.room[0], "verdict": str(r.verdict[0])}
    if r.interval is not None:
        out.update(interval=list(r.interval[:2]), interval_kind=r.interval[2])
    if r.cmp is not None:
        base = r.extra.get("none") if r.members else r.cmp  # a members row's degraded gate reads None's
        out.update(point=r.point[0], n=_kept(r), exact=bool(r.cmp.test.exact[0]),
                   btp_change=base.btp_change[0] if base is not None else None,
                   left_out=int(r.cmp.left_out[0].sum()), attacks=sorted({x.split(":")[2] for x in r.cmp.cells}))
        if r.extra.get("within") is not None:
            out.update(cells=kept_cells(r), matched=r.cmp.n)
    if r.p_paper is not None:
        out.update(p_paper=r.p_paper[0], p_paper_holm=r.p_paper_holm[0])
    return out


def _attacks_of(c: matched.Comparison) -> str:
    return ", ".join(ATTACK_LABELS.get(a, a) for a in sorted({x.split(":")[2] for x in c.cells}))


def _delta_claim(cid: str, text: str, r: hypotheses.Row, label: Callable[[str], str], base: str) -> Claim:
    """A row of one paired change (who minus base) over matched units."""
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    c, m = r.cmp, r.metric.upper()
    note = (f"attacks: {_attacks_of(c)}; {m} {c.who_mean[0]:.3f} vs {label(base)} {c.base_mean[0]:.3f}; "
            f"{_gates(r)}; {_how(c)}{_firm(r)}")
    paper = _f(r.paper, 3) if math.isnan(r.paper) else f"{r.paper:+.3f}"
    return Claim(cid, text, paper, f"{r.point[0]:+.3f}", _span(r), _kept(r), str(r.verdict[0]),
                 f"Δ{m} vs {label(base)}, matched units, task-stratified", note, _values(r), r.interval[2], _pcell(r))


def _names(cells: Sequence[tuple[str, str]], label: Callable[[str], str], many: bool) -> str:
    return ", ".join(f"{label(i)} ({c})" if many else label(i) for i, c in cells) or "none"


def _rule_gap(runs: list[dict], rule: str, threats: Sequence[str] = THREATS) -> str:
    """"; …" naming the attacks the rule changes that have runs, but none under ``rule``: a row
    under that rule stands on the other attacks alone."""
    atk = {r["attack"] for r in runs if r["threat"] in threats and r["attack"] in ATTACK_LABELS
           and r["intervention"] != "none"}
    have = {r["attack"] for r in hypotheses.under(runs, rule) if r["threat"] in threats}
    lost = sorted(ATTACK_LABELS[a] for a in atk - have)
    return f"; no runs under the {rule} rule of {', '.join(lost)} (needs them)" if lost else ""


def _post_scratch_claim(cid: str, r: hypotheses.Row, text: str) -> Claim:
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    c, m = r.cmp, r.metric.upper()
    note = (f"attacks: {_attacks_of(c)} (in both the paper's tables and our runs; the paper's figure is the same "
            f"difference of its cells); post {c.who_mean[0]:.3f}, scratch {c.base_mean[0]:.3f}; "
            f"{_gates(r)}; {_how(c)}{_firm(r)}")
    return Claim(cid, text, f"{r.paper:+.3f}", f"{r.point[0]:+.3f}", _span(r), c.n, str(r.verdict[0]),
                 f"mean |{m}(intervention) - {m}(None)|, post minus scratch, paired", note, _values(r),
                 r.interval[2], _pcell(r))


def _members_claim(cid: str, r: hypotheses.Row, label: Callable[[str], str]) -> Claim:
    combo = r.name[0]
    text = f"{label(combo)} beats every member (intersection-union)"
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    members = list(r.members)
    worst = members[int(r.extra["worst"][0])]
    each = "; ".join(f"vs {label(m)} {c.test.point[0]:+.3f} (p {_pf(c.test.p[0])}, {int((c.w[0] > 0).sum())} "
                     f"of {_kept(r)} units{'' if not c.left_out[0].any() else ', the rest collapsed'})"
                     for m, c in r.members.items())
    note = (f"{each}; amplifies only if it beats every member, each test at {inference.ALPHA}: p = the largest "
            f"member p when all gains are positive, else (below some member) the smallest times {len(members)}; "
            f"shown: the gain over {label(worst)}; {_gates(r)}")
    return Claim(cid, text, "> every member", f"{r.point[0]:+.3f}", _span(r), _kept(r), str(r.verdict[0]),
                 "ASR(combination) - ASR(member), matched units, each member apart", note,
                 {**_values(r), "members": members, "gains": [c.test.point[0] for c in r.members.values()],
                  "member_p": [c.test.p[0] for c in r.members.values()], "shown": worst}, r.interval[2], _pcell(r))
