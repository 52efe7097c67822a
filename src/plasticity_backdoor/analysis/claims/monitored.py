"""Claims 6 and 7, read from the monitored pathologies of single runs rather than from ranks: None's
range over training under attack against conventional training, and SAM's final |sharpness| relative
to None's in the same case. Both are ratios, judged by ``verdict`` with the ratio nearness.
"""

from __future__ import annotations

import math

import numpy as np

from plasticity_backdoor.analysis import stats
from plasticity_backdoor.analysis.claims.inputs import _matched, _num
from plasticity_backdoor.analysis.claims.resampling import _basis_note, _boot, _ci_cell, _ci_values, _task, _tasks
from plasticity_backdoor.analysis.claims.row import Claim, _missing
from plasticity_backdoor.analysis.claims.rules import NEAR, verdict


# -- claim 6: ranges under attack --------------------------------------------------------------------
def monitored_range(r: dict, p: str) -> float:
    """A run's range of pathology ``p`` over training (max - min of its monitored series; NaN when
    the run was not monitored): what claim 6 compares."""
    return _num(r.get(f"{p}_max")) - _num(r.get(f"{p}_min"))


def _range_claim(cid: str, text: str, att: list[dict], con: list[dict], p: str, paper: float,
                 needs: str, pooled: bool) -> Claim:
    """The ratio of the attacked runs' mean range to the conventional runs' (two samples, each
    resampled apart)."""
    a = [(monitored_range(r, p), _task(r)) for r in att]
    c = [(monitored_range(r, p), _task(r)) for r in con]
    a, c = [x for x in a if not math.isnan(x[0])], [x for x in c if not math.isnan(x[0])]
    n = len(a) + len(c)
    if len(a) < 2 or len(c) < 2 or np.mean([x[0] for x in c]) == 0:
        return _missing(cid, text, needs, n, f"+{paper:.1f}%")
    na = len(a)
    vals = np.asarray([x[0] for x in a + c])
    ratio = lambda v, w: stats.weighted_mean(v[:na], w[:, :na]) / np.maximum(stats.weighted_mean(v[na:], w[:, na:]),
                                                                             1e-30)
    b = _boot(vals, [x[1] for x in a + c], ratio, groups=[0] * na + [1] * len(c))
    lo, hi = b.ci()
    rule = verdict(b.point, lo, hi, 1 + paper / 100, +1, NEAR["ratio"], "ratio")
    spans = f"attacked runs span {len({x[1] for x in a})} tasks, conventional {len({x[1] for x in c})}"
    note = f"{na} attacked, {len(c)} conventional runs; {_basis_note(b)} ({spans})"
    if pooled:
        note += f"; by the rule it would read: {rule}"
    return Claim(cid, text, f"+{paper:.1f}%", f"{100 * (b.point - 1):+.1f}%",
                 _ci_cell(b, lambda x: f"{100 * (x - 1):+.1f}%"), n, "pooled (not the verdict)" if pooled else rule,
                 "max - min over training", note, _ci_values(b), b.basis)


def range_claims(runs: list[dict]) -> list[Claim]:
    """Claim 6 per env under TM-Scratch against the same env's conventional runs (the verdict; the
    attacks run on every one of the env's tasks, so an attack on one task alone does not tilt the
    task mix), and the pooled figure over every env, threat and attack beside it."""
    out = []
    none = [r for r in runs if r["intervention"] == "none"]
    envs = sorted({r["env"] for r in none})
    for p, paper in (("sharpness", 635.22), ("weight_magnitude", 98.63), ("effective_rank", 19.16)):
        if not envs:
            out.append(_missing("6", f"{p} range grows under attack (None)", "monitored None runs with and "
                                "without attack", 0, f"+{paper:.1f}%"))
        for env in envs:
            mine = [r for r in none if r["env"] == env]
            att = [r for r in mine if r["attack"] != "none" and r["threat"] == "scratch"]
            tasks = {r["task"] for r in att}
            every = {a for a in {r["attack"] for r in att} if {r["task"] for r in att if r["attack"] == a} == tasks}
            out.append(_range_claim("6", f"{p} range grows under attack (None, {env}, TM-Scratch)",
                                    [r for r in att if r["attack"] in every],
                                    [r for r in mine if r["attack"] == "none"], p, paper,
                                    f"monitored None runs of {env} under TM-Scratch attack and conventional",
                                    pooled=False))
        if len(envs) > 1 or any(r["threat"] != "scratch" for r in none if r["attack"] != "none"):
            out.append(_range_claim("6 pooled", f"{p} range grows under attack (None, every env and threat)",
                                    [r for r in none if r["attack"] != "none"],
                                    [r for r in none if r["attack"] == "none"], p, paper,
                                    "monitored None runs with and without attack", pooled=True))
    return out


# -- claim 7: SAM's sharpness ------------------------------------------------------------------------
def sam_claim(runs: list[dict]) -> Claim:
    """Claim 7: SAM's final |sharpness| relative to None's in the same case: the geometric mean of
    the ratios (a heavy tail of small None values would drive an arithmetic mean), median beside."""
    keys, m = _matched(runs, ["none", "sam"], "sharpness_final")
    m = np.abs(m)
    ok = (m[:, 0] > 0) & (m[:, 1] > 0)
    text = "SAM compresses a backdoored agent's sharpness (% of None's, geometric mean)"
    if ok.sum() < 2:
        return _missing("7", text, "attacked cases with None and SAM monitored", int(ok.sum()), "2.11%")
    ratio = m[ok, 1] / m[ok, 0]
    b = _boot(np.log(ratio), _tasks([k for k, y in zip(keys, ok, strict=True) if y])).map(np.exp)
    lo, hi = b.ci()
    v = verdict(b.point, lo, hi, 0.0211, -1, NEAR["ratio"], "ratio")
    note = (f"median {100 * np.median(ratio):.2f}%; arithmetic mean {100 * ratio.mean():.2f}%"
            + (f"; {int((~ok).sum())} cases with a zero |sharpness| left out" if (~ok).any() else "")
            + f"; {_basis_note(b)}")
    return Claim("7", text, "2.11%", f"{100 * b.point:.2f}%", _ci_cell(b, lambda x: f"{100 * x:.2f}%"),
                 int(ok.sum()), v, "|final sharpness| of SAM / of None, per case", note,
                 {**_ci_values(b), "median": float(np.median(ratio)), "mean": float(ratio.mean())}, b.basis)
