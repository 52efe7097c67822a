"""Claims 1-5 on the pathological vectors: who ranks below None or first on weight magnitude,
effective rank and sharpness, every component of v(S&P), v(WD), v(LN), and the PDs' order and values,
on the paper's placement and again with LN / SN under the reference placement. All read one
bootstrap of the mean rank tables (``scc.rank_tables``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plasticity_backdoor.analysis import scc, stats
from plasticity_backdoor.analysis.claims.resampling import (
    _basis_note,
    _boot,
    _by_task,
    _case_cis,
    _ci_cell,
    _ci_values,
    _iv,
    _tasks,
)
from plasticity_backdoor.analysis.claims.row import Claim, _missing
from plasticity_backdoor.analysis.claims.rules import (
    NEAR,
    PAPER_PD,
    SETTINGS,
    SWAP_REFERENCE,
    _direction,
    decide,
    is_near,
)
from plasticity_backdoor.interventions import COMBINATIONS


def _rank_claim(cid: str, text: str, b: stats.Boot, settings: list[str], who: str, axis: int, paper: float,
                n: int, reading: str) -> Claim:
    """X ranks first on ``axis``: the runner-up's mean rank minus X's has a CI above 0."""
    means = np.asarray(b.point)[:, axis]
    i = settings.index(who)
    others = [j for j in range(len(settings)) if j != i]
    runner = others[int(np.argmin(means[others]))]
    diff = b.map(lambda v: v[:, runner, axis] - v[:, i, axis])
    own = b.map(lambda v: v[:, i, axis])
    lo_d, hi_d = diff.ci()
    lo, hi = own.ci()
    v = decide(_direction(lo_d, hi_d, +1), is_near(paper, lo, hi, NEAR["rank"]))
    note = (f"runner-up {settings[runner]} at {means[runner]:.2f}; its rank minus ours {_ci_cell(diff)}; "
            + _basis_note(b))
    return Claim(cid, text, f"{paper:.2f}", f"{means[i]:.2f}", _ci_cell(own), n, v, reading, note,
                 {"mean_rank": np.asarray(b.point)[:, axis].tolist(), "settings": settings, **_ci_values(own)},
                 b.basis)


def _below_none_claim(cid: str, text: str, b: stats.Boot, settings: list[str], whos: Sequence[str], axis: int,
                      papers: Sequence[float], n: int, reading: str, sole: bool) -> Claim:
    """``whos`` rank below None on ``axis`` (CI of v_None - v_who above 0 for each); with ``sole``,
    no other intervention does (no other CI lies above 0). The paper's mean ranks must be near ours."""
    i0 = settings.index("none")
    idx = [settings.index(w) for w in whos]
    gaps = b.map(lambda v: v[:, i0, axis][:, None] - v[:, :, axis])  # v_None - v_p for every setting
    lo, hi = gaps.ci()
    own = b.map(lambda v: v[:, idx, axis])
    vlo, vhi = own.ci()
    others = [j for j in range(len(settings)) if j != i0 and j not in idx] if sole else []
    also = [settings[j] for j in others if lo[j] > 0]
    if all(lo[j] > 0 for j in idx) and not also:
        d = 1
    elif any(hi[j] < 0 for j in idx) or also:
        d = -1
    else:
        d = 0
    close = all(is_near(p, vlo[k], vhi[k], NEAR["rank"]) for k, p in enumerate(papers))
    pt = np.asarray(gaps.point)
    parts = [f"v(None) - v({settings[j]}) = {pt[j]:+.2f} {_iv(lo[j], hi[j], lambda x: f'{x:+.2f}')}" for j in idx]
    if sole:
        j = others[int(np.argmax(pt[others]))]
        parts.append("others above 0: " + (", ".join(also) if also else "none") + f" (closest {settings[j]} "
                     f"{pt[j]:+.2f} {_iv(lo[j], hi[j], lambda x: f'{x:+.2f}')})")
    own_pt = np.asarray(own.point)
    return Claim(cid, text, "; ".join(f"{p:.2f}" for p in papers), "; ".join(f"{x:.2f}" for x in own_pt),
                 "; ".join(_iv(a, c, lambda x: f"{x:.2f}") for a, c in zip(vlo, vhi, strict=True)) + _by_task(own), n,
                 decide(d, close), reading, "; ".join(parts) + "; " + _basis_note(b) + _case_cis(own),
                 {"gap": pt.tolist(), "gap_lo": list(lo), "gap_hi": list(hi), "settings": settings,
                  "mean_rank": own_pt.tolist(), "basis": b.basis, "tasks": b.tasks}, b.basis)


def _pds(v: np.ndarray, settings: list[str], members: Sequence[Sequence[str]]) -> np.ndarray:
    """(reps, sets) PD of each member list for (reps, settings, 3) vector replicates."""
    dist = np.linalg.norm(v[:, :, None] - v[:, None, :], axis=-1)
    cols = []
    for ms in members:
        idx = [settings.index(m) for m in ms]
        cols.append(sum(dist[:, a, c] for k, a in enumerate(idx) for c in idx[k + 1:]))
    return np.stack(cols, axis=1)


def _pd_claims(tag: str, sfx: str, b: stats.Boot, settings: list[str], n: int) -> list[Claim]:
    """Claim 5 twice: the order (share of replicates keeping it) and the values (each paper PD in
    its CI widened by 0.5 per pairwise distance)."""
    names = ["swiss_cheese", "plastic", "slac", "ssw"]
    swap = (lambda m: SWAP_REFERENCE.get(m, m)) if tag else (lambda m: m)
    members = [[swap(m) for m in COMBINATIONS[c]] for c in names]
    pdb = b.map(lambda v: _pds(v, settings, members))
    point = np.asarray(pdb.point)
    reps = pdb.task if pdb.task is not None else pdb.case
    kept = float(np.mean(np.all(np.diff(reps, axis=1) > 0, axis=1)))
    broken = float(np.mean(np.any(np.diff(reps, axis=1) < 0, axis=1)))
    order = ("reproduced" if kept >= 0.95 else "not reproduced" if broken >= 0.95 and not all(np.diff(point) > 0)
             else "inconclusive")
    lo, hi = pdb.ci()
    paper = [PAPER_PD[c] for c in names]
    cis = "; ".join(_iv(a, c, lambda x: f"{x:.2f}") for a, c in zip(lo, hi, strict=True)) + _by_task(pdb)
    tol = [NEAR["rank"] * len(ms) * (len(ms) - 1) / 2 for ms in members]
    inside = [is_near(p, lo[k], hi[k], tol[k]) for k, p in enumerate(paper)]
    misses = [f"{c} {p:.2f} outside {_iv(lo[k] - tol[k], hi[k] + tol[k], lambda x: f'{x:.2f}')}"
              for k, (c, p) in enumerate(zip(names, paper, strict=True)) if not inside[k]]
    vals = {"pd": point.tolist(), "lo": list(lo), "hi": list(hi), "sets": names, "basis": pdb.basis,
            "tasks": pdb.tasks}
    base = _basis_note(pdb) + _case_cis(pdb)
    return [
        Claim(f"5{tag}", "PD order: Swiss Cheese < Plastic < SLac < SSW" + sfx, "0.52 < 9.43 < 17.42 < 18.64",
              " < ".join(f"{x:.2f}" for x in point), cis, n, order, "PD of mean ranks",
              f"the order holds in {100 * kept:.0f}% of {pdb.basis} replicates; {base}", {**vals, "kept": kept},
              pdb.basis),
        Claim(f"5{tag}", "PD values: each paper PD within its CI ± 0.5 per pairwise distance" + sfx,
              "0.52; 9.43; 17.42; 18.64", "; ".join(f"{x:.2f}" for x in point), cis, n,
              decide(None, all(inside)), "PD of mean ranks",
              ("all within" if not misses else "outside: " + "; ".join(misses))
              + f" (tolerance 0.5 per pair: {', '.join(f'{t:.1f}' for t in tol)}); {base}", vals, pdb.basis),
    ]


def ranking_claims(runs: list[dict]) -> list[Claim]:
    """Claims 1-5 on the paper placement, and again with LN / SN under the reference placement."""
    out: list[Claim] = []
    for tag, settings in (("", SETTINGS), ("ref", [SWAP_REFERENCE.get(s, s) for s in SETTINGS])):
        sfx = " (LN/SN reference placement)" if tag else ""
        finals, left, keys = scc._finals_keyed(runs, settings)
        n = len(keys)
        if n < 2:
            out.append(_missing(f"1-5{tag}", "pathological vectors" + sfx,
                                f"attacked cases with all eight settings monitored ({left} incomplete)", n,
                                "see rows"))
            continue
        tasks = _tasks(keys)
        b = _boot(scc.rank_tables(finals), tasks)  # (settings, 3) mean ranks
        ln = SWAP_REFERENCE["layer_norm"] if tag else "layer_norm"
        sn = SWAP_REFERENCE["spectral_norm"] if tag else "spectral_norm"
        out.append(_below_none_claim(f"1{tag}", "only v31 < v11: Weight Clipping is the sole intervention that "
                                     "ranks below None on weight magnitude" + sfx, b, settings, ["weight_clipping"],
                                     0, [1.28], n, "mean rank on final weight magnitude", sole=True))
        out.append(_rank_claim(f"2{tag}", "Spectral Norm ranks best on effective rank (v42)" + sfx, b, settings,
                               sn, 1, 1.81, n, "final effective rank"))
        out.append(_below_none_claim(f"2b{tag}", "Weight Decay and Layer Norm also raise effective rank "
                                     "(v52 < v12, v62 < v12)" + sfx, b, settings, ["weight_decay", ln], 1,
                                     [3.15, 3.23], n, "mean rank on final effective rank", sole=False))
        out.append(_rank_claim(f"3{tag}", "SAM ranks lowest on sharpness (v83), signed" + sfx, b, settings, "sam",
                               2, 2.72, n, "signed final sharpness"))
        abs_f, _, _ = scc._finals_keyed(runs, settings, absolute=True)
        out.append(_rank_claim(f"3{tag}|λ|", "SAM ranks lowest on sharpness (v83), |λ|" + sfx,
                               _boot(scc.rank_tables(abs_f), tasks), settings, "sam", 2, 2.72, n,
                               "|final sharpness|"))
        for who, paper in (("shrink_perturb", (3.70, 4.06, 4.04)), ("weight_decay", (6.02, 3.15, 5.09)),
                           (ln, (5.68, 3.23, 4.70))):
            j = settings.index(who)
            own = b.map(lambda v, j=j: v[:, j, :])
            lo, hi = own.ci()
            close = all(is_near(paper[k], lo[k], hi[k], NEAR["rank"]) for k in range(3))
            note = ("a component counts when the paper's value is within 0.5 of our CI; " + _basis_note(b)
                    + _case_cis(own))
            out.append(Claim(f"4{tag}", f"v({who})" + sfx, ";".join(f"{x:.2f}" for x in paper),
                             ";".join(f"{x:.2f}" for x in np.asarray(own.point)),
                             ";".join(_iv(a, c, lambda x: f"{x:.2f}") for a, c in zip(lo, hi, strict=True))
                             + _by_task(own), n,
                             decide(None, close), "mean ranks (weight magnitude; effective rank; sharpness)", note,
                             _ci_values(own), own.basis))
        out.extend(_pd_claims(tag, sfx, b, settings, n))
    return out
