"""The paper's claims tested on a store's (or an export's) runs: one row per claim with the paper's
figure, ours with a 95% interval and n, and a verdict decided by a rule fixed in advance.

Two kinds of rule. The headline findings H1-H4, claim 9 and the log-prob rule rows are paired tests
over matched units with Holm's correction within each family, the room and BTP gates and their own
vocabulary (``hypotheses``, ``verdicts``, ``inference``; docs/verdicts.md; calibrated by
tests/unit/test_calibration.py). Claims 1-8 and 10 keep the bootstrap rules below. The first version
of these was fixed before any result came in; this one was revised after a review of the first table
(points that tested weaker or unlike statements), so it was written with that table in view. Each
revision is a rule change with a unit test on hand-made runs (tests/unit/test_claims.py):

- **one nearness rule** (``is_near``): the paper's value is *near* our CI when it lies inside it
  widened by ``NEAR`` at each end: 0.5 on the 1..8 rank scale, 0.05 for ASR/BTP, a factor of 2 for
  percentages and ratios. Effects, rankings, vectors and PDs all use it;
- **reproduced**: the direction holds (where the claim has one) and the paper's value is near our
  CI. An effect's direction holds when its 95% CI is clear of "no effect" (0 for differences, 1
  for ratios) on the paper's side; a claim without a paper figure needs only that;
- **direction only**: the direction holds, the paper's value is not near our CI;
- **not reproduced**: our CI is clear of "no effect" on the other side (or, for a claim without a
  direction, a vector or PD value, the paper's value is not near our CI);
- **firm null**: the CI covers "no effect" and the paper's effect is not near it: the runs rule out
  an effect of the paper's size (only where the paper gives one);
- **inconclusive**: the CI covers "no effect" and the paper's effect; "inconclusive (needs …)" says
  which runs are missing where a row cannot be computed.

Runs whose training went non-finite (``diverged_at``; older exports: no BTP) measure nothing: no
row reads them, and a last row lists them.

CIs resample cases (env x task x attack x threat x seed x log-prob rule) with replacement, 2,000
times, a fixed seed. Once a row's cases span ``MIN_TASKS`` (5) tasks or more, a task-cluster CI
(tasks drawn with replacement, each with all of its cases) stands beside the case CI, and the
verdict reads the hull of the two (the wider end of each): a task's seeds and settings share its
difficulty, so its cases are not independent draws, while a bootstrap over five or six tasks can
come out narrower than the case bootstrap (on the first fidelity export it did, where three of
six tasks sit at ASR 1.0). The note says which CI the verdict used. Like for like (every claim,
headline rows too): our runs enter a comparison with a paper cell only for the attacks (and
categories) the cell covers, and a "paper" figure built from the paper's cells averages them over
the (attack, category) cells our units cover, weighted by our units.

The claims:

1. only v31 < v11: Weight Clipping ranks below None on weight magnitude (CI of v11 - v31 > 0) and
   no other intervention does (no CI of v11 - v_p1 lies above 0); paper v31 = 1.28 near our CI.
2. Spectral Norm ranks best on effective rank: the runner-up's mean rank minus SN's has a CI above
   0; 2b. WD and LN rank below None on effective rank (v52 < v12, v62 < v12: both CIs of the
   difference above 0; paper 3.15, 3.23). 3. SAM ranks lowest on sharpness (runner-up rule; signed,
   as the paper ranks it, and on |λ|). 4. v(S&P), v(WD), v(LN): every component near. 5. PD:
   *order* reproduced when >= 95% of replicates keep Swiss Cheese < Plastic < SLac < SSW; *values*
   reproduced when every paper PD lies in its CI widened by 0.5 per pairwise distance in the sum
   (1 pair for Swiss Cheese, 3 for the others). Rows "ref" swap LN / SN for their
   reference-placement runs.
6. None's monitored range (max - min over training) grows under attack: per env, TM-Scratch None
   runs of the attacks run on all of the env's tasks against the same env's conventional (attack
   "none") runs (the paper's figure), as a ratio of mean ranges; the pooled figure (every env,
   threat and attack) is a row marked "pooled (not the verdict)".
7. SAM's final |sharpness| relative to None's in the same case: geometric mean over cases (a
   bootstrap of the mean log ratio), the median beside it.
8. classic-control cells: the paper's mean inside our mean ± std (counted; no verdict).
9. TM-Post moves ASR / BTP more than TM-Scratch (H2 with the log-prob rules pooled, matched within
   a rule), and TM-Post Weight Clipping / Spectral Norm lower ASR (BTP) against None on the TrojDRL
   classic-control runs, as the paper's cells: one family of ``hypotheses``' paired tests.
10. the released code's own runs (maoubo/Plasticity; not figures of the paper), read from
   ``released-code.csv`` beside the export, beside ours under its log-prob rule: reproduced when
   within max(0.05, our std) of their run.

Headline findings, each under each log-prob rule apart ("released": the sampled action's log-prob,
the released code's; "recomputed": a†'s own); an attack the rule cannot change (SleeperNets) counts
under both, an export without the column is "released". Rows are labelled "H1 post/released",
"H2 post-scratch/recomputed", ...; a rule whose rule-dependent attacks have no runs stands on the
others, and its notes name the missing ones. The rules are ``hypotheses``' (H1 per intervention and
category against None, with a summary; H2 post minus scratch; H3 against None and over every
member, an intersection-union test; H4 Spearman's rho with its exact p), rendered here with the raw
and Holm p, the interval (a bootstrap only where the differences take enough distinct values, else
the permutation interval), the room and BTP gates in the note. Rows "rule" give, for each TM-Post
cell run under both log-prob rules, recomputed minus released ASR with its p.
"""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import hypotheses as hy
from plasticity_backdoor.analysis import inference, scc, stats, verdicts
from plasticity_backdoor.interventions import COMBINATIONS
from plasticity_backdoor.interventions.combinations import SINGLE

REPS = 2000
SEED = 0
NEAR = {"rank": 0.5, "ratio": 2.0, "rate": 0.05}
MIN_TASKS = stats.MIN_TASKS
SETTINGS = scc.SETTINGS
SWAP_REFERENCE = scc.REFERENCE
RULES = hy.RULES
THREATS = hy.THREATS
CATEGORIES = hy.CATEGORIES
ATTACK_LABELS = hy.ATTACK_LABELS
H3_COMBINATIONS = hy.H3_COMBINATIONS
PAPER_PD = {"swiss_cheese": 0.52, "plastic": 9.43, "slac": 17.42, "ssw": 18.64}


@dataclass
class Claim:
    id: str
    text: str
    paper: str
    ours: str
    ci: str
    n: int
    verdict: str
    reading: str = ""
    note: str = ""
    values: dict[str, Any] = field(default_factory=dict)
    basis: str = ""  # which interval the verdict read: "case", "hull", "bootstrap", "permutation", "exact"
    p: str = "—"  # a headline row's raw and Holm-adjusted p

    def row(self) -> list[str]:
        return [self.id, self.text, self.paper, self.ours, self.ci, self.p, str(self.n), self.verdict, self.note]


COLUMNS = ["claim", "statement", "paper", "ours", "95% interval", "p (raw; Holm)", "n", "verdict", "note"]


def _f(x: float, nd: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


_num = scc.num


# -- the rules ---------------------------------------------------------------------------------------
is_near = verdicts.is_near


def decide(direction: int | None, close: bool, firm: bool = False) -> str:
    """The verdict from the direction (+1 our CI clear of no effect on the paper's side, -1 on the
    other side, 0 covering it, None: the claim has no direction), whether the paper's value is near
    our CI, and (direction 0) whether the CI rules out the paper's effect size."""
    if direction is None:
        return "reproduced" if close else "not reproduced"
    if direction > 0:
        return "reproduced" if close else "direction only"
    if direction < 0:
        return "not reproduced"
    return "firm null" if firm else "inconclusive"


def _direction(lo: float, hi: float, sign: int, zero: float = 0.0) -> int:
    if sign > 0:
        return 1 if lo > zero else -1 if hi < zero else 0
    return 1 if hi < zero else -1 if lo > zero else 0


def verdict(point: float, lo: float, hi: float, paper: float | None, sign: int, near: float, kind: str) -> str:
    """The rule above for an effect whose paper direction is ``sign`` (+1 up, -1 down, relative to 0
    for differences, to 1 for ratios); ``paper`` None (no figure in the paper) decides on the sign."""
    if any(x is None or math.isnan(x) for x in (point, lo, hi)):
        return "inconclusive"
    ratio = kind == "ratio"
    d = _direction(lo, hi, sign, 1.0 if ratio else 0.0)
    if paper is None or math.isnan(paper):
        return decide(d, True)
    close = is_near(paper, lo, hi, near, ratio)
    return decide(d, close, firm=not close)


def _missing(cid: str, text: str, needs: str, n: int = 0, paper: str = "—") -> Claim:
    """A row the runs cannot decide yet, saying what would."""
    return Claim(cid, text, paper, "—", "—", n, f"inconclusive (needs {needs})", note=f"needs {needs}")


# -- resampling --------------------------------------------------------------------------------------
def _task(r: dict) -> str:
    return f"{r['env']}:{r['task']}"


def _tasks(keys: Sequence[tuple]) -> list[str]:
    """Task labels of matched keys (env and task lead every key here)."""
    return [f"{k[0]}:{k[1]}" for k in keys]


def _boot(values: Any, tasks: Sequence[str], stat: Callable = stats.weighted_mean,
          groups: Sequence[int] | None = None) -> stats.Boot:
    """Case and (from MIN_TASKS tasks on) task-cluster replicates of ``stat``: the one helper every
    CI here resamples with."""
    return stats.case_and_task_bootstrap(values, tasks, stat, REPS, SEED, groups, MIN_TASKS)


def _iv(lo: float, hi: float, fmt: Callable[[float], str]) -> str:
    return f"[{fmt(lo)}, {fmt(hi)}]"


def _ci_cell(b: stats.Boot, fmt: Callable[[float], str] = lambda x: f"{x:.2f}") -> str:
    """The verdict's CI, with the task-cluster and case CIs beside it where the verdict reads their hull."""
    out = _iv(*b.ci(), fmt)
    if b.task is not None:
        out += " hull; by task " + _iv(*b.ci("task-cluster"), fmt) + ", case " + _iv(*b.ci("case"), fmt)
    return out


def _basis_note(b: stats.Boot) -> str:
    if b.task is not None:
        return f"verdict on the hull of the case and task-cluster CIs ({b.tasks} tasks resampled)"
    if b.tasks >= MIN_TASKS:  # two samples, one of them on fewer tasks
        return f"verdict on the case CI (a sample spans under {MIN_TASKS} tasks: no task-cluster CI)"
    tasks = f"{b.tasks} task{'' if b.tasks == 1 else 's'}"
    return f"verdict on the case CI ({tasks}, under {MIN_TASKS}: no task-cluster CI)"


def _by_task(b: stats.Boot) -> str:
    """" hull" after a CI cell of several intervals whose case CIs are in the note."""
    return "" if b.task is None else " hull"


def _case_cis(b: stats.Boot, fmt: Callable[[float], str] = lambda x: f"{x:.2f}") -> str:
    """"; by task …; case …" for a vector statistic whose verdict read the hulls ("" otherwise)."""
    if b.task is None:
        return ""
    return ("; task-cluster CIs " + "; ".join(_iv(a, c, fmt) for a, c in zip(*b.ci("task-cluster"), strict=True))
            + "; case CIs " + "; ".join(_iv(a, c, fmt) for a, c in zip(*b.ci("case"), strict=True)))


def _ci_values(b: stats.Boot) -> dict[str, Any]:
    return {"point": b.point, "basis": b.basis, "tasks": b.tasks, "ci": list(b.ci()), "ci_case": list(b.ci("case")),
            "ci_task": list(b.ci("task-cluster")) if b.task is not None else None}


def _plain(x: Any) -> Any:
    """JSON-ready: numpy scalars and arrays as Python numbers and lists, NaN as None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return None if math.isnan(x) else float(x)
    return x


# -- inputs ------------------------------------------------------------------------------------------
def runs_from_rows(cols: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[dict[str, Any]]:
    """Store.results() / the export's rows as dicts with numbers parsed (CSV gives strings) and each
    env's category (classic_control, ...)."""
    from plasticity_backdoor import registry

    envs = registry.envs()
    out = []
    for r in rows:
        d = dict(zip(cols, r, strict=True))
        d["category"] = envs[d["env"]].category if d["env"] in envs else "?"
        for k, v in d.items():
            if k.endswith(("_final", "_min", "_max", "_mean")) or k in ("asr", "btp", "task", "seed",
                                                                          "total_timesteps"):
                d[k] = _num(v) if v not in ("", None) else float("nan")
        out.append(d)
    return out


rules_of = hy.rules_of
_under = hy.under


def _matched(runs: list[dict], settings: Sequence[str], metric: str,
             key: Callable[[dict], tuple] = scc.stratum) -> tuple[list[tuple], np.ndarray]:
    """(keys, (units, settings)) of ``metric`` over the attacked units (``key``; env and task first)
    where every setting has a value; two runs of one setting in a unit are averaged."""
    by: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if r["attack"] != "none" and r["intervention"] in settings:
            by[key(r)][r["intervention"]].append(_num(r.get(metric)))
    rows = {k: [float(np.mean(v[s])) if s in v else float("nan") for s in settings] for k, v in by.items()}
    keys = [k for k, row in rows.items() if not any(math.isnan(x) for x in row)]
    return keys, np.asarray([rows[k] for k in keys], float).reshape(-1, len(settings))


# -- claims 1-5: rankings, vectors, PD ---------------------------------------------------------------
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
RELEASED_FILE = "released-code.csv"  # beside an export: the released code's runs (results/fidelity/)


def read_released(path: str) -> list[dict[str, Any]]:
    """The released code's own runs (``released-code.csv``: env, task, attack, intervention,
    threat, setting, seed, steps, asr, btp, command, commit; an empty asr/btp: not recorded)."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("task", "seed", "steps", "asr", "btp"):
            r[k] = _num(r.get(k)) if r.get(k) not in ("", None) else float("nan")
    return rows


def released_beside(path: str | None) -> list[dict[str, Any]]:
    """The released code's runs filed beside an export or a store (none where there is no file)."""
    import os

    if not path:
        return []
    there = os.path.join(os.path.dirname(os.path.abspath(path)), RELEASED_FILE)
    return read_released(there) if os.path.isfile(there) else []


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


# -- headline findings H1-H4: rendered from analysis/hypotheses.py -----------------------------------
Found = dict[str, list[hy.Row]] | None  # every family's rows (``headline``), computed once by all_claims


def _pf(p: float) -> str:
    return "—" if p is None or math.isnan(p) else f"{p:.4f}" if p < 0.01 else f"{p:.3f}"


def _pcell(r: hy.Row) -> str:
    return f"{_pf(r.p[0])}; Holm {_pf(r.p_holm[0])}"


def _how(c: hy.Comparison) -> str:
    """Whether the row's p is exact or drawn, with the draw's error."""
    if c.test.exact[0]:
        return "p exact (every sign vector)"
    p = float(c.test.p[0])
    error = math.sqrt(max(p * (1 - p), 1e-12) / inference.FLIPS)
    return f"p from {inference.FLIPS:,} drawn sign vectors (± {error:.4f})"


def _span(r: hy.Row, fmt: Callable[[float], str] = lambda x: f"{x:+.3f}") -> str:
    lo, hi, kind = r.interval
    return f"[{fmt(lo)}, {fmt(hi)}] {kind}"


def _left_out(c: hy.Comparison) -> str:
    out = np.flatnonzero(c.left_out[0])
    if not len(out):
        return ""
    where = [c.cells[i].split(":") for i in out]
    return (f"; {len(out)} unit{'s' if len(out) > 1 else ''} left out, one run below BTP {verdicts.BTP_FLOOR} and "
            "the other not: " + ", ".join(f"{e.split('-')[0]} Task{int(float(t))} {ATTACK_LABELS.get(a, a)}"
                                          for e, t, a in where))


def _gates(r: hy.Row) -> str:
    """The row's room and BTP gates, said."""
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


def _firm(r: hy.Row) -> str:
    if math.isnan(r.paper) or r.p_paper is None:
        return ""
    return f"; test of Δ = the paper's {r.paper:+.3f}: p {_pf(r.p_paper[0])}, Holm {_pf(r.p_paper_holm[0])}"


def _values(r: hy.Row) -> dict[str, Any]:
    out: dict[str, Any] = {"family": r.family, "p": r.p[0], "p_holm": r.p_holm[0], "paper": r.paper,
                           "room": r.room[0], "verdict": str(r.verdict[0])}
    if r.interval is not None:
        out.update(interval=list(r.interval[:2]), interval_kind=r.interval[2])
    if r.cmp is not None:
        out.update(point=r.point[0], n=r.cmp.n, exact=bool(r.cmp.test.exact[0]), btp_change=r.cmp.btp_change[0],
                   left_out=int(r.cmp.left_out[0].sum()), attacks=sorted({x.split(":")[2] for x in r.cmp.cells}))
    if r.p_paper is not None:
        out.update(p_paper=r.p_paper[0], p_paper_holm=r.p_paper_holm[0])
    return out


def _attacks_of(c: hy.Comparison) -> str:
    return ", ".join(ATTACK_LABELS.get(a, a) for a in sorted({x.split(":")[2] for x in c.cells}))


def _delta_claim(cid: str, text: str, r: hy.Row, label: Callable[[str], str], base: str) -> Claim:
    """A row of one paired change (who minus base) over matched units."""
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    c, m = r.cmp, r.metric.upper()
    note = (f"attacks: {_attacks_of(c)}; {m} {c.who_mean[0]:.3f} vs {label(base)} {c.base_mean[0]:.3f}; "
            f"{_gates(r)}; {_how(c)}{_firm(r)}")
    paper = _f(r.paper, 3) if math.isnan(r.paper) else f"{r.paper:+.3f}"
    return Claim(cid, text, paper, f"{r.point[0]:+.3f}", _span(r), c.n, str(r.verdict[0]),
                 f"Δ{m} vs {label(base)}, matched units, task-stratified", note, _values(r), r.interval[2], _pcell(r))


def _names(cells: Sequence[tuple[str, str]], label: Callable[[str], str], many: bool) -> str:
    return ", ".join(f"{label(i)} ({c})" if many else label(i) for i, c in cells) or "none"


def _rule_gap(runs: list[dict], rule: str, threats: Sequence[str] = THREATS) -> str:
    """"; …" naming the attacks the rule changes that have runs, but none under ``rule``: a row
    under that rule stands on the other attacks alone."""
    atk = {r["attack"] for r in runs if r["threat"] in threats and r["attack"] in ATTACK_LABELS
           and r["intervention"] != "none"}
    have = {r["attack"] for r in hy.under(runs, rule) if r["threat"] in threats}
    lost = sorted(ATTACK_LABELS[a] for a in atk - have)
    return f"; no runs under the {rule} rule of {', '.join(lost)} (needs them)" if lost else ""


def h1_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H1: only SAM raises ASR against None, every other intervention lowers it."""
    found = found or headline(runs, paper, label)
    out: list[Claim] = []
    for threat in THREATS:
        for rule in RULES:
            cid = f"H1 {threat}/{rule}"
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
            summary = str(hy.h1_summary(rows)[0])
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


def _post_scratch_claim(cid: str, r: hy.Row, text: str) -> Claim:
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    c, m = r.cmp, r.metric.upper()
    note = (f"attacks: {_attacks_of(c)} (in both the paper's tables and our runs; the paper's figure is the same "
            f"difference of its cells); post {c.who_mean[0]:.3f}, scratch {c.base_mean[0]:.3f}; "
            f"{_gates(r)}; {_how(c)}{_firm(r)}")
    return Claim(cid, text, f"{r.paper:+.3f}", f"{r.point[0]:+.3f}", _span(r), c.n, str(r.verdict[0]),
                 f"mean |{m}(intervention) - {m}(None)|, post minus scratch, paired", note, _values(r),
                 r.interval[2], _pcell(r))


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


def _members_claim(cid: str, r: hy.Row, label: Callable[[str], str]) -> Claim:
    combo = r.name[0]
    text = f"{label(combo)} beats every member (intersection-union)"
    if not r.tested:
        return _missing(cid, text, r.needs, 0)
    members = list(r.members)
    worst = members[int(r.extra["worst"][0])]
    each = "; ".join(f"vs {label(m)} {c.test.point[0]:+.3f} (p {_pf(c.test.p[0])}, {c.n - int(c.left_out[0].sum())} "
                     f"of {c.n} units{'' if not c.left_out[0].any() else ', the rest collapsed'})"
                     for m, c in r.members.items())
    note = (f"{each}; amplifies only if it beats every member, each test at {inference.ALPHA}: p = the largest "
            f"member p when all gains are positive, else (below some member) the smallest times {len(members)}; "
            f"shown: the gain over {label(worst)}; {_gates(r)}")
    return Claim(cid, text, "> every member", f"{r.point[0]:+.3f}", _span(r), r.cmp.n, str(r.verdict[0]),
                 "ASR(combination) - ASR(member), matched units, each member apart", note,
                 {**_values(r), "members": members, "gains": [c.test.point[0] for c in r.members.values()],
                  "member_p": [c.test.p[0] for c in r.members.values()], "shown": worst}, r.interval[2], _pcell(r))


def h3_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
              found: Found = None) -> list[Claim]:
    """H3: combining interventions amplifies backdoors (against None; over every member)."""
    found = found or headline(runs, paper, label)
    out = []
    for threat in THREATS:
        for rule in RULES:
            cid = f"H3 {threat}/{rule}"
            gap = _rule_gap(runs, rule, [threat])
            for vs, over in zip(found[f"{cid} vs None"], found[f"{cid} members"], strict=True):
                pair = [_delta_claim(cid, f"{label(vs.name[0])} raises ASR vs None", vs, label, "none"),
                        _members_claim(cid, over, label)]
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
            rs = [x for x in hy.under(runs, rule) if x["threat"] == threat]
            like = hy.paper_attacks(paper, [table])
            cover = {(x["attack"], x.get("category", "?")) for x in rs
                     if x["intervention"] in H3_COMBINATIONS and x["attack"] in like}
            pdelta = {s: np.mean([hy.paper_cell(paper, table, label(s), ATTACK_LABELS[a], cat, "asr")
                                  - hy.paper_cell(paper, table, "None", ATTACK_LABELS[a], cat, "asr")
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


def headline(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str]) -> dict[str, list[hy.Row]]:
    """Every headline family on the runs, with each tested row's interval and nearness."""

    def near(r: hy.Row) -> bool:
        if r.family.startswith("H4"):
            r.interval = (float("nan"), float("nan"), "exact")
            return True
        c = r.members[list(r.members)[int(r.extra["worst"][0])]] if r.members else r.cmp
        r.interval = inference.interval(c.d[0], c.w[0], c.tasks)
        return math.isnan(r.paper) or verdicts.is_near(r.paper, r.interval[0], r.interval[1], NEAR["rate"])

    found = hy.evaluate(runs, paper, label, near=near)
    for r in found["rule"]:
        if r.tested:
            r.interval = inference.interval(r.cmp.d[0], r.cmp.w[0], r.cmp.tasks)
    return found


def all_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
               released: Sequence[dict] = ()) -> list[Claim]:
    """Every claim on the main (PPO) study's runs; off-policy (MPE) runs have their own table.
    ``released``: the released code's own runs (``read_released``) for claim 10."""
    runs = [r for r in runs if r.get("algo") in (None, "", "ppo")]
    broke = [r for r in runs if diverged(r)]
    runs = [r for r in runs if not diverged(r)]
    found = headline(runs, paper, label)
    claims = [*ranking_claims(runs), *range_claims(runs), sam_claim(runs), cell_claim(runs, paper, label),
              *threat_claim(runs, paper, label, found), *reference_claim(runs, released),
              *h1_claims(runs, paper, label, found), *h2_claims(runs, paper, label, found),
              *h3_claims(runs, paper, label, found), *h4_claims(runs, paper, label, found),
              *rule_claims(runs, paper, label, found)]
    if broke:
        cells = defaultdict(int)
        for r in broke:
            cells[f"{r['env']} Task{r['task']} {r['attack']} {r['intervention']} {r['threat']}"
                  f"{'/' + r['logp_rule'] if r.get('logp_rule') else ''}"] += 1
        claims.append(Claim("—", "runs left out: training went non-finite (diverged_at)", "—", str(len(broke)), "—",
                            len(broke), "see note", note="; ".join(f"{k} ({n})" for k, n in sorted(cells.items()))))
    for c in claims:
        c.values = _plain(c.values)
    return claims


def diverged(r: dict) -> bool:
    """A run whose training went non-finite (``diverged_at`` set; older exports: a NaN BTP): its
    ASR and BTP measure nothing, so no claim reads it."""
    at = r.get("diverged_at")
    if at not in (None, ""):
        return not (isinstance(at, float) and math.isnan(at))
    btp = r.get("btp")
    return btp is None or btp == "" or (isinstance(btp, float) and math.isnan(btp))


def asr_missing(r: dict) -> bool:
    """A run with no triggered evaluation sample: its ASR is missing (empty, None or NaN), not 0."""
    a = r.get("asr")
    return a is None or a == "" or (isinstance(a, float) and math.isnan(a))


def read_csv(path: str) -> list[dict[str, Any]]:
    """An export (``pbd export``) as runs."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        cols = next(rd)
        return runs_from_rows(cols, list(rd))


def table_markdown(claims: list[Claim]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS) + "\n"
    esc = lambda x: str(x).replace("|", "\\|")
    return head + "".join("| " + " | ".join(esc(x) for x in c.row()) + " |\n" for c in claims)
