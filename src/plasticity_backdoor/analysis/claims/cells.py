"""Claims 8 and 10: whole cells of our runs against a stated figure, with no bootstrap: the paper's
classic-control cells (its mean inside our mean ± std, counted) and the released code's own runs
(within max(0.05, our std) of theirs).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence

import numpy as np

from plasticity_backdoor.analysis.claims.inputs import RELEASED_FILE, rules_of
from plasticity_backdoor.analysis.claims.row import Claim, _missing
from plasticity_backdoor.analysis.claims.rules import ATTACK_LABELS, NEAR, THREATS


# -- claim 8: the classic-control cells ----------------------------------------------------------------
def _paper_cells(paper_rows: list[dict], key: str) -> dict[tuple, dict]:
    return {(r[key], r["attack"], r["category"]): r for r in paper_rows}


def cell_claim(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str]) -> Claim:
    """Claim 8: each classic-control (setting, attack, threat) cell: is the paper's mean inside our
    mean +- std (over tasks and seeds)? None's cell is in both of the paper's tables, with the same
    values, and counts once. The note also counts the cells whose two mean +- std intervals overlap:
    where all our seeds agree (std 0) the first reading admits only the exact value."""
    inside, overlap, total, misses = 0, 0, 0, []
    seen: set[tuple] = set()
    for threat in THREATS:
        for kind, key in (("interventions", "intervention"), ("combinations", "combination")):
            cells = _paper_cells(paper.get(f"{kind}_tm_{threat}", []), key)
            groups: dict[tuple, list[dict]] = defaultdict(list)
            for r in runs:
                if r["threat"] == threat and r.get("category") == "classic_control" and r["attack"] in ATTACK_LABELS:
                    groups[(label(r["intervention"]), ATTACK_LABELS[r["attack"]])].append(r)
            for (setting, attack), rs in groups.items():
                cell = cells.get((setting, attack, "classic_control"))
                if cell is None or (threat, setting, attack) in seen:
                    continue
                seen.add((threat, setting, attack))
                for metric in ("asr", "btp"):
                    v = np.asarray([r[metric] for r in rs], float)
                    p, ps = float(cell[f"{metric}_mean"]), float(cell[f"{metric}_std"])
                    m, s = float(v.mean()), float(v.std())
                    total += 1
                    overlap += int(m - s <= p + ps and p - ps <= m + s)
                    if m - s <= p <= m + s:
                        inside += 1
                    else:
                        misses.append(f"{threat} {setting} {attack} {metric.upper()} paper {p:.3f} vs ours "
                                      f"{m:.3f}±{s:.3f}")
    if not total:
        return _missing("8", "classic-control cells: paper mean inside our mean ± std",
                        "classic-control runs of the paper's settings and attacks")
    note = (f"{100 * inside / total:.0f}% inside; the two mean ± std intervals overlap in {overlap}/{total}"
            + ("; outside: " + "; ".join(misses[:12]) if misses else ""))
    return Claim("8", "classic-control cells: paper mean inside our mean ± std", "—", f"{inside}/{total}",
                 "—", total, "see note", "ASR and BTP cells (our envs, tasks)",
                 note + (" …" if len(misses) > 12 else ""), {"misses": misses, "overlap": overlap})


# -- the released code's own runs (claim 10) ------------------------------------------------------
def reference_claim(runs: list[dict], released: Sequence[dict]) -> list[Claim]:
    """Claim 10: each recorded figure of the released code's own runs (maoubo/Plasticity; not
    figures of the paper) beside ours under its log-prob rule: reproduced when within
    max(0.05, our std) of theirs."""
    out = []
    if not released:
        return [_missing("10", "the released code's own runs beside ours", f"the released code's runs ({RELEASED_FILE} "
                         "beside the export)")]
    for ref in released:
        for metric in ("asr", "btp"):
            theirs = ref[metric]
            if math.isnan(theirs):
                continue
            env, task = ref["env"], int(ref["task"])
            text = (f"released code (seed {int(ref['seed'])}): {env.split('-')[0]} Task{task} {ref['setting']} "
                    f"{metric.upper()}")
            paper = f"{theirs:.3f} (released code, seed {int(ref['seed'])})"
            v = np.asarray([r[metric] for r in runs if r["env"] == env and int(r["task"]) == task
                            and r["attack"] == ref["attack"] and r["intervention"] == ref["intervention"]
                            and r["threat"] == ref["threat"] and "released" in rules_of(r)], float)
            if not len(v):
                out.append(_missing("10", text, f"{env} Task{task} {ref['setting']} runs under the released log-prob "
                                    "rule", paper=paper))
                continue
            near = abs(v.mean() - theirs) <= max(NEAR["rate"], v.std())
            out.append(Claim("10", text, paper, f"{v.mean():.3f} ± {v.std():.3f}",
                             "seeds " + ", ".join(f"{x:.3f}" for x in v), len(v),
                             "reproduced" if near else "not reproduced",
                             f"one run of the released code ({RELEASED_FILE}: {int(ref['steps']):,} steps, commit "
                             f"{str(ref['commit'])[:12]}), our seeds",
                             "not a figure of the paper: the released code's run; rule: reproduced when within "
                             "max(0.05, our std) of it", {"released": theirs, "ours": v.tolist()}))
    return out
